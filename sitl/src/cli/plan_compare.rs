//! `aeromanip-sitl plan-compare`: the quasi-static tracker and the exact
//! planner on one trajectory, as a table and methods.png.

use super::Failure;
use aeromanip::config::Config;
use aeromanip::kinematics::idx;
use aeromanip::planner::{plan, PlanOptions};
use aeromanip::tracker::{Tracker, TrackerParams};
use aeromanip_sitl::plot::{methods, MethodSample};
use anyhow::{anyhow, Context};
use std::path::PathBuf;

#[derive(clap::Args)]
pub struct Args {
    #[arg(long)]
    trajectory: PathBuf,
    /// Replay speed factor (default: the file's).
    #[arg(long)]
    speed: Option<f64>,
    /// Vehicle configuration (default: the embedded config/pelican.toml).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Directory for methods.png.
    #[arg(long)]
    out: PathBuf,
}

pub fn run(a: Args) -> Result<(), Failure> {
    let cfg = match &a.config {
        Some(p) => aeromanip_sitl::files::config(p)?,
        None => Config::embedded(),
    };
    let mut traj = aeromanip_sitl::files::trajectory(&a.trajectory)?;
    if let Some(k) = a.speed {
        if !(k > 0.0 && k.is_finite()) {
            return Err(Failure::Input(anyhow!(
                "--speed {k}: must be a positive factor"
            )));
        }
        traj = traj.with_speed(k);
    }
    let p = TrackerParams::from_config(&cfg);
    let n = (traj.duration() / p.dt).round() as usize;
    let mut tracker = Tracker::new(p.clone());
    let mut tracked = Vec::with_capacity(n + 1);
    for k in 0..=n {
        let t = k as f64 * p.dt;
        let pt = tracker
            .step(&traj.sample(t))
            .map_err(|e| Failure::Run(anyhow!("the tracker at t = {t:.3} s: {e}")))?;
        tracked.push(sample(t, &pt));
    }
    let planned = plan(&traj, &p, &PlanOptions::default())
        .map_err(|e| Failure::Run(anyhow!("the exact planner: {e}")))?;
    let planned_s: Vec<MethodSample> = planned
        .t
        .iter()
        .zip(&planned.points)
        .map(|(&t, pt)| sample(t, pt))
        .collect();
    let worst =
        |v: &[MethodSample], c: usize| v.iter().map(|s| s.residual[c].abs()).fold(0.0, f64::max);
    println!("{} at {}x, Δt = {} s", traj.name, traj.speed, p.dt);
    println!(
        "{:<22} {:>12} {:>12}",
        "method", "max |res 23|", "max |res 24|"
    );
    for (name, v) in [
        ("quasi-static tracker", &tracked),
        ("exact planner", &planned_s),
    ] {
        println!("{name:<22} {:>12.2e} {:>12.2e}", worst(v, 0), worst(v, 1));
    }
    std::fs::create_dir_all(&a.out)
        .with_context(|| format!("{}: cannot create", a.out.display()))?;
    let png = a.out.join("methods.png");
    methods(&png, &tracked, &planned_s).map_err(Failure::Run)?;
    println!("wrote {}", png.display());
    Ok(())
}

fn sample(t: f64, pt: &aeromanip::tracker::TrackPoint) -> MethodSample {
    MethodSample {
        t,
        sigma: [pt.q[idx::THETA], pt.q[idx::PHI]],
        residual: pt.residual,
    }
}
