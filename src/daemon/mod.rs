//! `aeromanip run`: the companion daemon, the I/O shell around the library.
//!
//! Tasks (tokio), joined by channels and one shutdown signal:
//! - one reader per link (FCU and every GCS endpoint): bytes to the router.
//! - `router`: frames, signatures, .tlogs, the FCU view, routing between
//!   links, the companion's heartbeat and link statistics.
//! - `params`: the parameter service; accepted sets are persisted, then
//!   published to the control task.
//! - `control`: the tick. Supervisor, IK tracker, ζ and σ loops, rate-mode
//!   setpoints, servo targets, commands, streamed targets, telemetry.
//! - the servo port: a thread, blocking serial I/O.
//!
//! SIGINT/SIGTERM (or the demo's stop) ask the control task to stop. With
//! the FCU armed in the offboard mode it first asks the FCU to fly on its
//! own (`Companion::leave_request`: hold or land) and flies on until the
//! FCU leaves that mode (3 s at most); then it stops its setpoints, holds
//! the arm, flushes its log and ends. Its end is the shutdown signal of
//! every other task: the router flushes the .tlogs and saves the signing
//! clock.

pub mod commands;
pub mod control;
pub mod ftp_service;
pub mod heartbeat_cadence;
pub mod link;
pub mod param_service;
pub mod router;
pub mod serial_queue;
pub mod servo_port;
pub mod tlog;

use crate::files::Source;
use aeromanip::config::Config;
use aeromanip::flight::FcuView;
use aeromanip::mav::dialect::*;
use aeromanip::mav::signing::{SigningKey, Verifier};
use aeromanip::mav::MavMessage;
use aeromanip::params::ParamTable;
use aeromanip::trajectory::Trajectory;
use anyhow::{Context, Result};
use std::path::PathBuf;
use std::sync::{Arc, Mutex};
use std::time::Instant;
use tokio::sync::{mpsc, oneshot, watch, Notify};

/// A command for the control task, from a GCS or the demo.
#[derive(Debug)]
pub struct CommandRequest {
    pub cmd: COMMAND_LONG_DATA,
    /// The GCS that sent it (sys, comp), for the ACK.
    pub from: (u8, u8),
    /// Internal callers get the final result here too.
    pub reply: Option<oneshot::Sender<MavResult>>,
    /// It came as COMMAND_INT (which has no `confirmation`).
    pub int: bool,
}

/// A streamed end-effector target (SET_POSITION_TARGET_LOCAL_NED or
/// SET_ATTITUDE_TARGET addressed to the companion).
#[derive(Debug, Clone)]
pub struct TargetUpdate {
    pub msg: MavMessage,
    pub from: (u8, u8),
}

/// A parameter-protocol message for the parameter service.
#[derive(Debug)]
pub struct ParamRequest {
    pub msg: MavMessage,
    pub from: (u8, u8),
    /// Told whether a PARAM_SET was accepted (and saved).
    pub done: Option<oneshot::Sender<bool>>,
}

/// Things the running daemon exposes to an embedding (the demo).
#[derive(Clone)]
pub struct Handle {
    pub state: watch::Receiver<control::Snapshot>,
    pub shutdown: watch::Sender<bool>,
}

/// Where the daemon runs, beyond its configuration.
#[derive(Debug, Clone)]
pub struct Options {
    /// Where the configuration came from: its relative paths lead there.
    pub source: Source,
    pub log_dir: PathBuf,
    /// A flight the control task flies by itself (the demo's).
    pub script: Option<aeromanip::flight::demo_flight::DemoFlight>,
}

pub struct Shared {
    pub view: Mutex<FcuView>,
    pub sample: Notify,
    /// The daemon's monotonic clock starts here.
    pub epoch: Instant,
    /// When a frame from a trusted ground station last arrived (that clock).
    pub gcs_heard: Mutex<Option<f64>>,
}

impl Shared {
    /// The daemon's monotonic clock, s.
    pub fn now(&self) -> f64 {
        self.epoch.elapsed().as_secs_f64()
    }
}

