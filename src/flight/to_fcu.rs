//! The messages the companion sends the FCU: setpoints (NWU/FLU inside,
//! NED/FRD on the wire through [`crate::frames`]), commands, stream requests.

use super::session::FcuRequest;
use crate::control::Setpoint;
use crate::frames;
use crate::mav::dialect::*;
use crate::mav::{MavMessage, AUTOPILOT_COMPONENT};
use crate::rotation::matrix_to_quaternion;
use nalgebra::Vector3;

/// ATTITUDE, LOCAL_POSITION_NED, HIGHRES_IMU: what the loop needs.
pub const CONTROL_STREAMS: [u32; 3] = [30, 32, 105];

pub fn command(target: u8, command: MavCmd, p: [f32; 7]) -> MavMessage {
    MavMessage::COMMAND_LONG(command_long(command, p, target, AUTOPILOT_COMPONENT))
}

/// COMMAND_LONG's fields for `command` with params `p` to (sys, comp).
pub fn command_long(command: MavCmd, p: [f32; 7], sys: u8, comp: u8) -> COMMAND_LONG_DATA {
    COMMAND_LONG_DATA {
        param1: p[0],
        param2: p[1],
        param3: p[2],
        param4: p[3],
        param5: p[4],
        param6: p[5],
        param7: p[6],
        command,
        target_system: sys,
        target_component: comp,
        confirmation: 0,
    }
}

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

/// A needed stream silent this long is starved whatever its last rate,
/// s: longer than a lockstep SITL's pauses, shorter than the gap of a
/// stream a ground station cut to 4 Hz.
pub const STARVED_SILENCE: f64 = 0.2;

/// The first needed stream delivered below the minimum at `now`, said (a
/// take-off waits for it; the streams are asked for again). A stream that
/// stopped or slowed counts by its silence at once, not by the smoothed
/// rate it had (updated only when one arrives, and slowly).
pub fn starved(v: &super::FcuView, now: f64) -> Option<String> {
    NEEDED.iter().find_map(|&(id, name)| {
        let rate = v.seen.get(&id).map_or(0.0, |s| {
            let silent = now - s.last;
            if silent > STARVED_SILENCE {
                s.rate.min(1.0 / silent)
            } else {
                s.rate
            }
        });
        (rate < MIN_TELEMETRY_HZ).then(|| format!("{name} {rate:.0} Hz < {MIN_TELEMETRY_HZ:.0}"))
    })
}

/// PARAM_REQUEST_READ of one of the FCU's parameters, by name.
pub fn param_read(target: u8, name: &str) -> MavMessage {
    MavMessage::PARAM_REQUEST_READ(PARAM_REQUEST_READ_DATA {
        param_index: -1,
        target_system: target,
        target_component: AUTOPILOT_COMPONENT,
        param_id: name.into(),
    })
}

/// PARAM_SET of one of the FCU's integer parameters (ArduPilot's encoding:
/// the value as a float, not bytewise).
pub fn param_set_int(target: u8, name: &str, value: f32) -> MavMessage {
    MavMessage::PARAM_SET(PARAM_SET_DATA {
        param_value: value,
        target_system: target,
        target_component: AUTOPILOT_COMPONENT,
        param_id: name.into(),
        param_type: MavParamType::MAV_PARAM_TYPE_INT32,
    })
}

