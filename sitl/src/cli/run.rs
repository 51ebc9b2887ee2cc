//! `aeromanip-sitl run`: the live SITL (FCU over MAVLink/UDP, SSC-32 on a pty).

use super::Failure;
use aeromanip_sitl::live::{run as run_live, RunArgs, SitlConfig};
use anyhow::anyhow;
use std::path::PathBuf;

#[derive(clap::Args)]
pub struct Args {
    #[arg(long, default_value = "config/sitl.toml")]
    config: PathBuf,
    /// Once the daemon answers its samples (setpoints, or its LOCKSTEP
    /// marker with `tick = "telemetry"`), advance only when the answer to
    /// each sample has arrived.
    #[arg(long)]
    lockstep: bool,
    /// In lockstep, the run ends with an error when an answer takes longer
    /// (the first one: at least 60 s), s.
    #[arg(long, default_value_t = 10.0)]
    lockstep_timeout: f64,
    /// Real-time factor when not in lockstep.
    #[arg(long, default_value_t = 1.0)]
    speed: f64,
    /// Stop after this much simulated time, s.
    #[arg(long)]
    duration: Option<f64>,
    /// Directory for truth.csv and summary.json.
    #[arg(long)]
    out: Option<PathBuf>,
    /// Where telemetry goes (host:port), instead of the file's.
    #[arg(long)]
    fcu_address: Option<String>,
    /// The FCU's MAVLink on a serial line instead of UDP: a pty linked
    /// here (the daemon's `--fcu serial:PATH:BAUD`).
    #[arg(long)]
    fcu_serial: Option<PathBuf>,
    /// The serial line's baud rate: the SITL reads it at baud / 10 bytes/s.
    #[arg(long, default_value_t = 921_600)]
    fcu_baud: u32,
    /// Where the SSC-32 pty is linked, instead of the file's.
    #[arg(long)]
    servo_link: Option<String>,
    #[arg(long)]
    system_id: Option<u8>,
    #[arg(long)]
    seed: Option<u64>,
    /// Link faults, both ways, instead of the file's [faults.link]: the
    /// probability a datagram is lost.
    #[arg(long)]
    link_loss: Option<f64>,
    /// Added delay, ms.
    #[arg(long)]
    link_latency_ms: Option<f64>,
    /// Uniform extra delay up to this, ms (reorders datagrams).
    #[arg(long)]
    link_jitter_ms: Option<f64>,
    /// Probability a datagram arrives twice.
    #[arg(long)]
    link_duplicate: Option<f64>,
    /// Probability one byte of a datagram is flipped.
    #[arg(long)]
    link_corrupt: Option<f64>,
    /// The autopilot the FCU behaves as, instead of the file's `autopilot`.
    #[arg(long, value_enum)]
    autopilot: Option<aeromanip_sitl::fcu::Personality>,
}

pub fn run(a: Args) -> Result<(), Failure> {
    if !(a.speed > 0.0 && a.speed.is_finite()) {
        return Err(Failure::Input(anyhow!(
            "--speed {}: must be positive",
            a.speed
        )));
    }
    if !(a.lockstep_timeout > 0.0 && a.lockstep_timeout <= 3600.0) {
        return Err(Failure::Input(anyhow!(
            "--lockstep-timeout {}: must lie in (0, 3600] s",
            a.lockstep_timeout
        )));
    }
    if !(1200..=4_000_000).contains(&a.fcu_baud) {
        return Err(Failure::Input(anyhow!(
            "--fcu-baud {}: must lie in [1200, 4000000]",
            a.fcu_baud
        )));
    }
    let (cfg, vehicle) = SitlConfig::load(&a.config)?;
    let given = [
        a.link_loss,
        a.link_latency_ms,
        a.link_jitter_ms,
        a.link_duplicate,
        a.link_corrupt,
    ];
    let link_faults = given.iter().any(Option::is_some).then(|| {
        let f = &cfg.faults.link;
        aeromanip_sitl::live::link_faults::LinkFaults {
            loss: a.link_loss.unwrap_or(f.loss),
            latency_ms: a.link_latency_ms.unwrap_or(f.latency_ms),
            jitter_ms: a.link_jitter_ms.unwrap_or(f.jitter_ms),
            duplicate: a.link_duplicate.unwrap_or(f.duplicate),
            corrupt: a.link_corrupt.unwrap_or(f.corrupt),
            seed: f.seed,
            from: f.from,
            until: f.until,
        }
    });
    if let Some(f) = &link_faults {
        f.check()
            .map_err(|e| Failure::Input(anyhow!("--link-*: {e}")))?;
    }
    let args = RunArgs {
        lockstep: a.lockstep,
        lockstep_timeout: std::time::Duration::from_secs_f64(a.lockstep_timeout),
        speed: a.speed,
        duration: a.duration,
        out: a.out,
        fcu_address: a.fcu_address,
        fcu_serial: a.fcu_serial.map(|p| (p, a.fcu_baud)),
        servo_link: a.servo_link,
        system_id: a.system_id,
        seed: a.seed,
        link_faults,
        autopilot: a.autopilot,
    };
    let s = run_live(&cfg, &vehicle, &args).map_err(Failure::Run)?;
    println!("{}", serde_json::to_string(&s).expect("serialises"));
    eprintln!(
        "sitl: {:.1} s simulated in {:.1} s wall ({:.1}x); setpoint latency median {:.3} ms, p99 {:.3} ms over {} samples",
        s.sim_seconds,
        s.wall_seconds,
        s.sim_seconds / s.wall_seconds.max(1e-9),
        s.latency_median_ms,
        s.latency_p99_ms,
        s.latency_samples
    );
    Ok(())
}
