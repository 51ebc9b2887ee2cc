//! MAV_CMD_NAV_LAND: hand the vehicle to the FCU's landing mode; IN_PROGRESS
//! until it has landed and disarmed.

use super::{Now, Reply};
use crate::flight::companion::{Companion, Outbox};
use crate::mav::dialect::COMMAND_LONG_DATA;
use crate::supervisor::Command;

pub fn run(c: &mut Companion, cmd: &COMMAND_LONG_DATA, now: &Now, out: &mut Outbox) -> Reply {
    c.supervise(cmd.command, Command::Land, now, out)
}
