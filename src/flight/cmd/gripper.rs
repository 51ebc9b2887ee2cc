//! MAV_CMD_DO_GRIPPER: param2 1 closes (grab), 0 opens (release). Needs the
//! servo controller answering.

use super::{one_of, Now, Reply};
use crate::flight::companion::{Companion, Outbox};
use crate::mav::dialect::{MavResult, COMMAND_LONG_DATA};
use crate::supervisor::Command;

pub fn run(c: &mut Companion, cmd: &COMMAND_LONG_DATA, now: &Now, out: &mut Outbox) -> Reply {
    // GRIPPER_ACTION_RELEASE 0, GRIPPER_ACTION_GRAB 1.
    let closed = match one_of(cmd, 2, &[(0.0, false), (1.0, true)], out) {
        Ok(c) => c,
        Err(r) => return r,
    };
    let reply = c.supervise(cmd.command, Command::Gripper(closed), now, out);
    if reply.result == MavResult::MAV_RESULT_ACCEPTED {
        c.gripper_closed = closed;
        c.gripper_moved_at = now.t;
        // The z observer's weight before the payload, to tell its mass.
        c.weight_at_grab = if closed { c.z_estimate() } else { None };
        c.servo.manual_gripper_us = None;
        tracing::info!(closed, "gripper");
    }
    reply
}
