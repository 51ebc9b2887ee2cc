//! A circular helix about a vertical axis, started from rest and stopped at
//! rest by quintic speed ramps.
//!
//! The path parameter τ(t) has τ̇ rising from 0 to 1 along the quintic blend
//! over `ramp` seconds, staying 1, and falling back over the last `ramp`
//! seconds; τ̇ and τ̈ are continuous, so the IK sees no step in acceleration.

use super::quintic::quintic_blend;
use super::PositionSample;
use nalgebra::Vector3;
use std::f64::consts::TAU;

#[derive(Debug, Clone, PartialEq)]
pub struct Helix {
    pub center: Vector3<f64>,
    pub radius: f64,
    /// Time for one turn at full speed, s.
    pub period: f64,
    /// Total rise over the whole path, m.
    pub climb: f64,
    /// Length of the start and stop ramps, s.
    pub ramp: f64,
    /// Angle of the start point about the axis, rad (0 = +x, north).
    pub start_angle: f64,
    /// +1 counter-clockwise seen from above (towards west from north), −1 clockwise.
    pub direction: f64,
    /// Length of the whole path, s.
    pub duration: f64,
}

/// ∫0^u of the quintic blend.
#[inline]
fn blend_integral(u: f64) -> f64 {
    let u4 = u * u * u * u;
    u4 * (2.5 - 3.0 * u + u * u)
}

impl Helix {
    /// τ, τ̇, τ̈ at time t.
    fn path_time(&self, t: f64) -> (f64, f64, f64) {
        let (r, d) = (self.ramp, self.duration);
        let t = t.clamp(0.0, d);
        if r <= 0.0 {
            return (t, 1.0, 0.0);
        }
        if t < r {
            let u = t / r;
            let (b, bd, _) = quintic_blend(u);
            (r * blend_integral(u), b, bd / r)
        } else if t > d - r {
            let u = (d - t) / r;
            let (b, bd, _) = quintic_blend(u);
            (d - r - r * blend_integral(u), b, -bd / r)
        } else {
            (t - 0.5 * r, 1.0, 0.0)
        }
    }

    /// Total path time τ at the end.
    fn path_length(&self) -> f64 {
        self.duration - self.ramp.max(0.0)
    }

    pub fn sample(&self, t: f64) -> PositionSample {
        let (tau, taud, taudd) = self.path_time(t);
        let omega = self.direction * TAU / self.period;
        let vz = if self.path_length() > 0.0 {
            self.climb / self.path_length()
        } else {
            0.0
        };
        let ang = self.start_angle + omega * tau;
        let (s, c) = ang.sin_cos();
        let (angd, angdd) = (omega * taud, omega * taudd);
        let r = self.radius;
        PositionSample {
            p: self.center + Vector3::new(r * c, r * s, vz * tau),
            v: Vector3::new(-r * s * angd, r * c * angd, vz * taud),
            a: Vector3::new(
                -r * c * angd * angd - r * s * angdd,
                -r * s * angd * angd + r * c * angdd,
                vz * taudd,
            ),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::trajectory::{
        test_support::check_derivatives, OrientationPath, PositionPath, Trajectory,
    };
    use approx::assert_relative_eq;
    use nalgebra::Matrix3;

    fn helix() -> Helix {
        Helix {
            center: Vector3::new(0.0, 0.0, 1.0),
            radius: 0.5,
            period: 20.0,
            climb: 0.5,
            ramp: 3.0,
            start_angle: 0.0,
            direction: 1.0,
            duration: 60.0,
        }
    }

    #[test]
    fn starts_and_ends_at_rest_and_climbs_as_asked() {
        let h = helix();
        let s0 = h.sample(0.0);
        assert_relative_eq!(s0.p, Vector3::new(0.5, 0.0, 1.0));
        assert_eq!(s0.v, Vector3::zeros());
        assert_eq!(s0.a.norm(), 0.0);
        let end = h.sample(60.0);
        assert_relative_eq!(end.v.norm(), 0.0, epsilon = 1e-15);
        assert_relative_eq!(end.p.z, 1.5, epsilon = 1e-12);
        // Full speed in the middle: |v_horizontal| = r·2π/T.
        let mid = h.sample(30.0);
        assert_relative_eq!(mid.v.xy().norm(), 0.5 * TAU / 20.0, epsilon = 1e-12);
        assert_relative_eq!((mid.p - h.center).xy().norm(), 0.5, epsilon = 1e-12);
    }

    #[test]
    fn derivatives_match_finite_differences_through_the_ramps() {
        let tr = Trajectory {
            name: "h".into(),
            base_duration: 60.0,
            position: PositionPath::Helix(helix()),
            orientation: OrientationPath::Fixed(Matrix3::identity()),
            speed: 1.0,
        };
        for t in [0.5, 2.9, 3.1, 20.0, 57.2, 59.5] {
            check_derivatives(&tr, t, 1e-6);
        }
        let fast = tr.with_speed(10.0);
        for t in [0.05, 0.29, 0.31, 3.0, 5.95] {
            check_derivatives(&fast, t, 1e-4);
        }
    }
}
