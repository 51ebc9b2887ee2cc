//! `aeromanip-sitl run`: the plant behind a real MAVLink/UDP FCU and a real
//! pseudo-terminal SSC-32, in real time or in lockstep with the daemon.
//!
//! - [`vehicle`]: the plant, the emulated FCU, the SSC-32 and its servos,
//!   events and noise, with no I/O;
//! - [`telemetry`]: the FCU's sensor messages in NED/FRD (its own conversion);
//! - [`link`]: the UDP link; [`lockstep`]: which samples wait for an answer;
//! - `run` here: the loop that paces them in real time or in lockstep.

pub mod fcu_faults;
pub mod link;
pub mod link_faults;
pub mod lockstep;
pub mod servo_faults;
pub mod telemetry;
pub mod vehicle;
pub mod wire;

use crate::fcu::control::FcuGains;
use crate::fcu::LossAction;
use crate::plant::contact::Ground;
use crate::pty::{Line, Pty};
use crate::sim::scenario::{Event, NoiseSpec};
use aeromanip::config::Config;
use aeromanip::control::ThrustCurve;
use anyhow::{Context, Result};
use link::Link;
use lockstep::Lockstep;
use serde::Deserialize;
use std::io::Write;
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};
pub use vehicle::Vehicle;

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SitlConfig {
    pub name: String,
    /// Vehicle file (relative to this file); the embedded one if absent.
    pub vehicle: Option<String>,
    pub system_id: u8,
    /// Where telemetry goes: the daemon's FCU port.
    pub fcu_address: String,
    /// Our own socket.
    pub bind: String,
    /// Where the SSC-32's pty is linked.
    pub servo_link: String,
    pub rate_hz: f64,
    pub substeps: usize,
    /// RK4 steps per tick with every foot clear of the ground (`substeps`
    /// if absent).
    #[serde(default)]
    pub air_substeps: Option<usize>,
    pub motor_time_constant: f64,
    pub truth_rate_hz: f64,
    pub start: Start,
    pub noise: NoiseSpec,
    pub ground: Ground,
    /// Which autopilot the emulated FCU behaves as (`--autopilot`).
    #[serde(default)]
    pub autopilot: crate::fcu::Personality,
    pub fcu: FcuSpec,
    pub servos: ServoSpec,
    pub payload: PayloadSpec,
    /// Timed events, at simulated time (the gripper and
    /// MAV_CMD_INJECT_FAILURE cause them too).
    #[serde(default)]
    pub events: Vec<Event>,
    #[serde(default)]
    pub faults: Faults,
}

