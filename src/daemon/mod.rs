//! `aeromanip run`: the companion daemon, the I/O shell around the library.
//!
//! Tasks (tokio), joined by channels and one shutdown signal:
//! - `fcu`: the FCU link. Telemetry into [`FcuView`] (converted to the paper
//!   frame once), HIGHRES_IMU samples as tick triggers, outgoing setpoints
//!   and commands.
//! - `gcs`: the ground-station link. Heartbeat as component 191, FCU
//!   traffic forwarded both ways, COMMAND_LONGs for 191 to the control task.
//! - `control`: the tick. Supervisor, IK tracker, ζ and σ loops, rate-mode
//!   setpoints, servo targets.
//! - the servo port: a thread, blocking serial I/O.
//!
//! SIGINT/SIGTERM (or the demo's stop) set the shutdown signal. Every task
//! returns; the control task stops its setpoints, holds the arm and flushes
//! its log.

pub mod control;
pub mod fcu_view;
pub mod link;
pub mod servo_port;

use aeromanip::config::Config;
use aeromanip::mav::{MavHeader, MavMessage, COMPANION_COMPONENT};
use anyhow::Result;
use fcu_view::FcuView;
use link::Endpoint;
use mavlink::dialects::common::*;
use std::path::PathBuf;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use tokio::sync::{mpsc, oneshot, watch, Notify};

/// A command for the control task, from a GCS or the demo.
#[derive(Debug)]
pub struct CommandRequest {
    pub cmd: COMMAND_LONG_DATA,
    /// The GCS that sent it (sys, comp), for the ACK.
    pub from: (u8, u8),
    /// Internal callers get the result here too.
    pub reply: Option<oneshot::Sender<MavResult>>,
}

/// Things the running daemon exposes to an embedding (the demo).
#[derive(Clone)]
pub struct Handle {
    pub commands: mpsc::Sender<CommandRequest>,
    pub state: watch::Receiver<control::Snapshot>,
    pub shutdown: watch::Sender<bool>,
    pub to_fcu: mpsc::Sender<MavMessage>,
}

impl Handle {
    /// Send a command as if from a GCS and wait for its result.
    pub async fn command(&self, command: MavCmd, params: [f32; 7]) -> MavResult {
        let (tx, rx) = oneshot::channel();
        let cmd = COMMAND_LONG_DATA {
            param1: params[0],
            param2: params[1],
            param3: params[2],
            param4: params[3],
            param5: params[4],
            param6: params[5],
            param7: params[6],
            command,
            target_system: 0,
            target_component: COMPANION_COMPONENT,
            confirmation: 0,
        };
        if self
            .commands
            .send(CommandRequest {
                cmd,
                from: (255, 0),
                reply: Some(tx),
            })
            .await
            .is_err()
        {
            return MavResult::MAV_RESULT_FAILED;
        }
        rx.await.unwrap_or(MavResult::MAV_RESULT_FAILED)
    }
}

/// Where the daemon runs, beyond its configuration.
#[derive(Debug, Clone)]
pub struct Options {
    /// Directory the config's relative paths are resolved against.
    pub config_dir: PathBuf,
    pub log_dir: PathBuf,
}

pub struct Shared {
    pub view: Mutex<FcuView>,
    pub sample: Notify,
}

