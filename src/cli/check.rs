//! `aeromanip check`: what `aeromanip run` would refuse (the configuration,
//! the gains file, the trajectories and their plans), and whether the FCU
//! and the servo controller answer, without flying. The FCU is sent only
//! the companion's heartbeat; the SSC-32 only a `VER` query. One JSON line
//! per check on stdout; exit 0 when all pass, 1 when one fails.

use crate::daemon::link;
use crate::files::Source;
use aeromanip::config::Config;
use aeromanip::mav::dialect::*;
use aeromanip::mav::frame::{encode_frame, FrameSplitter};
use aeromanip::mav::{MavHeader, MavMessage, COMPANION_COMPONENT};
use anyhow::Result;
use serde_json::json;
use std::collections::BTreeMap;
use std::io::{Read, Write};
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::{Duration, Instant};

#[derive(Debug, clap::Args)]
pub struct CheckArgs {
    /// How long to wait for the FCU's heartbeat and the SSC-32's answer, s.
    #[arg(long, default_value_t = 5.0, allow_negative_numbers = true)]
    pub timeout: f64,
    /// FCU address instead of daemon.fcu.
    #[arg(long)]
    pub fcu: Option<String>,
    /// Servo serial device instead of daemon.servo_port.
    #[arg(long)]
    pub servo_port: Option<String>,
    /// Skip probing the FCU link and the servo port (the files only).
    #[arg(long)]
    pub offline: bool,
}

struct Report {
    failed: bool,
}

impl Report {
    fn say(&mut self, check: &str, ok: bool, detail: serde_json::Value) {
        self.failed |= !ok;
        let mut line = json!({ "check": check, "ok": ok });
        if let (Some(l), serde_json::Value::Object(d)) = (line.as_object_mut(), detail) {
            l.extend(d);
        }
        println!("{line}");
    }
}

pub fn check(mut cfg: Config, config_path: &Option<PathBuf>, a: &CheckArgs) -> Result<ExitCode> {
    if !(0.1..=600.0).contains(&a.timeout) {
        anyhow::bail!("--timeout {}: must lie in [0.1, 600] s", a.timeout);
    }
    if let Some(f) = &a.fcu {
        cfg.daemon.fcu = f.clone();
    }
    if let Some(p) = &a.servo_port {
        cfg.daemon.servo_port = p.clone();
    }
    let src = Source::of(config_path.as_deref());
    let mut r = Report { failed: false };
    let file = config_path
        .as_ref()
        .map_or("(embedded)".to_string(), |p| p.display().to_string());
    r.say("config", true, json!({ "file": file }));
    match crate::files::apply_gains(&mut cfg, &src) {
        Ok(_) => r.say("gains", true, json!({ "file": cfg.daemon.gains })),
        Err(e) => r.say("gains", false, json!({ "error": format!("{e:#}") })),
    }
    trajectories(&cfg, &src, &mut r);
    if !a.offline {
        let wait = Duration::from_secs_f64(a.timeout);
        fcu(&cfg, wait, &mut r);
        servo(&cfg, wait, &mut r);
    }
    Ok(if r.failed {
        ExitCode::from(1)
    } else {
        ExitCode::SUCCESS
    })
}

/// The trajectories load, and plan when the daemon would plan them.
fn trajectories(cfg: &Config, src: &Source, r: &mut Report) {
    let trajectories = match crate::files::trajectories(cfg, src) {
        Ok(t) => t,
        Err(e) => return r.say("trajectories", false, json!({ "error": format!("{e:#}") })),
    };
    let names: Vec<String> = trajectories.iter().map(|t| t.name.clone()).collect();
    let planned = cfg.ik.references == aeromanip::config::References::Planned;
    if planned {
        let mut c = aeromanip::flight::companion::Companion::new(cfg.clone(), trajectories);
        if let Err((name, why)) = c.plan_trajectories() {
            return r.say(
                "trajectories",
                false,
                json!({ "trajectory": name, "error": why }),
            );
        }
    }
    r.say(
        "trajectories",
        true,
        json!({ "names": names, "planned": planned }),
    );
    // What a ground station uploaded (offered after these at start; one
    // that cannot be flown is left out, which fails nothing).
    let dir = src.path(&cfg.daemon.state_dir).join("trajectories");
    let mut offered = Vec::new();
    let mut left_out = serde_json::Map::new();
    for (path, checked) in crate::files::uploaded_trajectories(cfg, &dir) {
        let file = path.display().to_string();
        match checked {
            Ok(t) => offered.push(json!({ "file": file, "name": t.name })),
            Err(why) => {
                left_out.insert(file, json!(why));
            }
        }
    }
    r.say(
        "uploads",
        true,
        json!({ "dir": dir.display().to_string(), "offered": offered, "left_out": left_out }),
    );
}

