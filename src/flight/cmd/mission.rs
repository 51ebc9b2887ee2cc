//! MAV_CMD_MISSION_START (fly the selected trajectory from its start) and
//! MAV_CMD_DO_PAUSE_CONTINUE (param1 0: hold the pose, 1: go on).

use super::{one_of, refuse, Now, Reply};
use crate::flight::companion::{Companion, Outbox};
use crate::mav::dialect::{MavResult, COMMAND_LONG_DATA};
use crate::rotation::rotation_angle_between;
use crate::supervisor::{Command, State};

/// How far from the trajectory's start MISSION_START may begin.
const START_DISTANCE: f64 = 0.02;
const START_ANGLE_DEG: f64 = 1.0;

pub fn start(c: &mut Companion, cmd: &COMMAND_LONG_DATA, now: &Now, out: &mut Outbox) -> Reply {
    if let Some(why) = away_from_start(c) {
        return refuse(cmd.command, MavResult::MAV_RESULT_DENIED, &why, out);
    }
    c.supervise(cmd.command, Command::Start, now, out)
}

pub fn pause_continue(
    c: &mut Companion,
    cmd: &COMMAND_LONG_DATA,
    now: &Now,
    out: &mut Outbox,
) -> Reply {
    match one_of(
        cmd,
        1,
        &[(0.0, Command::Pause), (1.0, Command::Resume)],
        out,
    ) {
        Ok(sc) => c.supervise(cmd.command, sc, now, out),
        Err(r) => r,
    }
}

/// Why MISSION_START would jump: the vehicle was moved off the
/// trajectory's start by streamed targets (or it ended elsewhere).
fn away_from_start(c: &Companion) -> Option<String> {
    if c.sup.state() != State::Hovering {
        return None;
    }
    let at = c.last_ee?;
    let start = c.trajectory.sample(0.0);
    let d = (at.p - start.p).norm();
    let a = rotation_angle_between(&at.r, &start.r);
    (d > START_DISTANCE || a > START_ANGLE_DEG.to_radians()).then(|| {
        format!(
            "{d:.2} m, {:.0} deg from the start: stream a target there",
            a.to_degrees()
        )
    })
}