/// Injected faults (none by default).
#[derive(Debug, Clone, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Faults {
    /// The FCU's MAVLink link, both ways.
    #[serde(default)]
    pub link: link_faults::LinkFaults,
    /// The SSC-32's line, each fault for its window of simulated time.
    #[serde(default)]
    pub servo: Vec<servo_faults::ServoFault>,
    /// The FCU itself (a reboot), at simulated time.
    #[serde(default)]
    pub fcu: Vec<fcu_faults::FcuFault>,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Start {
    pub position: [f64; 2],
    pub yaw_deg: f64,
    pub joints_deg: [f64; 2],
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FcuSpec {
    /// COM_OF_LOSS_T, s.
    pub com_of_loss_t: f64,
    pub loss_action: LossAction,
    /// The actuator factor MAV_CMD_INJECT_FAILURE applies.
    pub injected_loss: f64,
    /// The bare quadrotor's inertia, as the FCU's rate loop assumes it.
    pub inertia: [f64; 3],
    /// The true thrust curve (the daemon is configured with a guess).
    pub thrust_curve: ThrustCurve,
    pub gains: FcuGains,
    /// PX4-like estimate drift on the position and velocity it reports
    /// (none by default: the paper's white noise only).
    #[serde(default)]
    pub estimate_drift: Option<crate::fcu::estimate::DriftSpec>,
    /// ArduCopter's timings and parameters (with `autopilot = "ardupilot"`).
    #[serde(default)]
    pub ardupilot: crate::fcu::ardupilot::ArduSpec,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ServoSpec {
    /// N·m/rad and N·m·s/rad of each servo's internal loop.
    pub stiffness: f64,
    pub damping: f64,
    pub deadband_us: f64,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PayloadSpec {
    /// kg, grasped when the gripper closes and let go when it opens.
    pub mass: f64,
}

impl SitlConfig {
    pub fn load(path: &Path) -> Result<(SitlConfig, Config)> {
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("{}: cannot read", path.display()))?;
        let mut c: SitlConfig = toml::from_str(&text)
            .with_context(|| format!("{}: not a valid SITL configuration", path.display()))?;
        c.fcu.gains.max_tilt = c.fcu.gains.max_tilt.to_radians();
        let vehicle = match &c.vehicle {
            Some(v) => crate::files::config(&path.parent().unwrap_or(Path::new(".")).join(v))?,
            None => Config::embedded(),
        };
        anyhow::ensure!(
            c.rate_hz >= 100.0 && c.rate_hz <= 20_000.0,
            "{}: rate_hz = {} must lie in [100, 20000]",
            path.display(),
            c.rate_hz
        );
        anyhow::ensure!(
            (1..=100).contains(&c.substeps),
            "{}: substeps = {} must lie in [1, 100]",
            path.display(),
            c.substeps
        );
        if let Some(n) = c.air_substeps {
            anyhow::ensure!(
                (1..=100).contains(&n),
                "{}: air_substeps = {n} must lie in [1, 100]",
                path.display()
            );
        }
        for (i, e) in c.events.iter().enumerate() {
            let ok = match *e {
                Event::ActuatorLoss { at, factor } => at >= 0.0 && factor > 0.0 && factor <= 1.0,
                Event::Pick { at, mass } => at >= 0.0 && mass > 0.0 && mass.is_finite(),
                Event::Release { at } => at >= 0.0,
            };
            anyhow::ensure!(
                ok,
                "{}: events[{i}] = {e:?}: times must be ≥ 0, factors in (0, 1], masses > 0",
                path.display()
            );
        }
        c.events.sort_by(|a, b| a.at().total_cmp(&b.at()));
        for (i, f) in c.faults.servo.iter().enumerate() {
            f.check(i)
                .map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
        }
        for (i, f) in c.faults.fcu.iter().enumerate() {
            f.check(i)
                .map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
        }
        c.faults.fcu.sort_by(|a, b| a.at().total_cmp(&b.at()));
        Ok((c, vehicle))
    }
}

#[derive(Debug, Clone)]
pub struct RunArgs {
    pub lockstep: bool,
    /// How long lockstep waits for the daemon's answer to a sample.
    pub lockstep_timeout: Duration,
    pub speed: f64,
    /// Stop after this much simulated time, s.
    pub duration: Option<f64>,
    pub out: Option<PathBuf>,
    pub fcu_address: Option<String>,
    /// The FCU's link on a serial line instead: a pty linked here, read
    /// at this baud rate.
    pub fcu_serial: Option<(PathBuf, u32)>,
    pub servo_link: Option<String>,
    pub system_id: Option<u8>,
    pub seed: Option<u64>,
    /// Instead of the file's `[faults.link]`.
    pub link_faults: Option<link_faults::LinkFaults>,
    /// Instead of the file's `autopilot`.
    pub autopilot: Option<crate::fcu::Personality>,
}

static STOP: AtomicBool = AtomicBool::new(false);

/// A stop signal has arrived.
pub fn stopping() -> bool {
    STOP.load(Ordering::SeqCst)
}

extern "C" fn on_signal(_: libc::c_int) {
    STOP.store(true, Ordering::SeqCst);
}

/// SIGINT/SIGTERM end the run at the next step.
pub fn install_signals() {
    // SAFETY: the handler only stores to an atomic.
    unsafe {
        libc::signal(libc::SIGINT, on_signal as *const () as libc::sighandler_t);
        libc::signal(libc::SIGTERM, on_signal as *const () as libc::sighandler_t);
    }
}

/// The summary printed and written at the end of a run.
#[derive(Debug, Clone, serde::Serialize)]
pub struct Summary {
    pub sim_seconds: f64,
    pub wall_seconds: f64,
    pub ticks: u64,
    pub lockstep: bool,
    /// Answers to samples: setpoints and the daemon's LOCKSTEP markers.
    pub answers: u64,
    pub latency_samples: usize,
    pub latency_median_ms: f64,
    pub latency_p99_ms: f64,
    pub lockstep_timeouts: u64,
    pub mavlink_bad_datagrams: u64,
    pub ssc32_commands: u64,
    pub ssc32_malformed: u64,
    /// What injected link faults did: (to the daemon, from it).
    pub link_faults: Option<(link_faults::FaultCounts, link_faults::FaultCounts)>,
    pub journal: Vec<(f64, String)>,
    /// Why the run ended early (a lockstep answer that never came).
    pub failure: Option<String>,
}

fn percentile(v: &mut [f64], p: f64) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(f64::total_cmp);
    v[((v.len() - 1) as f64 * p).round() as usize]
}

pub fn run(cfg: &SitlConfig, vehicle: &Config, a: &RunArgs) -> Result<Summary> {
    install_signals();
    let dt = 1.0 / cfg.rate_hz;
    let sys = a.system_id.unwrap_or(cfg.system_id);
    let address = a.fcu_address.as_deref().unwrap_or(&cfg.fcu_address);
    let target: SocketAddr = address
        .parse()
        .with_context(|| format!("fcu_address {address:?} is not host:port"))?;
    let mut link = match &a.fcu_serial {
        Some((path, baud)) => {
            anyhow::ensure!(
                !a.lockstep,
                "a serial FCU link is read at its baud rate: real time only"
            );
            Link::serial(Pty::open(path)?, *baud, sys)
        }
        None => Link::open(&cfg.bind, target, sys)?,
    };
    let mut faults = a
        .link_faults
        .clone()
        .unwrap_or_else(|| cfg.faults.link.clone());
    // --seed seeds the faults as it seeds the noise, whichever way they came.
    if let Some(s) = a.seed {
        faults.seed = s;
    }
    let faults = &faults;
    faults.check().map_err(|e| anyhow::anyhow!(e))?;
    if !cfg.faults.servo.is_empty() {
        eprintln!("sitl: servo line faults {:?}", cfg.faults.servo);
    }
    anyhow::ensure!(
        !(faults.active() && a.lockstep),
        "link faults need real time: lockstep waits for every answer"
    );
    anyhow::ensure!(
        cfg.faults.fcu.is_empty() || !a.lockstep,
        "an FCU reboot needs real time: lockstep's samples are numbered by the simulated time"
    );
    anyhow::ensure!(
        !(a.lockstep
            && cfg
                .faults
                .servo
                .iter()
                .any(|f| matches!(f, servo_faults::ServoFault::Hangup { .. }))),
        "a servo-line hangup needs real time: lockstep counts every move the board takes"
    );
    if faults.active() {
        eprintln!("sitl: link faults {faults:?}");
    }
    link.inject(faults);
    let servo_link = PathBuf::from(a.servo_link.as_deref().unwrap_or(&cfg.servo_link));
    let mut pty = Line::open(&servo_link)?;
    eprintln!(
        "sitl: FCU system {sys} on {}, telemetry to {target}; SSC-32 on {} -> {}; {}",
        link.describe()?,
        servo_link.display(),
        pty.slave_path().unwrap_or(Path::new("-")).display(),
        if a.lockstep {
            "lockstep".to_string()
        } else {
            format!("real time x{}", a.speed)
        }
    );
    let mut cfg = cfg.clone();
    cfg.autopilot = a.autopilot.unwrap_or(cfg.autopilot);
    eprintln!("sitl: the FCU behaves as {:?}", cfg.autopilot);
    let mut v = Vehicle::new(&cfg, vehicle, sys, a.seed.unwrap_or(cfg.noise.seed));
    let mut truth = truth_log(a.out.as_deref())?;
    let truth_every = ((cfg.rate_hz / cfg.truth_rate_hz).round() as u64).max(1);
    let started = Instant::now();
    let mut ls = Lockstep::default();
    let mut buf = vec![0u8; 4096];
    let mut k: u64 = 0;
    // Wall-clock pacing restarts from here whenever lockstep hands over.
    let mut anchor = (Instant::now(), 0.0f64);
    let stop = || STOP.load(Ordering::SeqCst);
    let mut failure = None;
    let mut waited = false;
    if a.lockstep {
        v.sense(dt);
        let limit = a.lockstep_timeout.max(HOLD_LIMIT);
        if !hold_at_start(&mut link, &mut v, &mut ls, &pty, &mut buf, limit, &stop) && !stop() {
            failure = Some(format!(
                "lockstep: no answer to the t = 0 sample within {:.0} s: is the daemon running, ticking on the FCU's samples (tick = \"telemetry\", --tick-on-telemetry), with its servo port on this SITL's pty?",
                limit.as_secs_f64()
            ));
        }
        anchor = (Instant::now(), 0.0);
    }
    while failure.is_none() {
        let t = k as f64 * dt;
        if stop() || a.duration.is_some_and(|d| t > d) {
            break;
        }
        v.sense(dt);
        let ms = ((t * 1e6).round() as u64 / 1000) as u32;
        // Right after a wait, everything the daemon sent for its tick has
        // been read, and the next wait reads whatever comes now. A tick
        // without a sample (a slower IMU stream, or none) reads here.
        let just_waited = std::mem::take(&mut waited);
        if !just_waited {
            link.drain(t, ms, &mut v, &mut ls);
        }
        v.events(t, dt);
        if !just_waited {
            feed_servo_line(&pty, &mut buf, &mut v);
        }
        if std::mem::take(&mut v.rebooted) {
            link.restart_sequence();
        }
        let hung = v.servo_faults.hung_up(t);
        if pty.set_hung_up(hung)? {
            eprintln!(
                "sitl: servo line {} at t = {t:.3} s",
                if hung { "hung up" } else { "linked again" }
            );
        }
        let noise = v.servo_noise(dt);
        if !noise.is_empty() {
            pty.write_all(&noise);
        }
        v.step_servos(t, dt);
        let mut rotors = v.control(t, dt);
        let (msgs, imu) = v.telemetry(t);
        for m in &msgs {
            link.broadcast(m);
        }
        link.send_tick();
        if imu {
            ls.sample(ms, Instant::now());
        }
        if a.lockstep && imu {
            // Once the daemon answers, the plant waits for the answer to
            // every sample (a setpoint, or its LOCKSTEP marker), however
            // long it takes; none within the limit ends the run.
            let mut servos = |v: &mut Vehicle| {
                feed_servo_line(&pty, &mut buf, v);
                v.servo_moves_taken()
            };
            if !link.wait_answer(
                t,
                ms,
                a.lockstep_timeout,
                &mut v,
                &mut ls,
                &mut servos,
                pty.fd(),
                &stop,
            ) {
                if stop() {
                    break;
                }
                ls.timeouts += 1;
                failure = Some(format!(
                    "lockstep: no answer to the sample at t = {t:.3} s within {:.1} s: the daemon stopped answering",
                    a.lockstep_timeout.as_secs_f64()
                ));
                break;
            }
            waited = true;
            // The answer arrived after the controller ran: use it this tick.
            rotors = v.control(t, 0.0);
            anchor = (Instant::now(), t);
        } else if !a.lockstep {
            // Real time: pace by the wall clock at --speed.
            let due = anchor.0 + Duration::from_secs_f64((t - anchor.1) / a.speed.max(1e-3));
            let now = Instant::now();
            if due > now {
                std::thread::sleep(due - now);
            }
        }
        v.step_plant(dt, rotors);
        if let Some(w) = truth.as_mut() {
            if k % truth_every == 0 {
                writeln!(w, "{}", v.truth_row(t))?;
            }
        }
        k += 1;
    }
    if let Some(mut w) = truth {
        // The run's last state too (a stop rarely falls on a row).
        if k > 0 && (k - 1) % truth_every != 0 {
            writeln!(w, "{}", v.truth_row((k - 1) as f64 * dt))?;
        }
        w.flush()?;
    }
    let mut summary = summarise(a, k as f64 * dt, started, k, &ls, &link, &v);
    summary.failure = failure.clone();
    if let Some(d) = &a.out {
        std::fs::write(
            d.join("summary.json"),
            serde_json::to_string_pretty(&summary)? + "\n",
        )?;
    }
    match failure {
        Some(f) => anyhow::bail!(f),
        None => Ok(summary),
    }
}

/// Lockstep starts at t = 0 with the daemon: until it answers a sample,
/// the plant stays at rest at t = 0 while the links are served (the
/// heartbeat and the t = 0 sample repeated on the wall clock, requests
/// answered, the SSC-32 answering), so that nothing the daemon does while
/// it connects depends on how long that takes.
fn hold_at_start(
    link: &mut Link,
    v: &mut Vehicle,
    ls: &mut Lockstep,
    pty: &Line,
    buf: &mut [u8],
    limit: Duration,
    stop: &dyn Fn() -> bool,
) -> bool {
    let begun = Instant::now();
    let mut sent: Option<Instant> = None;
    let mut sampled = false;
    // Engaged, and the moves written before the first answer taken.
    let started =
        |v: &Vehicle, ls: &Lockstep| ls.engaged() && v.servo_moves_taken() >= ls.moves_due;
    while !started(v, ls) {
        if stop() || begun.elapsed() > limit {
            return false;
        }
        link.drain(0.0, 0, v, ls);
        feed_servo_line(pty, buf, v);
        if sent.is_none_or(|s| s.elapsed() >= HOLD_REPEAT) {
            sent = Some(Instant::now());
            link.broadcast(&v.fcu.heartbeat());
            if v.fcu.interval(105).is_some() {
                link.broadcast(&v.imu_sample(0.0));
                // The first only: the repeats are not new samples.
                if !sampled {
                    sampled = true;
                    ls.sample(0, Instant::now());
                }
            }
            link.send_tick();
        }
        link.readable(pty.fd(), Duration::from_millis(2));
    }
    true
}

/// How long lockstep's held start waits for the daemon at least.
const HOLD_LIMIT: Duration = Duration::from_secs(60);

/// What the SSC-32 line holds, into the board; its answers back.
fn feed_servo_line(pty: &Line, buf: &mut [u8], v: &mut Vehicle) {
    let n = pty.read_available(buf);
    if n > 0 {
        let reply = v.servo_line(&buf[..n]);
        if !reply.is_empty() {
            pty.write_all(&reply);
        }
    }
}

/// How often the held start repeats its heartbeat and sample.
const HOLD_REPEAT: Duration = Duration::from_millis(20);

fn truth_log(out: Option<&Path>) -> Result<Option<std::io::BufWriter<std::fs::File>>> {
    let Some(d) = out else { return Ok(None) };
    std::fs::create_dir_all(d).with_context(|| format!("{}: cannot create", d.display()))?;
    let f = std::fs::File::create(d.join("truth.csv")).context("truth.csv")?;
    let mut w = std::io::BufWriter::new(f);
    writeln!(w, "{}", vehicle::TRUTH_HEADER)?;
    Ok(Some(w))
}

fn summarise(
    a: &RunArgs,
    sim_seconds: f64,
    started: Instant,
    ticks: u64,
    ls: &Lockstep,
    link: &Link,
    v: &Vehicle,
) -> Summary {
    let mut lat = ls.latencies.clone();
    Summary {
        sim_seconds,
        wall_seconds: started.elapsed().as_secs_f64(),
        ticks,
        lockstep: a.lockstep,
        answers: ls.answers,
        latency_samples: lat.len(),
        latency_median_ms: percentile(&mut lat, 0.5),
        latency_p99_ms: percentile(&mut lat, 0.99),
        lockstep_timeouts: ls.timeouts,
        mavlink_bad_datagrams: link.decoder.bad_datagrams,
        ssc32_commands: v.board.commands,
        ssc32_malformed: v.board.malformed(),
        link_faults: link.fault_counts(),
        journal: v.fcu.journal.clone(),
        failure: None,
    }
}
