//! SET_ATTITUDE_TARGET as PX4's `mavlink_receiver` reads it (PX4-Autopilot
//! `handle_message_set_attitude_target`), not as the daemon means it: the
//! attitude unless ATTITUDE_IGNORE; else body rates only when neither the
//! roll nor the pitch rate is ignored (otherwise the message is no setpoint
//! at all); thrust from `thrust` (−z of FRD), from `thrust_body` with
//! THRUST_BODY_SET, and **zero** with THROTTLE_IGNORE (PX4 fills a fresh
//! setpoint, so an ignored throttle is no thrust, not the last one).

use crate::ned;
use aeromanip::mav::dialect::{AttitudeTargetTypemask as Mask, SET_ATTITUDE_TARGET_DATA};
use nalgebra::{Matrix3, Vector3};

#[derive(Debug, Clone)]
pub enum Setpoint {
    /// Body rates (FLU) and throttle.
    Rates { w: Vector3<f64>, throttle: f64 },
    /// Attitude (world NWU from body FLU) and throttle.
    Attitude { r: Matrix3<f64>, throttle: f64 },
}

/// The setpoint PX4 takes from a SET_ATTITUDE_TARGET, if any.
pub fn setpoint_of(d: &SET_ATTITUDE_TARGET_DATA) -> Option<Setpoint> {
    let m = d.type_mask;
    let throttle = if m.contains(Mask::ATTITUDE_TARGET_TYPEMASK_THRUST_BODY_SET) {
        -f64::from(d.thrust_body[2])
    } else if m.contains(Mask::ATTITUDE_TARGET_TYPEMASK_THROTTLE_IGNORE) {
        0.0
    } else {
        f64::from(d.thrust)
    };
    let throttle = if throttle.is_finite() {
        throttle.clamp(0.0, 1.0)
    } else {
        0.0
    };
    if !m.contains(Mask::ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE) {
        return Some(Setpoint::Attitude {
            r: ned::attitude_from_ned_frd_quaternion(d.q.map(f64::from)),
            throttle,
        });
    }
    let rates_set = !m.intersects(
        Mask::ATTITUDE_TARGET_TYPEMASK_BODY_ROLL_RATE_IGNORE
            | Mask::ATTITUDE_TARGET_TYPEMASK_BODY_PITCH_RATE_IGNORE,
    );
    if !rates_set {
        return None;
    }
    // PX4 passes an ignored yaw rate on as NaN; its rate loop then has no
    // yaw demand, held here as zero.
    let yaw = if m.contains(Mask::ATTITUDE_TARGET_TYPEMASK_BODY_YAW_RATE_IGNORE) {
        0.0
    } else {
        f64::from(d.body_yaw_rate)
    };
    let frd = Vector3::new(
        f64::from(d.body_roll_rate),
        f64::from(d.body_pitch_rate),
        yaw,
    );
    Some(Setpoint::Rates {
        w: ned::frd_to_flu(&frd),
        throttle,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn msg(type_mask: Mask, thrust: f32, thrust_body: [f32; 3]) -> SET_ATTITUDE_TARGET_DATA {
        SET_ATTITUDE_TARGET_DATA {
            q: [1.0, 0.0, 0.0, 0.0],
            body_roll_rate: 0.1,
            body_pitch_rate: 0.2,
            body_yaw_rate: 0.3,
            thrust,
            type_mask,
            thrust_body,
            ..Default::default()
        }
    }

    fn throttle(sp: Option<Setpoint>) -> f64 {
        match sp.expect("a setpoint") {
            Setpoint::Rates { throttle, .. } | Setpoint::Attitude { throttle, .. } => throttle,
        }
    }

    #[test]
    fn an_ignored_throttle_is_no_thrust_as_in_px4() {
        let att = Mask::ATTITUDE_TARGET_TYPEMASK_THROTTLE_IGNORE;
        assert_eq!(throttle(setpoint_of(&msg(att, 0.6, [0.0; 3]))), 0.0);
        let rates = att | Mask::ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE;
        assert_eq!(throttle(setpoint_of(&msg(rates, 0.6, [0.0; 3]))), 0.0);
        let t = throttle(setpoint_of(&msg(Mask::empty(), 0.6, [0.0; 3])));
        assert!((t - 0.6).abs() < 1e-6, "{t}");
    }

    #[test]
    fn thrust_body_set_takes_the_body_vector_up_the_frd_z() {
        let m = Mask::ATTITUDE_TARGET_TYPEMASK_THRUST_BODY_SET;
        let t = throttle(setpoint_of(&msg(m, 0.9, [0.0, 0.0, -0.45])));
        assert!((t - 0.45).abs() < 1e-6, "{t}");
        // A body thrust pointing down is no lift, not a negative one.
        assert_eq!(throttle(setpoint_of(&msg(m, 0.9, [0.0, 0.0, 0.3]))), 0.0);
    }

    #[test]
    fn rates_need_roll_and_pitch_and_a_missing_yaw_rate_is_zero() {
        let no_att = Mask::ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE;
        for ignored in [
            Mask::ATTITUDE_TARGET_TYPEMASK_BODY_ROLL_RATE_IGNORE,
            Mask::ATTITUDE_TARGET_TYPEMASK_BODY_PITCH_RATE_IGNORE,
        ] {
            assert!(setpoint_of(&msg(no_att | ignored, 0.5, [0.0; 3])).is_none());
        }
        let m = no_att | Mask::ATTITUDE_TARGET_TYPEMASK_BODY_YAW_RATE_IGNORE;
        let Some(Setpoint::Rates { w, .. }) = setpoint_of(&msg(m, 0.5, [0.0; 3])) else {
            panic!("rates expected")
        };
        assert!((w - Vector3::new(0.1, -0.2, 0.0)).norm() < 1e-6, "{w}");
    }

    #[test]
    fn a_nan_thrust_is_no_thrust() {
        assert_eq!(
            throttle(setpoint_of(&msg(Mask::empty(), f32::NAN, [0.0; 3]))),
            0.0
        );
    }
}
