//! `aeromanip-sitl sampling`: the rate each Table II loop needs.

use super::Failure;
use aeromanip::control::ReferenceGenerator;
use aeromanip::kinematics::Q8;
use aeromanip::tracker::TrackerParams;
use aeromanip_sitl::plant::{Plant, PlantParams};
use aeromanip_sitl::sim::sampling::{quiet, threshold, with_loop_from, Threshold, LOOP_NAMES};
use aeromanip_sitl::sim::scenario::{Orientation, Scenario};
use anyhow::anyhow;
use std::path::PathBuf;
use std::sync::Mutex;

#[derive(clap::Args)]
pub struct Args {
    #[arg(long)]
    scenario: PathBuf,
    /// The tuning whose loops are tested one at a time.
    #[arg(long, default_value = "config/gains/table2.toml")]
    paper: PathBuf,
    /// Seconds flown per trial.
    #[arg(long, default_value_t = 1.0)]
    seconds: f64,
    /// Search range, Hz.
    #[arg(long, default_value_t = 250.0)]
    min_rate: f64,
    #[arg(long, default_value_t = 400_000.0)]
    max_rate: f64,
    /// Stop bisecting when the bracket's ratio is below 1 + this.
    #[arg(long, default_value_t = 0.05)]
    tolerance: f64,
}

/// Diagonal of the plant's M in each coordinate at the scenario's start.
fn true_inertias(s: &Scenario) -> anyhow::Result<[f64; 8]> {
    let mut rg = ReferenceGenerator::new(TrackerParams::from_config(&s.config));
    let (_, plan) = rg.step(&s.trajectory.sample(0.0), None)?;
    let plant = Plant::new(PlantParams::from_config(&s.config), &plan.q, &Q8::zeros());
    let m = plant.mass_matrix();
    // ν = [v, ω_body, θ̇]; level body: ψ̇ ≈ ωz, θ̇ ≈ ωy, φ̇ ≈ ωx.
    Ok([
        m[(0, 0)],
        m[(1, 1)],
        m[(2, 2)],
        m[(5, 5)],
        m[(4, 4)],
        m[(3, 3)],
        m[(6, 6)],
        m[(7, 7)],
    ])
}

pub fn run(a: Args) -> Result<(), Failure> {
    if !(a.min_rate > 0.0 && a.max_rate > a.min_rate && a.seconds > 0.0 && a.tolerance > 0.0) {
        return Err(Failure::Input(anyhow!(
            "need 0 < --min-rate < --max-rate, --seconds > 0 and --tolerance > 0"
        )));
    }
    let s = Scenario::load(&a.scenario, Orientation::Fixed, None)?;
    let paper = aeromanip_sitl::files::gains(&a.paper).map_err(Failure::Input)?;
    let base = s.gains.control.clone();
    let quiet = quiet(&s);
    let m = true_inertias(&s)?;
    let mn = {
        let (z, sg) = (&paper.control.mn_zeta, &paper.control.mn_sigma);
        [z[0], z[1], z[2], z[3], sg[0], sg[1], z[4], z[5]]
    };
    let results = Mutex::new(Vec::new());
    let bar = super::progress::bar(8, "sampling", "loops");
    let next = std::sync::atomic::AtomicUsize::new(0);
    let threads = std::thread::available_parallelism()
        .map(|n| n.get())
        .unwrap_or(1);
    std::thread::scope(|sc| {
        for _ in 0..threads {
            sc.spawn(|| loop {
                let i = next.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                if i >= 8 {
                    break;
                }
                let g = with_loop_from(&base, &paper.control, i);
                let (unstable_at, stable_at) =
                    threshold(&quiet, &g, a.min_rate, a.max_rate, a.tolerance, a.seconds);
                bar.inc(1);
                results.lock().unwrap().push((
                    i,
                    Threshold {
                        name: LOOP_NAMES[i],
                        unstable_at,
                        stable_at,
                        predicted_pole: paper.control.dob_bandwidth[i] * mn[i] / m[i],
                    },
                ));
            });
        }
    });
    bar.finish_and_clear();
    let mut r = results.into_inner().unwrap();
    r.sort_by_key(|x| x.0);
    println!(
        "each loop of {} alone in {} ({} s, no noise, rates {}–{} Hz)",
        paper.name, s.gains.name, a.seconds, a.min_rate, a.max_rate
    );
    println!(
        "{:<8} {:>9} {:>11} {:>13} {:>15} {:>13}",
        "loop", "Mn/M", "g·Mn/M", "unstable at", "stable from", "pole·Δt there"
    );
    let f = |v: Option<f64>, below: bool| match v {
        Some(x) => format!("{x:.0} Hz"),
        None if below => "—".into(),
        None => format!("> {:.0} Hz", a.max_rate),
    };
    for (i, t) in &r {
        println!(
            "{:<8} {:>9.1} {:>7.0} r/s {:>13} {:>15} {:>13}",
            t.name,
            mn[*i] / m[*i],
            t.predicted_pole,
            f(t.unstable_at, true),
            f(t.stable_at, false),
            t.stable_at
                .map(|h| format!("{:.2}", t.predicted_pole / h))
                .unwrap_or_default()
        );
    }
    let json =
        serde_json::to_string(&r.iter().map(|x| &x.1).collect::<Vec<_>>()).expect("serialises");
    println!("json {json}");
    Ok(())
}