fn signing_key(cfg: &Config, src: &Source) -> Result<Option<SigningKey>> {
    let s = &cfg.daemon.signing;
    if let Some(f) = &s.key_file {
        let path = src.path(f);
        let text = std::fs::read_to_string(&path)
            .with_context(|| format!("daemon.signing.key_file {}: cannot read", path.display()))?;
        let k = SigningKey::from_hex(&text)
            .with_context(|| format!("daemon.signing.key_file {}", path.display()))?;
        return Ok(Some(k));
    }
    Ok(s.passphrase.as_deref().map(SigningKey::from_passphrase))
}

/// The state directory must take a file now: parameter writes, the signing
/// clock and the replay table go there, and a write that fails in flight
/// would lose an acknowledged value (`/proc/self` opens, but takes none).
fn writable_state_dir(dir: &std::path::Path) -> Result<()> {
    let probe = dir.join(format!(".aeromanip.probe-{}", std::process::id()));
    let tried = std::fs::create_dir_all(dir).and_then(|()| {
        std::fs::write(&probe, b"probe")?;
        std::fs::remove_file(&probe)
    });
    tried.with_context(|| {
        format!(
            "daemon.state_dir {}: not a directory this daemon can write (parameters, signing clock, replay table)",
            dir.display()
        )
    })
}

