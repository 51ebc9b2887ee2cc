//! MAV_CMD_DO_SET_SERVO: param1 the SSC-32 channel, param2 the pulse, µs.
//! The gripper any time but while tracking; the arm's joints only on the
//! ground (in the air the σ loop owns them), through the driver so the move
//! keeps the servo's speed.

use super::{refuse, Now, Reply};
use crate::flight::companion::{Companion, Outbox};
use crate::mav::dialect::{MavResult, COMMAND_LONG_DATA};
use crate::supervisor::State;

/// The SSC-32's channels.
const CHANNELS: std::ops::RangeInclusive<f32> = 0.0..=31.0;

pub fn run(c: &mut Companion, cmd: &COMMAND_LONG_DATA, _now: &Now, out: &mut Outbox) -> Reply {
    let deny =
        |why: &str, out: &mut Outbox| refuse(cmd.command, MavResult::MAV_RESULT_DENIED, why, out);
    let channel = cmd.param1;
    let us = f64::from(cmd.param2);
    if channel.fract() != 0.0 || !CHANNELS.contains(&channel) {
        return deny(&format!("no servo channel {channel}"), out);
    }
    let ch = channel as u8;
    let s = &c.cfg.servos;
    let state = c.sup.state();
    if ch == s.gripper.channel {
        let g = &s.gripper;
        let (lo, hi) = (g.open_us.min(g.closed_us), g.open_us.max(g.closed_us));
        if !(lo..=hi).contains(&us) {
            return deny(&format!("gripper {us} us outside [{lo}, {hi}]"), out);
        }
        if matches!(state, State::Tracking | State::Holding) {
            return deny("not while tracking", out);
        }
        c.servo.manual_gripper_us = Some(us);
        tracing::info!(channel = ch, pulse_us = us, "manual gripper pulse");
        return MavResult::MAV_RESULT_ACCEPTED.into();
    }
    let joint = match ch {
        _ if ch == s.joint1.channel => 0,
        _ if ch == s.joint2.channel => 1,
        _ => return deny(&format!("channel {ch} is no arm servo"), out),
    };
    let cal = if joint == 0 { &s.joint1 } else { &s.joint2 };
    let [lo, hi] = cal.travel_us;
    if !(lo..=hi).contains(&us) {
        return deny(&format!("{us} us outside travel [{lo}, {hi}]"), out);
    }
    if !(state == State::Idle && c.fcu_on_ground()) {
        return deny(&format!("joints by hand only on the ground ({state})"), out);
    }
    let angle = cal.angle_for(us);
    c.joints_ref[joint] = angle;
    tracing::info!(channel = ch, pulse_us = us, angle, "manual joint pulse");
    MavResult::MAV_RESULT_ACCEPTED.into()
}
