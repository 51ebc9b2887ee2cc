//! MAV_CMD_NAV_TAKEOFF: climb to the trajectory's start and hover there.
//! IN_PROGRESS until HOVERING (the shell reports progress).

use super::{Now, Reply};
use crate::flight::companion::{Companion, Outbox};
use crate::supervisor::Command;
use mavlink::dialects::common::COMMAND_LONG_DATA;

pub fn run(c: &mut Companion, cmd: &COMMAND_LONG_DATA, now: &Now, out: &mut Outbox) -> Reply {
    c.supervise(cmd.command, Command::Takeoff, now, out)
}