/// Start every task; returns the handle and a future that ends with them.
pub async fn start(
    mut cfg: Config,
    opts: Options,
) -> Result<(Handle, tokio::task::JoinHandle<Result<()>>)> {
    // The gains file's tuning is what the parameters expose and change.
    crate::files::apply_gains(&mut cfg, &opts.source)?;
    let mut trajectories = crate::files::trajectories(&cfg, &opts.source)?;
    let state_dir = opts.source.path(&cfg.daemon.state_dir);
    writable_state_dir(&state_dir)?;
    offer_uploads(&cfg, &state_dir.join("trajectories"), &mut trajectories);
    let table = ParamTable::new(trajectories.len());
    let param_path = state_dir.join("aeromanip.params");
    let param_values = param_service::load(&mut cfg, &table, &param_path)?;
    if !param_values.is_empty() {
        tracing::info!(file = %param_path.display(), changed = param_values.len(), "parameters loaded");
    }
    let key = signing_key(&cfg, &opts.source)?;
    let clock_file = state_dir.join("signing.timestamp");
    let saved_clock = if key.is_some() {
        router::load_clock(&clock_file)?
    } else {
        0
    };
    let replay_file = state_dir.join("signing.replay");
    let replay = if key.is_some() {
        router::load_replay(&replay_file)?
    } else {
        Default::default()
    };
    warn_exposure(&cfg);

    let d = cfg.daemon.clone();
    let (shutdown_tx, shutdown_rx) = watch::channel(false);
    let (inbound_tx, inbound_rx) = mpsc::channel(4096);
    let links = open_links(&d, &key, &opts.log_dir, inbound_tx, &shutdown_rx).await?;

    let shared = Arc::new(Shared {
        view: Mutex::new(FcuView::new(cfg.environment.gravity)),
        sample: Notify::new(),
        epoch: Instant::now(),
        gcs_heard: Mutex::new(None),
    });
    let (to_fcu_tx, to_fcu_rx) = mpsc::channel::<MavMessage>(256);
    let (to_gcs_tx, to_gcs_rx) = mpsc::channel::<MavMessage>(1024);
    let (cmd_tx, cmd_rx) = mpsc::channel::<CommandRequest>(64);
    let (target_tx, target_rx) = mpsc::channel::<TargetUpdate>(64);
    let (param_tx, param_rx) = mpsc::channel(64);
    let (ftp_tx, ftp_rx) = mpsc::channel(64);
    let params_for_control = param_tx.clone();
    let (state_tx, state_rx) = watch::channel(control::Snapshot::default());
    let (cfg_tx, cfg_rx) = watch::channel(cfg.clone());
    let own_sys = Arc::new(Mutex::new(1u8));

    let router = router::Router::new(
        links,
        shared.clone(),
        own_sys.clone(),
        d.forward,
        router::StreamRates {
            default_hz: d.gcs_stream_hz,
            per_link: d
                .gcs
                .iter()
                .enumerate()
                .filter_map(|(i, g)| g.stream_hz.map(|hz| (i + 1, hz)))
                .collect(),
        },
        router::Channels {
            commands: cmd_tx.clone(),
            targets: target_tx,
            params: param_tx,
            ftp: ftp_tx,
        },
        router::Signing {
            key,
            clock_file: Some(clock_file),
            saved_clock,
            replay,
            replay_file: Some(replay_file),
        },
        router::Security {
            insecure_behind_fcu: cfg.daemon.signing.insecure,
            fcu_commands_while_flying: cfg.daemon.signing.fcu_commands_while_flying,
        },
        state_rx.clone(),
    );
    let router_task =
        tokio::spawn(router.run(inbound_rx, to_fcu_rx, to_gcs_rx, shutdown_rx.clone()));

    let params = param_service::ParamService {
        table,
        cfg: cfg.clone(),
        values: param_values,
        path: param_path,
        state: state_rx.clone(),
        to_gcs: to_gcs_tx.clone(),
        publish: cfg_tx,
    };
    let param_task = tokio::spawn(params.run(param_rx, shutdown_rx.clone()));
    let mounts = ftp_service::Mounts::new(
        &opts.log_dir,
        &state_dir.join("aeromanip.params"),
        &state_dir.join("trajectories"),
    );
    let ftp_thread = ftp_service::spawn(mounts, ftp_rx, to_gcs_tx.clone());

    let servo = servo_port::spawn(
        d.servo_port.clone(),
        d.servo_baud,
        vec![cfg.servos.joint1.channel, cfg.servos.joint2.channel],
    );
    let ctl = control::ControlTask::new(
        cfg,
        trajectories,
        &opts.log_dir,
        shared.clone(),
        control::Links {
            to_fcu: to_fcu_tx.clone(),
            to_gcs: to_gcs_tx.clone(),
            servo_tx: servo.tx.clone(),
            servo_alive: servo.alive.clone(),
            servo_handled: servo.handled.clone(),
            servo_written: servo.written.clone(),
            servo_polls: servo.polls.clone(),
            state_tx,
            cfg_rx,
            params_tx: params_for_control,
        },
        opts.script.clone(),
    )?;
    // The control task is asked to stop first (in the air it first hands
    // the vehicle to the FCU); when it ends, everything else stops.
    let (stop_control_tx, stop_control_rx) = watch::channel(false);
    let control_task = tokio::spawn(ctl.run(cmd_rx, target_rx, stop_control_rx));

    let handle = Handle {
        state: state_rx,
        shutdown: stop_control_tx,
    };
    let stop_all = shutdown_tx.clone();
    let joined = tokio::spawn(async move {
        let r = control_task.await;
        // However the control task ended, nothing else may outlive it (a
        // companion that heartbeats without a control loop would lie).
        let _ = stop_all.send(true);
        let _ = router_task.await;
        let _ = param_task.await;
        // The router's end dropped: the FTP thread ends with it.
        let _ = tokio::task::spawn_blocking(move || ftp_thread.join()).await;
        drop(servo.tx);
        let _ = tokio::task::spawn_blocking(move || servo.handle.join()).await;
        match r {
            Ok(r) => r,
            Err(e) => Err(anyhow::anyhow!("control task: {e}")),
        }
    });
    Ok((handle, joined))
}

/// Trajectories uploaded by MAVLink FTP join the configured ones (USER_1 and
/// TRAJ_INDEX count on after them), each checked as a configured one would
/// be at start; one that cannot be flown is left out and said so.
fn offer_uploads(cfg: &Config, dir: &std::path::Path, trajectories: &mut Vec<Trajectory>) {
    for (path, checked) in crate::files::uploaded_trajectories(cfg, dir) {
        match checked {
            Ok(t) => {
                tracing::info!(file = %path.display(), trajectory = %t.name, index = trajectories.len(), "uploaded trajectory offered");
                trajectories.push(t);
            }
            Err(why) => {
                tracing::warn!(file = %path.display(), reason = %why, "uploaded trajectory left out")
            }
        }
    }
}

