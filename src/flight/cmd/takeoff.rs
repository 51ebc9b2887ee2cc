//! MAV_CMD_NAV_TAKEOFF: climb to the trajectory's start and hover there.
//! IN_PROGRESS until HOVERING (the shell reports progress).

use super::{refuse, Now, Reply};
use crate::flight::companion::{Companion, Outbox};
use crate::mav::dialect::COMMAND_LONG_DATA;
use crate::supervisor::{Command, State};

pub fn run(c: &mut Companion, cmd: &COMMAND_LONG_DATA, now: &Now, out: &mut Outbox) -> Reply {
    if c.state() == State::Idle && now.status.fcu_link {
        if let Some((result, why)) = c.takeoff_blocker(now.view) {
            return refuse(cmd.command, result, &why, out);
        }
    }
    c.supervise(cmd.command, Command::Takeoff, now, out)
}
