//! `aeromanip-sitl sweep`: N perturbed runs in parallel, their distribution.

use super::Failure;
use aeromanip_sitl::sim::scenario::{Orientation, Scenario};
use aeromanip_sitl::sim::sweep::{median_worst, sweep, SweepOptions, SweepRun};
use aeromanip_sitl::sim::sweep_file::{fnv1a, Shard, SweepFile, SweepHeader};
use anyhow::{anyhow, Context};
use std::path::PathBuf;
use std::time::Instant;

#[derive(clap::Args)]
pub struct Args {
    #[arg(long)]
    scenario: PathBuf,
    #[arg(long)]
    runs: u64,
    /// Largest relative error of each plant parameter.
    #[arg(long, default_value_t = 0.2)]
    spread: f64,
    #[arg(long, value_enum, default_value = "fixed")]
    orientation: Orientation,
    #[arg(long)]
    no_dob: bool,
    /// Let a wrong KFj also scale each rotor's force per command (stricter
    /// than the paper's model, where inputs are forces).
    #[arg(long)]
    thrust_errors: bool,
    /// The mixer's desaturation (default: the vehicle file's).
    #[arg(long, value_enum)]
    mixer: Option<super::MixerArg>,
    #[arg(long)]
    gains: Option<PathBuf>,
    /// Worker threads (default: every core).
    #[arg(long)]
    threads: Option<usize>,
    /// Run only shard I of N (the runs i with i mod N = I), for a job
    /// array across machines; `sweep-merge` joins the shards' sweep.json.
    #[arg(long, default_value = "0/1")]
    shard: Shard,
    /// Write sweep.json (every run's perturbation and metrics) here.
    #[arg(long)]
    out: Option<PathBuf>,
}

pub fn run(a: Args) -> Result<(), Failure> {
    if a.runs == 0 || a.runs > 100_000 {
        return Err(Failure::Input(anyhow!(
            "--runs {}: must lie in [1, 100000]",
            a.runs
        )));
    }
    if !(0.0..0.9).contains(&a.spread) {
        return Err(Failure::Input(anyhow!(
            "--spread {}: must lie in [0, 0.9)",
            a.spread
        )));
    }
    let s = Scenario::load(&a.scenario, a.orientation, a.gains.as_deref())?;
    let threads = a.threads.unwrap_or_else(|| {
        std::thread::available_parallelism()
            .map(|n| n.get())
            .unwrap_or(1)
    });
    let t0 = Instant::now();
    let so = SweepOptions {
        runs: a.runs,
        shard: a.shard,
        spread: a.spread,
        no_dob: a.no_dob,
        thrust_errors: a.thrust_errors,
        threads,
        desaturation: a.mixer.map(Into::into),
    };
    let bar = super::progress::bar(a.shard.len(a.runs), "sweep", "runs");
    let runs = sweep(&s, &so, &|_| bar.inc(1));
    bar.finish_and_clear();
    let wall = t0.elapsed().as_secs_f64();
    let header = SweepHeader {
        scenario: a.scenario.display().to_string(),
        inputs_fnv1a: fnv1a(inputs(&s).as_bytes()),
        runs: a.runs,
        spread: a.spread,
        orientation: format!("{:?}", a.orientation).to_lowercase(),
        no_dob: a.no_dob,
        thrust_errors: a.thrust_errors,
        mixer: format!(
            "{:?}",
            so.desaturation.unwrap_or(s.config.limits.desaturation)
        )
        .to_lowercase(),
        shard: a.shard,
    };
    let file = SweepFile {
        sweep: header,
        runs,
    };
    if a.shard.count > 1 {
        println!("shard {} of the {} runs", a.shard, a.runs);
    }
    println!(
        "{} runs on {threads} threads in {wall:.2} s wall",
        file.runs.len()
    );
    conclude(&file, a.out.as_deref())
}

/// Everything the runs depend on, as loaded (not the paths it was given
/// by, nor the daemon's settings, which hold the signing passphrase).
fn inputs(s: &Scenario) -> String {
    let c = &s.config;
    format!(
        "{:?}",
        (
            &s.file,
            &s.gains,
            &s.trajectory,
            (&c.environment, &c.vehicle, &c.arm, &c.limits),
            (&c.control, &c.servos, &c.ik),
        )
    )
}

