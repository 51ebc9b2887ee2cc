//! `aeromanip run` (the daemon) and `aeromanip demo` (the daemon against the
//! SITL, one command).

use crate::daemon::{self, Options};
use crate::files::Source;
use aeromanip::config::{Config, TickSource};
use aeromanip::flight::demo_flight::DemoFlight;
use anyhow::{bail, Context, Result};
use std::io::IsTerminal;
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::{Duration, Instant};

#[derive(Debug, clap::Args)]
pub struct RunArgs {
    /// FCU address instead of daemon.fcu (udpin:host:port, udpout:host:port, serial:/dev/ttyX:baud).
    #[arg(long)]
    pub fcu: Option<String>,
    /// GCS endpoint instead of daemon.gcs (repeat for several).
    #[arg(long)]
    pub gcs: Option<Vec<String>>,
    /// Directory of the parameter file and signing timestamps instead of daemon.state_dir.
    #[arg(long)]
    pub state_dir: Option<PathBuf>,
    /// Signing key file (64 hex digits) instead of daemon.signing.key_file.
    #[arg(long)]
    pub signing_key_file: Option<PathBuf>,
    /// Signing policy of the GCS links: off, accept_unsigned, require.
    #[arg(long)]
    pub signing: Option<String>,
    /// Don't route between the FCU and the GCS links (mavlink-router does it).
    #[arg(long)]
    pub no_forward: bool,
    /// Let unsigned peers of every ground-station endpoint command the
    /// vehicle (daemon.signing.insecure; warned at start and to each peer).
    #[arg(long)]
    pub insecure: bool,
    /// Servo serial device instead of daemon.servo_port.
    #[arg(long)]
    pub servo_port: Option<String>,
    /// Tick on the FCU's HIGHRES_IMU samples (lockstep SITL) instead of a timer.
    #[arg(long)]
    pub tick_on_telemetry: bool,
    /// Control rate (timer) instead of daemon.rate_hz.
    #[arg(long, allow_negative_numbers = true)]
    pub rate: Option<f64>,
    /// Telemetry rate asked of the FCU instead of daemon.telemetry_hz.
    #[arg(long, allow_negative_numbers = true)]
    pub telemetry_hz: Option<f64>,
    /// Log directory instead of daemon.log_dir.
    #[arg(long)]
    pub log_dir: Option<PathBuf>,
    /// What the FCU is sent instead of daemon.actuation: rates or attitude.
    #[arg(long)]
    pub actuation: Option<String>,
    /// The FCU's autopilot instead of daemon.profile: px4 or ardupilot.
    #[arg(long)]
    pub profile: Option<String>,
    /// The controller tuning instead of daemon.gains: a file (relative to
    /// the configuration's), or one shipped, e.g. gains/px4_sih.toml.
    #[arg(long)]
    pub gains: Option<String>,
}

pub fn init_tracing() {
    let filter =
        tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into());
    // Colour only on a terminal: a log file or journald gets plain lines.
    use std::io::IsTerminal;
    let _ = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_ansi(std::io::stderr().is_terminal())
        .with_target(false)
        .try_init();
}

fn apply(cfg: &mut Config, a: &RunArgs) -> Result<()> {
    let d = &mut cfg.daemon;
    if let Some(v) = &a.fcu {
        d.fcu = v.clone();
    }
    if let Some(v) = &a.gcs {
        d.gcs = v
            .iter()
            .map(|a| aeromanip::config::GcsLink::new(a))
            .collect();
    }
    if let Some(p) = &a.state_dir {
        d.state_dir = p.display().to_string();
    }
    if let Some(p) = &a.signing_key_file {
        d.signing.key_file = Some(p.display().to_string());
        d.signing.passphrase = None;
    }
    if let Some(s) = &a.signing {
        d.signing.gcs = match s.as_str() {
            "off" => aeromanip::mav::signing::Policy::Off,
            "accept_unsigned" => aeromanip::mav::signing::Policy::AcceptUnsigned,
            "require" => aeromanip::mav::signing::Policy::Require,
            _ => bail!("--signing {s:?}: expected off, accept_unsigned or require"),
        };
    }
    if a.no_forward {
        d.forward = false;
    }
    if a.insecure {
        d.signing.insecure = true;
    }
    if let Some(v) = &a.servo_port {
        d.servo_port = v.clone();
    }
    if a.tick_on_telemetry {
        d.tick = TickSource::Telemetry;
    }
    if let Some(r) = a.rate {
        d.rate_hz = r;
    }
    if let Some(r) = a.telemetry_hz {
        d.telemetry_hz = r;
    }
    if let Some(l) = &a.log_dir {
        d.log_dir = l.display().to_string();
    }
    if let Some(g) = &a.gains {
        d.gains = g.clone();
    }
    if let Some(m) = &a.actuation {
        d.actuation = match m.as_str() {
            "rates" => aeromanip::config::ActuationMode::Rates,
            "attitude" => aeromanip::config::ActuationMode::Attitude,
            _ => bail!("--actuation {m:?}: expected rates or attitude"),
        };
    }
    if let Some(p) = &a.profile {
        d.profile = aeromanip::config::Profile::parse(p)
            .with_context(|| format!("--profile {p:?}: expected px4 or ardupilot"))?;
    }
    // The same ranges as the configuration file's (and the parameters').
    if let Some(p) = cfg.check_daemon_keys().first() {
        let flag = match p.key.as_str() {
            "daemon.rate_hz" => " (--rate)",
            "daemon.telemetry_hz" => " (--telemetry-hz)",
            _ => "",
        };
        bail!("command line: {p}{flag}");
    }
    Ok(())
}

