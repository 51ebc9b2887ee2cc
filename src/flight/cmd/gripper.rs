//! MAV_CMD_DO_GRIPPER: param2 1 closes (grab), 0 opens (release). Needs the
//! servo controller answering.

use super::{Now, Reply};
use crate::flight::companion::{Companion, Outbox};
use crate::supervisor::Command;
use mavlink::dialects::common::{MavResult, COMMAND_LONG_DATA};

pub fn run(c: &mut Companion, cmd: &COMMAND_LONG_DATA, now: &Now, out: &mut Outbox) -> Reply {
    let closed = cmd.param2 >= 0.5;
    let reply = c.supervise(cmd.command, Command::Gripper(closed), now, out);
    if reply.result == MavResult::MAV_RESULT_ACCEPTED {
        c.gripper_closed = closed;
        c.servo.manual_gripper_us = None;
        tracing::info!(closed, "gripper");
    }
    reply
}
