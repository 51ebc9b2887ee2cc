//! `aeromanip-sitl sim`: one closed-loop run with plots and a metrics table.

use super::Failure;
use aeromanip_sitl::files;
use aeromanip_sitl::live::SitlConfig;
use aeromanip_sitl::plant::PlantParams;
use aeromanip_sitl::plot;
use aeromanip_sitl::sim::closed_loop::{run as run_loop, FcuModel, RunOptions};
use aeromanip_sitl::sim::log::write_csv;
use aeromanip_sitl::sim::scenario::{Orientation, Scenario};
use aeromanip_sitl::sim::sweep::Perturbation;
use anyhow::{anyhow, Context};
use std::path::PathBuf;

#[derive(clap::Args)]
pub struct SimArgs {
    #[arg(long)]
    scenario: PathBuf,
    #[arg(long, value_enum, default_value = "fixed")]
    orientation: Orientation,
    /// Run the PD loops without the observers (nominal feed-forward kept).
    #[arg(long)]
    no_dob: bool,
    /// A gains file instead of the scenario's.
    #[arg(long)]
    gains: Option<PathBuf>,
    /// Control and sensing rate, Hz, instead of the gains file's.
    #[arg(long)]
    rate: Option<f64>,
    /// Noise seed instead of the scenario's.
    #[arg(long)]
    seed: Option<u64>,
    /// Fly against the plant of run N of `sweep` (same spread and seed).
    #[arg(long)]
    sweep_run: Option<u64>,
    /// The sweep's spread, with --sweep-run.
    #[arg(long, default_value_t = 0.2)]
    spread: f64,
    /// The sweep's --thrust-errors, with --sweep-run.
    #[arg(long)]
    thrust_errors: bool,
    /// The mixer's desaturation (default: the vehicle file's).
    #[arg(long, value_enum)]
    mixer: Option<super::MixerArg>,
    /// References from the exact planner, planned before the run, instead
    /// of the quasi-static tracker's.
    #[arg(long)]
    planned: bool,
    /// Which σb the IK solves at, instead of the scenario's.
    #[arg(long, value_enum)]
    ik_sigma: Option<aeromanip_sitl::sim::scenario::IkSigma>,
    /// Measurement noise standard deviation instead of the scenario's.
    #[arg(long)]
    noise_std: Option<f64>,
    /// Measurement noise mean instead of the scenario's.
    #[arg(long, allow_negative_numbers = true)]
    noise_mean: Option<f64>,
    /// Fly as the daemon does, through the emulated FCU and servos of this
    /// SITL config (config/sitl.toml): rate setpoints, the vehicle's daemon
    /// settings and gains file.
    #[arg(long)]
    fcu: Option<PathBuf>,
    /// Directory for log.csv, metrics.json and the plots.
    #[arg(long)]
    out: PathBuf,
}

/// The SITL's FCU and servos; the daemon's gains file replaces the
/// scenario's tuning (and rate), as the daemon flies it.
fn fcu_model(path: &std::path::Path, s: &mut Scenario) -> Result<FcuModel, Failure> {
    let (sitl, vehicle) = SitlConfig::load(path).map_err(Failure::Input)?;
    let dir = path.parent().unwrap_or(std::path::Path::new("."));
    let gains = files::gains(&dir.join(&vehicle.daemon.gains)).map_err(Failure::Input)?;
    s.gains.control = gains.control;
    s.gains.name = format!("{} through the FCU", gains.name);
    s.gains.rate_hz = sitl.rate_hz;
    Ok(FcuModel {
        fcu: sitl.fcu,
        servos: sitl.servos,
        daemon: vehicle.daemon,
    })
}

pub fn run(a: SimArgs) -> Result<(), Failure> {
    let mut s = Scenario::load(&a.scenario, a.orientation, a.gains.as_deref())?;
    if let Some(v) = a.ik_sigma {
        s.file.ik_sigma = v;
    }
    if let Some(v) = a.noise_std {
        if !(v >= 0.0 && v.is_finite()) {
            return Err(Failure::Input(anyhow!(
                "--noise-std {v}: must be a finite number ≥ 0"
            )));
        }
        s.file.noise.std = v;
    }
    if let Some(v) = a.noise_mean {
        if !v.is_finite() {
            return Err(Failure::Input(anyhow!("--noise-mean {v}: must be finite")));
        }
        s.file.noise.mean = v;
    }
    if let Some(r) = a.rate {
        if !(r > 0.0 && r.is_finite()) {
            return Err(Failure::Input(anyhow!(
                "--rate {r}: must be a positive number of Hz"
            )));
        }
    }
    std::fs::create_dir_all(&a.out)
        .with_context(|| format!("{}: cannot create", a.out.display()))?;
    let perturbed = a.sweep_run.map(|i| {
        let p = Perturbation::draw(i, a.spread, s.file.noise.seed);
        (
            p.noise_seed,
            p.apply(&PlantParams::from_config(&s.config), a.thrust_errors),
        )
    });
    let fcu = match &a.fcu {
        Some(p) => Some(fcu_model(p, &mut s)?),
        None => None,
    };
    let opts = RunOptions {
        fcu,
        no_dob: a.no_dob,
        seed: a.seed.or(perturbed.as_ref().map(|p| p.0)),
        plant: perturbed.map(|p| p.1),
        rate_hz: a.rate,
        log: true,
        desaturation: a.mixer.map(Into::into),
        planned: a.planned,
        ..Default::default()
    };
    let res = run_loop(&s, &opts, super::progress::fraction("sim", s.file.duration))
        .map_err(Failure::Run)?;
    let csv = a.out.join("log.csv");
    let f =
        std::fs::File::create(&csv).with_context(|| format!("{}: cannot create", csv.display()))?;
    write_csv(std::io::BufWriter::new(f), &res.rows)
        .with_context(|| format!("{}: write failed", csv.display()))?;
    let events: Vec<f64> = s.file.events.iter().map(|e| e.at()).collect();
    let lim = &s.config;
    plot::pose(&a.out.join("pose.png"), &res.rows, &events).map_err(Failure::Run)?;
    plot::effort(
        &a.out.join("effort.png"),
        &res.rows,
        lim.vehicle.max_rotor_thrust,
        lim.limits.joint_torque,
    )
    .map_err(Failure::Run)?;
    plot::trajectory(&a.out.join("trajectory.png"), &res.rows).map_err(Failure::Run)?;
    let json = serde_json::to_string_pretty(&res.metrics).expect("metrics serialise");
    std::fs::write(a.out.join("metrics.json"), json + "\n").context("metrics.json")?;
    println!(
        "scenario {} ({}), gains {} at {} Hz{}, noise mean {} std {}, seed {}",
        s.file.name,
        match a.orientation {
            Orientation::Fixed => "fixed orientation",
            Orientation::Quintic => "quintic orientation",
        },
        s.gains.name,
        res.rate_hz,
        if a.no_dob { ", observers off" } else { "" },
        s.file.noise.mean,
        s.file.noise.std,
        a.seed.unwrap_or(s.file.noise.seed)
    );
    print!("{}", res.metrics.table());
    println!(
        "simulated {} ticks in {:.3} s wall ({:.1}× real time); IK fallbacks to the plan: {}",
        res.ticks,
        res.wall,
        res.ticks as f64 / res.rate_hz / res.wall,
        res.ik_fallbacks
    );
    println!("wrote {}", a.out.display());
    if let Some((t, why)) = res.stopped {
        return Err(Failure::Run(anyhow!("stopped at t = {t:.3} s: {why}")));
    }
    Ok(())
}