pub fn run(mut cfg: Config, config_path: &Option<PathBuf>, a: &RunArgs) -> Result<ExitCode> {
    apply(&mut cfg, a)?;
    init_tracing();
    let opts = Options {
        source: Source::of(config_path.as_deref()),
        log_dir: PathBuf::from(&cfg.daemon.log_dir),
        script: None,
    };
    let rt = runtime(&cfg)?;
    rt.block_on(daemon::run_until_signal(cfg, opts))?;
    Ok(ExitCode::SUCCESS)
}

/// The daemon's runtime. In lockstep (`tick = "telemetry"`, the SITL on
/// loopback) one thread: a tick's sample, control step and answer then
/// never cross threads, which cut the sample-to-answer latency from 54 to
/// 34 µs and raised the demo from 9× to 12× real time. In real time, two
/// workers, so that a long control step never delays the router.
fn runtime(cfg: &Config) -> Result<tokio::runtime::Runtime> {
    let rt = if cfg.daemon.tick == TickSource::Telemetry {
        tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()?
    } else {
        tokio::runtime::Builder::new_multi_thread()
            .worker_threads(2)
            .enable_all()
            .build()?
    };
    Ok(rt)
}

/// `aeromanip params`: the table docs/mavlink.md holds.
pub fn params(mut cfg: Config, config_path: &Option<PathBuf>) -> Result<ExitCode> {
    crate::files::apply_gains(&mut cfg, &Source::of(config_path.as_deref()))?;
    let t = aeromanip::params::ParamTable::new(1 + cfg.daemon.trajectories.len());
    print!("{}", aeromanip::params::markdown_table(&t, &cfg));
    Ok(ExitCode::SUCCESS)
}

#[derive(Debug, clap::Args)]
pub struct DemoArgs {
    /// Run directory (default runs/demo-<unix time>).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Real time at 250 Hz instead of lockstep at 1 kHz.
    #[arg(long)]
    pub realtime: bool,
    /// The SITL binary (default: next to this one).
    #[arg(long)]
    pub sitl: Option<PathBuf>,
    #[arg(long, default_value = "config/sitl.toml")]
    pub sitl_config: PathBuf,
    /// GCS address (a ground station may attach here at any time).
    #[arg(long, default_value = "udpout:127.0.0.1:14550")]
    pub gcs: String,
    /// The emulated FCU's autopilot, and the daemon's profile: px4 or
    /// ardupilot.
    #[arg(long, default_value = "px4")]
    pub autopilot: String,
}

fn free_udp_port() -> Result<u16> {
    let s = std::net::UdpSocket::bind("127.0.0.1:0")?;
    Ok(s.local_addr()?.port())
}

