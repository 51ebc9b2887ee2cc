//! The companion's commands (COMMAND_LONG / COMMAND_INT to component 191),
//! one file per command or family: decode the parameters, check them
//! against the state, act, and say the result. The shell sends the
//! COMMAND_ACK, then whatever the command put in the outbox.

mod gripper;
mod land;
mod mission;
mod request_message;
mod select_trajectory;
mod set_servo;
mod takeoff;

pub use request_message::autopilot_version;

use super::companion::{Companion, Outbox};
use super::fcu_view::FcuView;
use super::telemetry::LoopTiming;
use crate::mav::dialect::{MavCmd, MavResult, MavSeverity, COMMAND_LONG_DATA};
use crate::supervisor::{Command as SupCmd, Decision, Status};

/// What a command sees of the moment it runs.
pub struct Now<'a> {
    /// The control clock, s.
    pub t: f64,
    pub status: Status,
    pub view: &'a FcuView,
    /// The companion's clock for its own messages, ms.
    pub time_boot_ms: u32,
    pub timing: LoopTiming,
}

/// A parameter the command wants written through the parameter service
/// (persisted like any other set); the command finishes when it is saved.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ParamWrite {
    pub id: &'static str,
    pub value: f32,
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Reply {
    pub result: MavResult,
    pub save: Option<ParamWrite>,
}

impl From<MavResult> for Reply {
    fn from(result: MavResult) -> Self {
        Reply { result, save: None }
    }
}

type Handler = fn(&mut Companion, &COMMAND_LONG_DATA, &Now, &mut Outbox) -> Reply;

/// Every command the companion handles; anything else is UNSUPPORTED.
pub const COMMANDS: &[(MavCmd, Handler)] = &[
    (MavCmd::MAV_CMD_NAV_TAKEOFF, takeoff::run),
    (MavCmd::MAV_CMD_NAV_LAND, land::run),
    (MavCmd::MAV_CMD_MISSION_START, mission::start),
    (MavCmd::MAV_CMD_DO_PAUSE_CONTINUE, mission::pause_continue),
    (MavCmd::MAV_CMD_DO_GRIPPER, gripper::run),
    (MavCmd::MAV_CMD_DO_SET_SERVO, set_servo::run),
    (MavCmd::MAV_CMD_USER_1, select_trajectory::run),
    (MavCmd::MAV_CMD_REQUEST_MESSAGE, request_message::run),
    (REQUEST_CAPABILITIES, request_message::capabilities),
];

/// Superseded by REQUEST_MESSAGE 148; older ground stations still send it.
#[allow(deprecated)]
const REQUEST_CAPABILITIES: MavCmd = MavCmd::MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES;

/// Commands a retry runs again rather than answering from the retry cache.
pub fn idempotent(c: MavCmd) -> bool {
    // A retried REQUEST_MESSAGE means the message was lost too: send again.
    c == MavCmd::MAV_CMD_REQUEST_MESSAGE || c == REQUEST_CAPABILITIES
}

impl Companion {
    /// Run one command now.
    pub fn command(&mut self, c: &COMMAND_LONG_DATA, now: &Now, out: &mut Outbox) -> Reply {
        match COMMANDS.iter().find(|(id, _)| *id == c.command) {
            Some((_, run)) => run(self, c, now, out),
            None => {
                out.say(
                    MavSeverity::MAV_SEVERITY_INFO,
                    &format!("{} unsupported by companion", short(c.command)),
                );
                MavResult::MAV_RESULT_UNSUPPORTED.into()
            }
        }
    }

    /// A supervisor command and its transition.
    fn supervise(&mut self, cmd: MavCmd, sc: SupCmd, now: &Now, out: &mut Outbox) -> Reply {
        let (decision, tr) = self.sup.command(now.t, sc, &now.status);
        if let Some(tr) = tr {
            self.on_transition(&tr, now.t, out);
        }
        match decision {
            Decision::Accepted => match sc {
                SupCmd::Takeoff | SupCmd::Land => MavResult::MAV_RESULT_IN_PROGRESS.into(),
                _ => MavResult::MAV_RESULT_ACCEPTED.into(),
            },
            Decision::Denied(why) => refuse(cmd, MavResult::MAV_RESULT_DENIED, &why, out),
            Decision::TemporarilyRejected(why) => {
                refuse(cmd, MavResult::MAV_RESULT_TEMPORARILY_REJECTED, &why, out)
            }
        }
    }
}

/// A refusal: the result, a log line and a STATUSTEXT with the reason.
pub fn refuse(command: MavCmd, result: MavResult, why: &str, out: &mut Outbox) -> Reply {
    let word = match result {
        MavResult::MAV_RESULT_TEMPORARILY_REJECTED => "rejected",
        MavResult::MAV_RESULT_UNSUPPORTED => "unsupported",
        MavResult::MAV_RESULT_FAILED => "failed",
        _ => "denied",
    };
    tracing::warn!(command = ?command, %why, "command {word}");
    out.say(
        MavSeverity::MAV_SEVERITY_WARNING,
        &format!("{} {word}: {why}", short(command)),
    );
    result.into()
}

/// An enumerated parameter (`index` 1–7): exactly one of `options`, else
/// DENIED naming the parameter and what it takes (NaN and ±inf included:
/// a release or a resume must never come from an unreadable value).
pub fn one_of<T: Copy>(
    cmd: &COMMAND_LONG_DATA,
    index: usize,
    options: &[(f32, T)],
    out: &mut Outbox,
) -> Result<T, Reply> {
    let v = [
        cmd.param1, cmd.param2, cmd.param3, cmd.param4, cmd.param5, cmd.param6, cmd.param7,
    ][index - 1];
    if let Some(&(_, t)) = options.iter().find(|(x, _)| *x == v) {
        return Ok(t);
    }
    let allowed: Vec<String> = options.iter().map(|(x, _)| format!("{x}")).collect();
    let why = format!("param{index} {v}: not {}", allowed.join("/"));
    Err(refuse(cmd.command, MavResult::MAV_RESULT_DENIED, &why, out))
}

/// A command's name without the MAV_CMD_ prefix (STATUSTEXT holds 50 characters).
pub fn short(c: MavCmd) -> String {
    let s = format!("{c:?}");
    s.strip_prefix("MAV_CMD_").unwrap_or(&s).to_string()
}

#[cfg(test)]
mod tests;