/// An endpoint whose unsigned peers command the vehicle: said at every start.
fn warn_exposure(cfg: &Config) {
    let d = &cfg.daemon;
    if d.fcu.starts_with("udpin:")
        && aeromanip::config::endpoint_reach(&d.fcu) == aeromanip::config::Reach::Network
    {
        tracing::warn!(address = %d.fcu, "the FCU link listens beyond loopback: until the FCU's heartbeat is heard anyone there can pose as it (afterwards only its address speaks for the vehicle); prefer a serial link or a loopback/point-to-point address");
    }
    for (i, g) in d.gcs.iter().enumerate() {
        let network =
            aeromanip::config::endpoint_reach(&g.address) == aeromanip::config::Reach::Network;
        if network && (g.insecure || d.signing.insecure) {
            tracing::warn!(endpoint = %format!("daemon.gcs[{i}]"), address = %g.address, "insecure: anyone who reaches this endpoint commands the vehicle, signed or not");
        } else if network
            && d.signing.has_key()
            && g.signing.unwrap_or(d.signing.gcs) == aeromanip::mav::signing::Policy::AcceptUnsigned
        {
            tracing::info!(endpoint = %format!("daemon.gcs[{i}]"), address = %g.address, "unsigned peers of this endpoint may only read");
        }
    }
}

/// The FCU link and every ground-station endpoint, each with its signing
/// rules and its .tlog.
async fn open_links(
    d: &aeromanip::config::DaemonSettings,
    key: &Option<SigningKey>,
    tlog_dir: &std::path::Path,
    inbound_tx: mpsc::Sender<link::Inbound>,
    shutdown_rx: &watch::Receiver<bool>,
) -> Result<Vec<router::Link>> {
    let tlog_max = (d.tlog_max_mb * 1e6) as u64;
    let tlog_keep = (d.tlog_keep_mb * 1e6) as u64;
    let allowed =
        (!d.signing.allowed_systems.is_empty()).then(|| d.signing.allowed_systems.clone());
    let mut links = Vec::new();
    let mut addrs = vec![(d.fcu.clone(), true, d.signing.fcu)];
    for g in &d.gcs {
        addrs.push((g.address.clone(), false, g.signing.unwrap_or(d.signing.gcs)));
    }
    for (i, (addr, is_fcu, policy)) in addrs.into_iter().enumerate() {
        let opened = link::open(&addr, i, inbound_tx.clone(), shutdown_rx.clone()).await?;
        let name = if is_fcu {
            "fcu".to_string()
        } else {
            format!("gcs{}", i - 1)
        };
        let verifier = Verifier::new(
            key.clone(),
            policy,
            if is_fcu { None } else { allowed.clone() },
        );
        tracing::info!(link = %name, address = %addr, transport = %opened.description, signing = ?verifier.policy(), "link open");
        let tlog = if d.tlog {
            Some(
                tlog::Tlog::create(tlog_dir, &name, tlog_max, tlog_keep)
                    .with_context(|| {
                        format!("{}: cannot create the {name} tlog", tlog_dir.display())
                    })?
                    .decimated_to(if is_fcu { d.tlog_fcu_max_hz } else { 0.0 }),
            )
        } else {
            None
        };
        let mut link = router::Link::new(&name, opened, is_fcu, i as u8, verifier, tlog);
        let reach = aeromanip::config::endpoint_reach(&addr);
        if is_fcu {
            link.set_exposure(reach, false);
        } else {
            let g = &d.gcs[i - 1];
            link.set_exposure(reach, g.insecure || d.signing.insecure);
        }
        if is_fcu {
            // Ground stations behind the FCU get the ground-station rules.
            link.set_remote(Verifier::new(key.clone(), d.signing.gcs, allowed.clone()));
        }
        links.push(link);
    }
    Ok(links)
}

/// Run until SIGINT or SIGTERM.
pub async fn run_until_signal(cfg: Config, opts: Options) -> Result<()> {
    let (handle, mut joined) = start(cfg, opts).await?;
    let mut term = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate())?;
    tokio::select! {
        _ = tokio::signal::ctrl_c() => tracing::info!("SIGINT: shutting down"),
        _ = term.recv() => tracing::info!("SIGTERM: shutting down"),
        r = &mut joined => {
            tracing::error!("a task ended on its own: shutting down");
            return r?;
        }
    }
    let _ = handle.shutdown.send(true);
    joined.await?
}
