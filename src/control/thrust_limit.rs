//! The force the ζ loop may ask of the rotors: never downward, never tilted
//! past the configured limit.
//!
//! The paper's (54) assumes Fz > 0; a vertical step down, a large descent
//! acceleration or a disturbance estimate that integrated the ground
//! reaction can ask for less. A quadrotor cannot pull down, and a tilt past
//! `limits.max_tilt_deg` trades altitude for a horizontal acceleration the
//! vehicle does not need: both are saturated here, keeping the demand's
//! horizontal direction, instead of refusing the tick (which would leave an
//! armed vehicle without setpoints).

use nalgebra::Vector3;

/// The least vertical force as a fraction of the nominal weight: at most a
/// 0.8 g descent acceleration, and (54) stays well conditioned.
pub const MIN_LIFT_FRACTION: f64 = 0.2;

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ThrustLimit {
    /// Largest angle of the thrust from the vertical, rad (0 < · < π/2).
    pub max_tilt: f64,
    /// Least vertical force, N.
    pub min_lift: f64,
}

/// What the limit did to a demand.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Limited {
    /// The vertical force was raised to the minimum.
    pub lift: bool,
    /// The horizontal force was cut to the tilt limit.
    pub tilt: bool,
}

impl Limited {
    pub fn any(self) -> bool {
        self.lift || self.tilt
    }
}

impl ThrustLimit {
    /// The force flown for the demand `f` (world frame, N). A non-finite
    /// demand is returned as it is (the caller refuses it).
    pub fn apply(&self, f: Vector3<f64>) -> (Vector3<f64>, Limited) {
        if !f.iter().all(|v| v.is_finite()) {
            return (f, Limited::default());
        }
        let mut out = f;
        let mut lim = Limited::default();
        if out.z < self.min_lift {
            out.z = self.min_lift;
            lim.lift = true;
        }
        let horizontal = out.xy().norm();
        let most = out.z * self.max_tilt.tan();
        if horizontal > most {
            let k = most / horizontal;
            out.x *= k;
            out.y *= k;
            lim.tilt = true;
        }
        (out, lim)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const LIMIT: ThrustLimit = ThrustLimit {
        max_tilt: 0.5,
        min_lift: 2.0,
    };

    fn tilt(f: &Vector3<f64>) -> f64 {
        f.xy().norm().atan2(f.z)
    }

    #[test]
    fn a_demand_inside_the_limits_is_flown_as_asked() {
        let f = Vector3::new(1.0, -0.5, 12.0);
        assert_eq!(LIMIT.apply(f), (f, Limited::default()));
    }

    #[test]
    fn downward_and_zero_demands_become_the_minimum_lift_keeping_direction() {
        for f in [
            Vector3::new(0.0, 0.0, 0.0),
            Vector3::new(0.0, 0.0, -30.0),
            Vector3::new(3.0, 4.0, -1.0),
        ] {
            let (out, lim) = LIMIT.apply(f);
            assert!(lim.lift, "{f:?}");
            assert_eq!(out.z, 2.0);
            assert!(tilt(&out) <= 0.5 + 1e-12);
            // The horizontal direction is kept.
            if f.xy().norm() > 0.0 {
                assert!((out.xy().normalize() - f.xy().normalize()).norm() < 1e-12);
            }
        }
    }

    #[test]
    fn a_steep_demand_is_cut_to_the_tilt_limit_at_its_own_lift() {
        let f = Vector3::new(10.0, 10.0, 10.0);
        let (out, lim) = LIMIT.apply(f);
        assert_eq!(
            lim,
            Limited {
                lift: false,
                tilt: true
            }
        );
        assert_eq!(out.z, 10.0);
        assert!((tilt(&out) - 0.5).abs() < 1e-12);
        assert!(lim.any());
    }

    #[test]
    fn non_finite_demands_pass_through_for_the_caller_to_refuse() {
        let f = Vector3::new(f64::NAN, 0.0, 1.0);
        let (out, lim) = LIMIT.apply(f);
        assert!(out.x.is_nan() && !lim.any());
    }
}
