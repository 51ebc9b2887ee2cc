//! Helpers for the flight tests: a companion and FCU views made by hand.

use super::fcu_view::{FcuView, Seen};
use super::{Companion, Outbox};
use crate::config::Config;
use crate::mav::MavMessage;
use crate::trajectory::parse_trajectory;

/// The embedded configuration's two trajectories.
pub fn trajectories() -> Vec<crate::trajectory::Trajectory> {
    [
        include_str!("../../config/trajectories/helix_fixed.toml"),
        include_str!("../../config/trajectories/point_to_point.toml"),
    ]
    .iter()
    .map(|t| parse_trajectory(t, "embedded").unwrap())
    .collect()
}

pub fn companion(cfg: Config) -> Companion {
    Companion::new(cfg, trajectories())
}

/// A PX4 FCU heard from at `now` (heartbeat, landed state, attitude,
/// position, IMU).
pub fn view_at(now: f64, landed: bool, armed: bool, custom_mode: u32) -> FcuView {
    let mut v = FcuView::new(9.81);
    v.system_id = Some(1);
    v.autopilot = Some(crate::mav::dialect::MavAutopilot::MAV_AUTOPILOT_PX4);
    v.landed = landed;
    v.armed = armed;
    v.custom_mode = custom_mode;
    for id in [0, 30, 32, 105, 245] {
        v.seen.insert(
            id,
            Seen {
                count: 1,
                last: now,
                rate: 250.0,
            },
        );
    }
    v
}

/// The STATUSTEXTs an outbox holds for the ground stations.
/// (A long text's chunks joined, as a ground station joins them.)
pub fn texts(out: &Outbox) -> Vec<String> {
    let mut all: Vec<(u16, String)> = Vec::new();
    for m in &out.to_gcs {
        let MavMessage::STATUSTEXT(s) = m else {
            continue;
        };
        let len = s.text.iter().position(|&b| b == 0).unwrap_or(s.text.len());
        let text = String::from_utf8_lossy(&s.text[..len]).to_string();
        match all.last_mut() {
            Some((id, t)) if s.id != 0 && *id == s.id && s.chunk_seq > 0 => t.push_str(&text),
            _ => all.push((s.id, text)),
        }
    }
    all.into_iter().map(|(_, t)| t).collect()
}
