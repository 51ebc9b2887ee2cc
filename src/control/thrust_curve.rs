//! Collective thrust (N) ↔ normalised throttle (0..1), the way PX4 models it:
//! T = Tmax·(k·u² + (1 − k)·u), k = THR_MDL_FAC.

#[derive(Debug, Clone, Copy, PartialEq, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ThrustCurve {
    /// Collective thrust at full throttle, N.
    pub max_thrust: f64,
    /// 0 linear, 1 quadratic.
    pub model_factor: f64,
}

impl ThrustCurve {
    pub fn thrust(&self, u: f64) -> f64 {
        let u = u.clamp(0.0, 1.0);
        self.max_thrust * (self.model_factor * u * u + (1.0 - self.model_factor) * u)
    }

    /// The throttle giving `thrust`, clamped to 0..1.
    pub fn throttle(&self, thrust: f64) -> f64 {
        let t = (thrust / self.max_thrust).clamp(0.0, 1.0);
        let k = self.model_factor;
        if k.abs() < 1e-9 {
            return t;
        }
        // k u² + (1 − k) u − t = 0, positive root.
        let b = 1.0 - k;
        ((-b + (b * b + 4.0 * k * t).sqrt()) / (2.0 * k)).clamp(0.0, 1.0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn throttle_inverts_thrust_and_clamps() {
        for k in [0.0, 0.3, 1.0] {
            let c = ThrustCurve {
                max_thrust: 24.0,
                model_factor: k,
            };
            for u in [0.0, 0.1, 0.5, 0.77, 1.0] {
                assert!((c.throttle(c.thrust(u)) - u).abs() < 1e-12);
            }
            assert_eq!(c.throttle(-3.0), 0.0);
            assert_eq!(c.throttle(100.0), 1.0);
        }
    }
}