/// Start every task; returns the handle and a future that ends with them.
pub async fn start(
    cfg: Config,
    opts: Options,
) -> Result<(Handle, tokio::task::JoinHandle<Result<()>>)> {
    let d = cfg.daemon.clone();
    let mut fcu = Endpoint::open(&d.fcu).await?;
    let mut gcs = Endpoint::open(&d.gcs).await?;
    tracing::info!(fcu = %d.fcu, link = %fcu.description, "FCU link");
    tracing::info!(gcs = %d.gcs, link = %gcs.description, "GCS link");
    let shared = Arc::new(Shared {
        view: Mutex::new(FcuView::new(cfg.environment.gravity)),
        sample: Notify::new(),
    });
    let (shutdown_tx, shutdown_rx) = watch::channel(false);
    let (to_fcu_tx, mut to_fcu_rx) = mpsc::channel::<MavMessage>(256);
    // GCS traffic for the FCU, forwarded with its own header.
    let (fwd_fcu_tx, mut fwd_fcu_rx) = mpsc::channel::<(MavHeader, MavMessage)>(256);
    let (to_gcs_tx, mut to_gcs_rx) = mpsc::channel::<(MavHeader, MavMessage)>(1024);
    let (cmd_tx, cmd_rx) = mpsc::channel::<CommandRequest>(64);
    let (state_tx, state_rx) = watch::channel(control::Snapshot::default());
    let own_sys = Arc::new(Mutex::new(1u8));

    // FCU link.
    let fcu_task = {
        let shared = shared.clone();
        let to_gcs = to_gcs_tx.clone();
        let mut stop = shutdown_rx.clone();
        let own_sys = own_sys.clone();
        tokio::spawn(async move {
            let mut buf = vec![0u8; 4096];
            let mut seq: u8 = 0;
            let mut forwarded: std::collections::HashMap<u32, Instant> = Default::default();
            loop {
                tokio::select! {
                    r = fcu.recv(&mut buf) => {
                        let Ok((_, msgs)) = r else { continue };
                        let now = Instant::now();
                        for (h, m) in msgs {
                            let sample = {
                                let mut v = shared.view.lock().unwrap();
                                let first = v.system_id.is_none();
                                let s = v.update(&h, &m, now);
                                if first && v.system_id.is_some() {
                                    tracing::info!(system = h.system_id, "FCU heartbeat: vehicle system id learnt");
                                    *own_sys.lock().unwrap() = h.system_id as u8;
                                }
                                s
                            };
                            if sample {
                                shared.sample.notify_one();
                            }
                            // Forward to the GCS, high-rate streams thinned to 20 Hz.
                            let id = fcu_view::msg_id(&m);
                            let high = matches!(id, 30 | 31 | 32 | 105);
                            let due = !high || forwarded.get(&id).is_none_or(|t| now - *t >= Duration::from_millis(50));
                            if due {
                                forwarded.insert(id, now);
                                let _ = to_gcs.try_send((h, m));
                            }
                        }
                    }
                    Some(m) = to_fcu_rx.recv() => {
                        let h = MavHeader { system_id: u32::from(*own_sys.lock().unwrap()), component_id: COMPANION_COMPONENT, sequence: seq };
                        seq = seq.wrapping_add(1);
                        fcu.send(h, &m).await;
                    }
                    Some((h, m)) = fwd_fcu_rx.recv() => fcu.send(h, &m).await,
                    _ = stop.changed() => break,
                }
            }
            tracing::info!(
                errors = fcu.errors(),
                frames = fcu.decoder.frames,
                "FCU link closed"
            );
        })
    };

    // GCS link.
    let gcs_task = {
        let mut stop = shutdown_rx.clone();
        let cmd_tx = cmd_tx.clone();
        let to_fcu = fwd_fcu_tx;
        let own_sys = own_sys.clone();
        tokio::spawn(async move {
            let mut buf = vec![0u8; 4096];
            let mut seq: u8 = 0;
            let mut hb = tokio::time::interval(Duration::from_secs(1));
            loop {
                tokio::select! {
                    _ = hb.tick() => {
                        let h = MavHeader { system_id: u32::from(*own_sys.lock().unwrap()), component_id: COMPANION_COMPONENT, sequence: seq };
                        seq = seq.wrapping_add(1);
                        gcs.send(h, &companion_heartbeat()).await;
                    }
                    r = gcs.recv(&mut buf) => {
                        let Ok((_, msgs)) = r else { continue };
                        let me = *own_sys.lock().unwrap();
                        for (h, m) in msgs {
                            match &m {
                                MavMessage::COMMAND_LONG(c) if c.target_component == COMPANION_COMPONENT && (c.target_system == me || c.target_system == 0) => {
                                    let _ = cmd_tx.send(CommandRequest { cmd: c.clone(), from: (h.system_id as u8, h.component_id), reply: None }).await;
                                }
                                MavMessage::COMMAND_INT(c) if c.target_component == COMPANION_COMPONENT && (c.target_system == me || c.target_system == 0) => {
                                    let long = COMMAND_LONG_DATA {
                                        param1: c.param1, param2: c.param2, param3: c.param3, param4: c.param4,
                                        param5: c.x as f32, param6: c.y as f32, param7: c.z,
                                        command: c.command, target_system: c.target_system, target_component: c.target_component,
                                        confirmation: 0,
                                    };
                                    let _ = cmd_tx.send(CommandRequest { cmd: long, from: (h.system_id as u8, h.component_id), reply: None }).await;
                                }
                                // Our own peers' heartbeats stay here; signing setup is never forwarded.
                                MavMessage::HEARTBEAT(_) | MavMessage::SETUP_SIGNING(_) => {}
                                _ => {
                                    // Everything else is for the FCU (or broadcast), as the GCS sent it.
                                    let _ = to_fcu.try_send((h, m));
                                }
                            }
                        }
                    }
                    Some((h, m)) = to_gcs_rx.recv() => {
                        let h = if h.component_id == 0 {
                            MavHeader { system_id: u32::from(*own_sys.lock().unwrap()), component_id: COMPANION_COMPONENT, sequence: { seq = seq.wrapping_add(1); seq } }
                        } else { h };
                        gcs.send(h, &m).await;
                    }
                    _ = stop.changed() => break,
                }
            }
            tracing::info!("GCS link closed");
        })
    };

    let servo = servo_port::spawn(
        d.servo_port.clone(),
        d.servo_baud,
        vec![cfg.servos.joint1.channel, cfg.servos.joint2.channel],
    );
    let ctl = control::ControlTask::new(
        cfg,
        &opts,
        shared.clone(),
        to_fcu_tx.clone(),
        to_gcs_tx.clone(),
        servo.tx.clone(),
        servo.alive.clone(),
        state_tx,
    )?;
    let control_task = tokio::spawn(ctl.run(cmd_rx, shutdown_rx.clone()));

    let handle = Handle {
        commands: cmd_tx,
        state: state_rx,
        shutdown: shutdown_tx.clone(),
        to_fcu: to_fcu_tx,
    };
    let stop_all = shutdown_tx.clone();
    let joined = tokio::spawn(async move {
        let r = control_task.await;
        // However the control task ended, nothing else may outlive it (a
        // companion that heartbeats without a control loop would lie).
        let _ = stop_all.send(true);
        let _ = fcu_task.await;
        let _ = gcs_task.await;
        drop(servo.tx);
        let _ = tokio::task::spawn_blocking(move || servo.handle.join()).await;
        match r {
            Ok(r) => r,
            Err(e) => Err(anyhow::anyhow!("control task: {e}")),
        }
    });
    Ok((handle, joined))
}

pub fn companion_heartbeat() -> MavMessage {
    MavMessage::HEARTBEAT(HEARTBEAT_DATA {
        custom_mode: 0,
        mavtype: MavType::MAV_TYPE_ONBOARD_CONTROLLER,
        autopilot: MavAutopilot::MAV_AUTOPILOT_INVALID,
        base_mode: MavModeFlag::empty(),
        system_status: MavState::MAV_STATE_ACTIVE,
        mavlink_version: 3,
    })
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
