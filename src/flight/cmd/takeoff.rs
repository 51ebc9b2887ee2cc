//! MAV_CMD_NAV_TAKEOFF: climb to the trajectory's start and hover there.
//! IN_PROGRESS until HOVERING (the shell reports progress).

use super::{refuse, Now, Reply};
use crate::flight::companion::{Companion, Outbox};
use crate::flight::to_fcu::starved;
use crate::supervisor::{Command, State};
use mavlink::dialects::common::{MavResult, COMMAND_LONG_DATA};

pub fn run(c: &mut Companion, cmd: &COMMAND_LONG_DATA, now: &Now, out: &mut Outbox) -> Reply {
    if c.state() == State::Idle && now.status.fcu_link {
        if let Some(why) = starved(now.view) {
            return refuse(
                cmd.command,
                MavResult::MAV_RESULT_TEMPORARILY_REJECTED,
                &why,
                out,
            );
        }
    }
    c.supervise(cmd.command, Command::Takeoff, now, out)
}