/// Open the FCU endpoint, heartbeat as the companion, and listen: an
/// autopilot's heartbeat passes; the message rates seen are reported.
fn fcu(cfg: &Config, wait: Duration, r: &mut Report) {
    let rt = match tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
    {
        Ok(rt) => rt,
        Err(e) => return r.say("fcu", false, json!({ "error": e.to_string() })),
    };
    let addr = cfg.daemon.fcu.clone();
    let out = rt.block_on(async move { listen(&addr, wait).await });
    match out {
        Ok(Some(seen)) => r.say("fcu", true, seen),
        Ok(None) => r.say(
            "fcu",
            false,
            json!({ "address": cfg.daemon.fcu, "error": format!("no autopilot heartbeat within {:.1} s", wait.as_secs_f64()) }),
        ),
        Err(e) => r.say(
            "fcu",
            false,
            json!({ "address": cfg.daemon.fcu, "error": format!("{e:#}") }),
        ),
    }
}

async fn listen(addr: &str, wait: Duration) -> Result<Option<serde_json::Value>> {
    let (tx, mut rx) = tokio::sync::mpsc::channel(1024);
    let (_stop_tx, stop) = tokio::sync::watch::channel(false);
    let opened = link::open(addr, 0, tx, stop).await?;
    let hb = MavMessage::HEARTBEAT(HEARTBEAT_DATA {
        custom_mode: 0,
        mavtype: MavType::MAV_TYPE_ONBOARD_CONTROLLER,
        autopilot: MavAutopilot::MAV_AUTOPILOT_INVALID,
        base_mode: MavModeFlag::empty(),
        system_status: MavState::MAV_STATE_STANDBY,
        mavlink_version: 3,
    });
    let mut splitter = FrameSplitter::default();
    let mut counts: BTreeMap<u32, u64> = BTreeMap::new();
    let mut found: Option<(u8, HEARTBEAT_DATA, Instant)> = None;
    let mut peer = opened.fixed;
    let end = Instant::now() + wait;
    let mut seq = 0u8;
    while Instant::now() < end {
        // After the first heartbeat, a second of traffic for the rates.
        if found
            .as_ref()
            .is_some_and(|f| f.2.elapsed() > Duration::from_secs(1))
        {
            break;
        }
        if let Some(to) = peer {
            let f = encode_frame(
                MavHeader {
                    system_id: 1,
                    component_id: COMPANION_COMPONENT,
                    sequence: seq,
                },
                &hb,
            );
            seq = seq.wrapping_add(1);
            opened
                .tx
                .send(&f.bytes, to, crate::daemon::serial_queue::Class::Own)
                .await;
        }
        let Ok(Some(i)) = tokio::time::timeout(Duration::from_millis(500), rx.recv()).await else {
            continue;
        };
        peer = peer.or(Some(i.peer));
        let frames = if i.stream {
            splitter.push_stream(&i.bytes)
        } else {
            splitter.push_datagram(&i.bytes)
        };
        for f in frames {
            if found.is_some() {
                *counts.entry(f.message_id()).or_default() += 1;
            }
            if let Ok(MavMessage::HEARTBEAT(h)) = f.decode() {
                if found.is_none() && h.autopilot != MavAutopilot::MAV_AUTOPILOT_INVALID {
                    found = Some((f.system_id(), h, Instant::now()));
                }
            }
        }
    }
    Ok(found.map(|(sys, h, at)| {
        let secs = at.elapsed().as_secs_f64().max(1e-3);
        let rates: serde_json::Map<String, serde_json::Value> = counts
            .iter()
            .map(|(id, n)| (id.to_string(), json!((*n as f64 / secs).round())))
            .collect();
        json!({
            "address": addr,
            "system_id": sys,
            "autopilot": format!("{:?}", h.autopilot),
            "type": format!("{:?}", h.mavtype),
            "armed": h.base_mode.contains(MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED),
            "custom_mode": h.custom_mode,
            "rates_hz_by_message_id": rates,
        })
    }))
}

/// Open the servo port and ask the SSC-32 for its version.
fn servo(cfg: &Config, wait: Duration, r: &mut Report) {
    let (path, baud) = (&cfg.daemon.servo_port, cfg.daemon.servo_baud);
    let mut port = match serialport::new(path, baud)
        .timeout(Duration::from_millis(50))
        .open()
    {
        Ok(p) => p,
        Err(e) => {
            return r.say(
                "servo",
                false,
                json!({ "port": path, "baud": baud, "error": e.to_string() }),
            )
        }
    };
    let mut answer = Vec::new();
    let end = Instant::now() + wait;
    let mut asked = Instant::now() - Duration::from_secs(1);
    while Instant::now() < end && !answer.ends_with(b"\r") {
        if asked.elapsed() > Duration::from_millis(500) {
            asked = Instant::now();
            let _ = port.write_all(b"VER\r");
        }
        let mut buf = [0u8; 64];
        if let Ok(n) = port.read(&mut buf) {
            answer.extend_from_slice(&buf[..n]);
        }
    }
    if answer.is_empty() {
        r.say(
            "servo",
            false,
            json!({ "port": path, "baud": baud, "error": format!("no answer to VER within {:.1} s", wait.as_secs_f64()) }),
        );
    } else {
        let version = String::from_utf8_lossy(&answer).trim().to_string();
        r.say(
            "servo",
            true,
            json!({ "port": path, "baud": baud, "version": version }),
        );
    }
}
