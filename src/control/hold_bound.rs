//! A body-rate command kept to one the FCU could hold safely.
//!
//! Why: PX4 flies the last setpoint for COM_OF_LOSS_T after the companion
//! goes silent (a crash, a kill -9), then switches to its failsafe mode. A
//! body-rate command held that long turns the vehicle by |ω|·T. Against PX4
//! SIH the rate-mode tuning's roll and pitch commands reach 1.9 rad/s (99th
//! percentile in hover): held 0.3 s, 33° on top of the tilt already there.
//! So each command's roll and pitch rates are scaled so that, held for T,
//! the tilt would stay within `max_tilt`, or within the tilt the loop asks
//! for or already has if that is more (the bound must not cap flight).
//! Rates toward level are cut only where held they would overshoot past
//! that on the other side; yaw rate is left alone.

/// How long the FCU holds a setpoint, and the tilt that may reach.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HoldBound {
    /// s (PX4's COM_OF_LOSS_T).
    pub seconds: f64,
    /// rad.
    pub max_tilt: f64,
}

impl HoldBound {
    /// The factor in [0, 1] for the roll and pitch rates (p, q, body FLU,
    /// rad/s) at roll φ and pitch θ (rad), the loop asking for a tilt of
    /// `wanted` (rad). Small angles: the tilt vector (φ, θ) moves by
    /// (p, q)·T while the command is held.
    pub fn scale(&self, phi: f64, theta: f64, p: f64, q: f64, wanted: f64) -> f64 {
        let t = [phi, theta];
        let d = [p * self.seconds, q * self.seconds];
        let tt = t[0] * t[0] + t[1] * t[1];
        let dd = d[0] * d[0] + d[1] * d[1];
        let limit = self.max_tilt.max(tt.sqrt()).max(wanted);
        let end = (t[0] + d[0]).powi(2) + (t[1] + d[1]).powi(2);
        if !(self.seconds > 0.0 && dd > 0.0 && end.is_finite() && limit.is_finite())
            || end <= limit * limit
        {
            return 1.0;
        }
        // The largest s with |t + s·d| = limit; |t| ≤ limit keeps it real
        // and non-negative.
        let td = t[0] * d[0] + t[1] * d[1];
        let disc = (td * td - dd * (tt - limit * limit)).max(0.0);
        let s = (-td + disc.sqrt()) / dd;
        if s.is_finite() {
            s.clamp(0.0, 1.0)
        } else {
            1.0
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const B: HoldBound = HoldBound {
        seconds: 0.3,
        max_tilt: 0.4,
    };

    fn held(phi: f64, theta: f64, p: f64, q: f64) -> f64 {
        let s = B.scale(phi, theta, p, q, 0.0);
        ((phi + s * p * B.seconds).powi(2) + (theta + s * q * B.seconds).powi(2)).sqrt()
    }

    #[test]
    fn small_commands_pass_and_large_ones_are_cut_to_the_bound() {
        assert_eq!(B.scale(0.05, 0.0, 0.5, 0.3, 0.0), 1.0);
        // 3 rad/s of roll held 0.3 s from 0.05 rad: 0.95 rad, cut to 0.4.
        let s = B.scale(0.05, 0.0, 3.0, 0.0, 0.0);
        assert!((s - (0.35 / 0.9)).abs() < 1e-12, "{s}");
        for (phi, theta, p, q) in [
            (0.1, -0.2, 2.0, -3.0),
            (0.0, 0.0, -3.0, 3.0),
            (0.3, 0.1, 0.0, 3.0),
        ] {
            assert!(
                (held(phi, theta, p, q) - 0.4).abs() < 1e-9,
                "{phi} {theta} {p} {q}"
            );
        }
    }

    #[test]
    fn rates_toward_level_are_never_cut_and_beyond_the_bound_tilt_does_not_grow() {
        // Tilted 0.3 rad in roll, rolling back at 1.5 rad/s.
        assert_eq!(B.scale(0.3, 0.0, -1.5, 0.0, 0.0), 1.0);
        // Already at 0.5 rad (beyond the bound): a turn sideways may not
        // add tilt, a return to level passes.
        assert!(held(0.5, 0.0, 0.0, 2.0) <= 0.5 + 1e-9);
        assert_eq!(B.scale(0.5, 0.0, -1.0, 0.0, 0.0), 1.0);
        // Non-finite input leaves the command to the caller's checks.
        assert_eq!(B.scale(f64::NAN, 0.0, 1.0, 0.0, 0.0), 1.0);
    }

    #[test]
    fn a_tilt_the_loop_asks_for_is_not_capped_and_no_hold_time_is_no_bound() {
        // The loop wants 0.6 rad: rates toward it pass where the 0.4 bound
        // alone would cut them.
        assert!(B.scale(0.35, 0.0, 0.5, 0.0, 0.0) < 1.0);
        assert_eq!(B.scale(0.35, 0.0, 0.5, 0.0, 0.6), 1.0);
        // COM_OF_LOSS_T = 0 (nothing held), or no roll and pitch rate, at a
        // tilt beyond the bound: no 0/0.
        let zero = HoldBound {
            seconds: 0.0,
            max_tilt: 0.4,
        };
        assert_eq!(zero.scale(0.5, 0.1, 2.0, 0.0, 0.0), 1.0);
        assert_eq!(B.scale(0.5, 0.1, 0.0, 0.0, 0.0), 1.0);
    }
}