pub fn request(target: u8, r: &FcuRequest) -> MavMessage {
    match r {
        FcuRequest::Arm => command(
            target,
            MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
            [1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
        ),
        FcuRequest::Disarm => command(
            target,
            MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
            [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
        ),
        FcuRequest::SetMode(m) => command(target, MavCmd::MAV_CMD_DO_SET_MODE, m.params()),
    }
}

/// EXTENDED_SYS_STATE: the landed state (ArduPilot sends it only if asked).
pub const LANDED_STATE: u32 = 245;
const LANDED_STATE_HZ: f64 = 1.0;

/// SET_MESSAGE_INTERVAL for each control stream at `hz`, and for the
/// landed state at 1 Hz.
pub fn stream_requests(target: u8, hz: f64) -> Vec<MavMessage> {
    let interval = |id: u32, hz: f64| {
        command(
            target,
            MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL,
            [id as f32, (1e6 / hz) as f32, 0.0, 0.0, 0.0, 0.0, 0.0],
        )
    };
    CONTROL_STREAMS
        .into_iter()
        .map(|id| interval(id, hz))
        .chain(std::iter::once(interval(LANDED_STATE, LANDED_STATE_HZ)))
        .collect()
}

/// NAMED_VALUE_INT's name for the lockstep answer.
pub const LOCKSTEP_NAME: &str = "LOCKSTEP";

/// In lockstep (`tick = "telemetry"`), a tick that sends no setpoint still
/// answers its sample, so the SITL's plant never advances without the
/// daemon: NAMED_VALUE_INT "LOCKSTEP" stamped with the sample's time.
/// Its value is the number of servo moves written to the SSC-32 so far
/// (the SITL waits for them too). A real FCU takes it as a debug value
/// and ignores it.
pub fn lockstep_answer(sample_ms: u32, servo_moves: u64) -> MavMessage {
    MavMessage::NAMED_VALUE_INT(NAMED_VALUE_INT_DATA {
        time_boot_ms: sample_ms,
        value: servo_moves as i32,
        name: LOCKSTEP_NAME.into(),
    })
}

/// Whether a NAMED_VALUE_INT is a [`lockstep_answer`].
pub fn is_lockstep_answer(d: &NAMED_VALUE_INT_DATA) -> bool {
    d.name.to_str() == Ok(LOCKSTEP_NAME)
}

/// NAMED_VALUE_INT's name for the servo-move count before a setpoint.
pub const SERVO_MOVES_NAME: &str = "SERVOMOVES";

/// In lockstep, on a tick whose answer is a setpoint and that wrote a
/// servo move: the moves written so far, sent just before the setpoint
/// (which stays the answer), so that the SITL waits for them too.
pub fn servo_moves(sample_ms: u32, servo_moves: u64) -> MavMessage {
    MavMessage::NAMED_VALUE_INT(NAMED_VALUE_INT_DATA {
        time_boot_ms: sample_ms,
        value: servo_moves as i32,
        name: SERVO_MOVES_NAME.into(),
    })
}

/// Whether a NAMED_VALUE_INT is a [`servo_moves`] count.
pub fn is_servo_moves(d: &NAMED_VALUE_INT_DATA) -> bool {
    d.name.to_str() == Ok(SERVO_MOVES_NAME)
}

/// Zero body rates and zero thrust: streamed before the switch.
pub fn idle(target: u8, sample_ms: u32) -> MavMessage {
    setpoint(
        target,
        sample_ms,
        &Setpoint::Rates {
            body_rates: Vector3::zeros(),
            throttle: 0.0,
        },
    )
    .expect("a rate setpoint has a message")
}

/// SET_ATTITUDE_TARGET for a rate or attitude setpoint (None for forces,
/// which no FCU takes). `sample_ms` is the FCU sample it answers.
pub fn setpoint(target: u8, sample_ms: u32, sp: &Setpoint) -> Option<MavMessage> {
    let (q, rates, thrust, type_mask) = match sp {
        Setpoint::Rates {
            body_rates,
            throttle,
        } => (
            [1.0, 0.0, 0.0, 0.0],
            frames::body_flu_to_frd(body_rates),
            *throttle,
            AttitudeTargetTypemask::ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE,
        ),
        Setpoint::Attitude { r, throttle } => (
            frames::quaternion_nwu_flu_to_ned_frd(matrix_to_quaternion(r)),
            Vector3::zeros(),
            *throttle,
            AttitudeTargetTypemask::ATTITUDE_TARGET_TYPEMASK_BODY_ROLL_RATE_IGNORE
                | AttitudeTargetTypemask::ATTITUDE_TARGET_TYPEMASK_BODY_PITCH_RATE_IGNORE
                | AttitudeTargetTypemask::ATTITUDE_TARGET_TYPEMASK_BODY_YAW_RATE_IGNORE,
        ),
        Setpoint::Forces(_) => return None,
    };
    Some(MavMessage::SET_ATTITUDE_TARGET(SET_ATTITUDE_TARGET_DATA {
        time_boot_ms: sample_ms,
        q: q.map(|x| x as f32),
        body_roll_rate: rates.x as f32,
        body_pitch_rate: rates.y as f32,
        body_yaw_rate: rates.z as f32,
        thrust: thrust as f32,
        target_system: target,
        target_component: AUTOPILOT_COMPONENT,
        type_mask,
        thrust_body: [0.0; 3],
    }))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rotation::euler_zyx_to_matrix;

    #[test]
    fn setpoints_go_out_in_frd_and_ned() {
        let m = setpoint(
            7,
            42,
            &Setpoint::Rates {
                body_rates: Vector3::new(0.1, 0.2, 0.3),
                throttle: 0.5,
            },
        );
        let Some(MavMessage::SET_ATTITUDE_TARGET(d)) = m else {
            panic!("{m:?}")
        };
        // FLU → FRD: y and z change sign.
        assert_eq!(
            (d.body_roll_rate, d.body_pitch_rate, d.body_yaw_rate),
            (0.1, -0.2, -0.3)
        );
        assert_eq!((d.thrust, d.time_boot_ms, d.target_system), (0.5, 42, 7));
        assert!(d
            .type_mask
            .contains(AttitudeTargetTypemask::ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE));
        // A yaw of +0.4 rad (NWU, to the left) is −0.4 in NED.
        let a = setpoint(
            1,
            0,
            &Setpoint::Attitude {
                r: euler_zyx_to_matrix(0.4, 0.0, 0.0),
                throttle: 0.3,
            },
        );
        let Some(MavMessage::SET_ATTITUDE_TARGET(d)) = a else {
            panic!("{a:?}")
        };
        let yaw = 2.0 * f64::from(d.q[3]).atan2(f64::from(d.q[0]));
        assert!((yaw + 0.4).abs() < 1e-6, "yaw {yaw}");
        assert!(!d
            .type_mask
            .contains(AttitudeTargetTypemask::ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE));
        assert!(setpoint(1, 0, &Setpoint::Forces([0.0; 6])).is_none());
    }
}
