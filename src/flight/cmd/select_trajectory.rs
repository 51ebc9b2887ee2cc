//! MAV_CMD_USER_1: param1 = index selects a loaded trajectory (the
//! TRAJ_INDEX parameter, so the choice is persisted like any other);
//! param1 = -1 lists them as STATUSTEXT.

use super::{refuse, Now, ParamWrite, Reply};
use crate::flight::companion::{Companion, Outbox};
use crate::mav::dialect::{MavResult, MavSeverity, COMMAND_LONG_DATA};
use crate::supervisor::State;

pub fn run(c: &mut Companion, cmd: &COMMAND_LONG_DATA, _now: &Now, out: &mut Outbox) -> Reply {
    // Exactly -1 lists; any other negative or non-number is no index.
    if cmd.param1 == -1.0 {
        for (i, tr) in c.trajectories.iter().enumerate() {
            let mark = if i == c.cfg.daemon.trajectory_index {
                "*"
            } else {
                " "
            };
            out.say(
                MavSeverity::MAV_SEVERITY_INFO,
                &format!("{mark}traj {i}: {} ({:.0} s)", tr.name, tr.duration()),
            );
        }
        return MavResult::MAV_RESULT_ACCEPTED.into();
    }
    let n = c.trajectories.len();
    let index = cmd.param1 >= 0.0 && cmd.param1.fract() == 0.0 && (cmd.param1 as usize) < n;
    if !index {
        let why = format!("no trajectory {} (0..{})", cmd.param1, n - 1);
        return refuse(cmd.command, MavResult::MAV_RESULT_DENIED, &why, out);
    }
    if matches!(c.sup.state(), State::Tracking | State::Holding) {
        return refuse(
            cmd.command,
            MavResult::MAV_RESULT_DENIED,
            "not while tracking",
            out,
        );
    }
    let i = cmd.param1 as usize;
    out.say(
        MavSeverity::MAV_SEVERITY_INFO,
        &format!("selecting trajectory {i}: {}", c.trajectories[i].name),
    );
    Reply {
        result: MavResult::MAV_RESULT_IN_PROGRESS,
        save: Some(ParamWrite {
            id: "TRAJ_INDEX",
            value: cmd.param1,
        }),
    }
}