/// Print the report, write sweep.json into `out`, and fail if a plant that
/// can hover was lost.
pub fn conclude(file: &SweepFile, out: Option<&std::path::Path>) -> Result<(), Failure> {
    let runs = &file.runs;
    print!("{}", report(runs, file.sweep.spread));
    if file.sweep.thrust_errors {
        println!("rotor thrust per command off by the KFj factor too");
    }
    if let Some(dir) = out {
        std::fs::create_dir_all(dir)
            .with_context(|| format!("{}: cannot create", dir.display()))?;
        let json = serde_json::to_string_pretty(file).expect("serialises");
        std::fs::write(dir.join("sweep.json"), json + "\n").context("sweep.json")?;
        println!("wrote {}", dir.join("sweep.json").display());
    }
    let failed = unexplained_failures(runs);
    if failed > 0 {
        return Err(Failure::Run(anyhow!(
            "{failed} of {} runs stopped early with a plant that can hover",
            runs.len()
        )));
    }
    Ok(())
}

pub fn report(runs: &[SweepRun], spread: f64) -> String {
    let limit = runs
        .first()
        .map(|r| r.metrics.rotor_limit_n)
        .unwrap_or(f64::INFINITY);
    // Median and worst of all runs, and the worst of the plants that can hover.
    let col = |f: &dyn Fn(&SweepRun) -> f64| {
        let (m, w) = median_worst(runs.iter().map(f).collect());
        let hoverable = runs.iter().filter(|r| r.can_hover);
        (m, w, median_worst(hoverable.map(f).collect()).1)
    };
    let recov = |r: &SweepRun, pos: bool| {
        r.metrics
            .recovery
            .iter()
            .map(|x| if pos { x.pos_s } else { x.ori_s }.unwrap_or(f64::INFINITY))
            .fold(0.0, f64::max)
    };
    let payload_phase = |r: &SweepRun| {
        r.metrics
            .phases
            .iter()
            .find(|p| (p.from - 20.0).abs() < 1e-9)
            .map(|p| p.errors.pos_rms_m)
            .unwrap_or(f64::NAN)
    };
    let rows: Vec<(&str, (f64, f64, f64))> = vec![
        (
            "pos RMS after 5 s (m)",
            col(&|r| r.metrics.tracking.pos_rms_m),
        ),
        (
            "pos peak after 5 s (m)",
            col(&|r| r.metrics.tracking.pos_peak_m),
        ),
        ("pos RMS 20–40 s (m)", col(&payload_phase)),
        (
            "ori RMS after 5 s (deg)",
            col(&|r| r.metrics.tracking.ori_rms_deg),
        ),
        (
            "ori peak after 5 s (deg)",
            col(&|r| r.metrics.tracking.ori_peak_deg),
        ),
        ("slowest pos recovery (s)", col(&|r| recov(r, true))),
        ("slowest ori recovery (s)", col(&|r| recov(r, false))),
        (
            "largest rotor force (N)",
            col(&|r| r.metrics.max_rotor_force_n),
        ),
        (
            "largest joint-1 torque (N·m)",
            col(&|r| r.metrics.max_joint_torque_nm[0]),
        ),
        (
            "largest joint-2 torque (N·m)",
            col(&|r| r.metrics.max_joint_torque_nm[1]),
        ),
        ("time saturated (s)", col(&|r| r.metrics.saturated_s)),
    ];
    let mut o = format!(
        "sweep: {} runs, every parameter within ±{:.0} %\n",
        runs.len(),
        spread * 100.0
    );
    o.push_str(&format!(
        "{:<30} {:>10} {:>10} {:>18}\n",
        "metric", "median", "worst", "worst (hoverable)"
    ));
    for (name, (m, w, wh)) in rows {
        o.push_str(&format!("{name:<30} {m:>10.4} {w:>10.4} {wh:>18.4}\n"));
    }
    let stopped: Vec<&SweepRun> = runs.iter().filter(|r| r.stopped.is_some()).collect();
    let infeasible = runs.iter().filter(|r| !r.can_hover).count();
    o.push_str(&format!(
        "completed {} of {}; {} plant(s) cannot hover with the payload within their rotor ({limit} N command) and joint limits\n",
        runs.len() - stopped.len(),
        runs.len(),
        infeasible
    ));
    for r in stopped {
        o.push_str(&format!(
            "  run {}: {} (hover needs {:.2} N of {:.2} N on its busiest rotor{})\n",
            r.run,
            r.stopped.as_deref().unwrap_or(""),
            r.hover_need_n,
            r.hover_limit_n,
            if !r.can_hover {
                ": beyond the limit, no controller can hold it"
            } else {
                ""
            }
        ));
    }
    o
}

/// Runs that stopped although their plant can hover within the limits.
pub fn unexplained_failures(runs: &[SweepRun]) -> usize {
    runs.iter()
        .filter(|r| r.stopped.is_some() && r.can_hover)
        .count()
}