pub fn demo(mut cfg: Config, config_path: &Option<PathBuf>, a: &DemoArgs) -> Result<ExitCode> {
    init_tracing();
    let out = a.out.clone().unwrap_or_else(|| {
        let secs = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.as_secs())
            .unwrap_or(0);
        PathBuf::from(format!("runs/demo-{secs}"))
    });
    std::fs::create_dir_all(&out).with_context(|| format!("{}: cannot create", out.display()))?;
    let sitl = match &a.sitl {
        Some(p) => p.clone(),
        None => std::env::current_exe()?.with_file_name("aeromanip-sitl"),
    };
    if !sitl.exists() {
        bail!(
            "{}: no SITL binary (build it: cargo build --release --workspace)",
            sitl.display()
        );
    }
    cfg.daemon.profile = aeromanip::config::Profile::parse(&a.autopilot)
        .with_context(|| format!("--autopilot {:?}: expected px4 or ardupilot", a.autopilot))?;
    let port = free_udp_port()?;
    let servo = out.join("ssc32");
    cfg.daemon.fcu = format!("udpin:127.0.0.1:{port}");
    cfg.daemon.gcs = vec![aeromanip::config::GcsLink::new(&a.gcs)];
    cfg.daemon.servo_port = servo.display().to_string();
    cfg.daemon.log_dir = out.display().to_string();
    if a.realtime {
        cfg.daemon.tick = TickSource::Timer;
        cfg.daemon.rate_hz = 250.0;
        cfg.daemon.telemetry_hz = 250.0;
    } else {
        cfg.daemon.tick = TickSource::Telemetry;
        cfg.daemon.telemetry_hz = 1000.0;
    }
    let mut cmd = std::process::Command::new(&sitl);
    cmd.args(["run", "--config"])
        .arg(&a.sitl_config)
        .args([
            "--fcu-address",
            &format!("127.0.0.1:{port}"),
            "--servo-link",
        ])
        .arg(&servo)
        .args(["--autopilot", &a.autopilot])
        .arg("--out")
        .arg(out.join("sitl"));
    if !a.realtime {
        // Strict lockstep: the plant holds t = 0 until the daemon's first
        // answer, then waits for the answer to every sample.
        cmd.arg("--lockstep");
    }
    let log = std::fs::File::create(out.join("sitl.log"))?;
    cmd.stderr(log).stdout(std::process::Stdio::piped());
    let child = cmd
        .spawn()
        .with_context(|| format!("{}: cannot start", sitl.display()))?;
    tracing::info!(sitl = %sitl.display(), pid = child.id(), port, run = %out.display(), "SITL started");

    let opts = Options {
        source: Source::of(config_path.as_deref()),
        log_dir: out.clone(),
        script: Some(DemoFlight::new(DEMO_TAKEOFF_AT)),
    };
    let rt = runtime(&cfg)?;
    let wall = Instant::now();
    let flown = rt.block_on(fly_demo(cfg, opts));
    // Stop the SITL and collect its summary.
    // SAFETY: sending SIGTERM to our own child.
    unsafe {
        libc::kill(child.id() as i32, libc::SIGTERM);
    }
    let output = child.wait_with_output()?;
    let wall = wall.elapsed().as_secs_f64();
    flown?;
    let summary: serde_json::Value =
        serde_json::from_slice(&output.stdout).unwrap_or(serde_json::Value::Null);
    let score = std::process::Command::new(&sitl)
        .args(["score", "--truth"])
        .arg(out.join("sitl/truth.csv"))
        .arg("--daemon-log")
        .arg(out.join("daemon.csv"))
        .arg("--out")
        .arg(&out)
        .status()?;
    let sim = summary["sim_seconds"].as_f64().unwrap_or(f64::NAN);
    println!(
        "demo: {:.1} s flown in {:.1} s wall ({:.1}x real time); setpoint latency median {:.3} ms, p99 {:.3} ms ({} samples); run directory {}",
        sim,
        wall,
        sim / wall,
        summary["latency_median_ms"].as_f64().unwrap_or(f64::NAN),
        summary["latency_p99_ms"].as_f64().unwrap_or(f64::NAN),
        summary["latency_samples"],
        out.display()
    );
    Ok(if score.success() {
        ExitCode::SUCCESS
    } else {
        ExitCode::from(1)
    })
}

/// The demo's flight (`flight::demo_flight`) starts at this flight time, s:
/// the take-off is asked for then, and again while it is not ready.
const DEMO_TAKEOFF_AT: f64 = 2.0;
/// The SITL's FCU and SSC-32 answer the demo within this.
const CONNECT_LIMIT: Duration = Duration::from_secs(30);

/// The demo flight: the control task flies the script; this waits for its
/// end, showing the progress.
async fn fly_demo(cfg: Config, opts: Options) -> Result<()> {
    let (h, joined) = daemon::start(cfg, opts).await?;
    let tty = std::io::stderr().is_terminal();
    let mut rx = h.state.clone();
    let mut last_print = Instant::now();
    let started = Instant::now();
    let result = loop {
        let s = *rx.borrow();
        if !(s.fcu_system.is_some() && s.servo_alive) && started.elapsed() > CONNECT_LIMIT {
            break Err(anyhow::anyhow!(
                "demo: no FCU or no servo controller after {} s (the SITL's log says why)",
                CONNECT_LIMIT.as_secs()
            ));
        }
        match s.script_ended {
            Some(true) => break Ok(()),
            Some(false) => {
                break Err(anyhow::anyhow!(
                    "demo: the flight failed (the log says why)"
                ))
            }
            None => {}
        }
        if started.elapsed() > Duration::from_secs(600) {
            break Err(anyhow::anyhow!(
                "demo: no end in 600 s ({} at t = {:.1} s)",
                s.state,
                s.time
            ));
        }
        if last_print.elapsed() > Duration::from_millis(500) {
            last_print = Instant::now();
            if tty {
                eprint!(
                    "\rdemo: {} trajectory {:5.1} / {:.0} s  ",
                    s.state, s.trajectory_time, s.trajectory_duration
                );
            } else {
                tracing::info!(state = %s.state, trajectory_time = s.trajectory_time, "demo progress");
            }
        }
        let _ = tokio::time::timeout(Duration::from_millis(100), rx.changed()).await;
    };
    if tty {
        eprintln!();
    }
    let _ = h.shutdown.send(true);
    joined.await??;
    result
}
