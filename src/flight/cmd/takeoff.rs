//! MAV_CMD_NAV_TAKEOFF: climb to the trajectory's start and hover there.
//! IN_PROGRESS until HOVERING (the shell reports progress).

use super::{refuse, Now, Reply};
use crate::flight::companion::{Companion, Outbox};
use crate::flight::FcuView;
use crate::supervisor::{Command, State};
use mavlink::dialects::common::{MavResult, COMMAND_LONG_DATA};

/// The delivered rate below which the loops are not fed well enough to fly,
/// Hz (PX4 SITL delivers about 215 ATTITUDE, 120 LOCAL_POSITION_NED and 230
/// HIGHRES_IMU of the 250 asked; the loops are discretised for 250).
pub const MIN_TELEMETRY_HZ: f64 = 50.0;

/// The streams the loops need, with names short enough for a STATUSTEXT.
const NEEDED: [(u32, &str); 3] = [
    (30, "ATTITUDE"),
    (32, "LOCAL_POSITION"),
    (105, "HIGHRES_IMU"),
];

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

/// The first needed stream delivered below the minimum, said.
fn starved(v: &FcuView) -> Option<String> {
    NEEDED.iter().find_map(|&(id, name)| {
        let rate = v.seen.get(&id).map_or(0.0, |s| s.rate);
        (rate < MIN_TELEMETRY_HZ).then(|| format!("{name} {rate:.0} Hz < {MIN_TELEMETRY_HZ:.0}"))
    })
}
