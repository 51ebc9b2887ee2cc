//! The FCU's estimate error beyond white sensor noise. PX4's EKF on SIH,
//! measured against SIH's ground truth (its HIL_STATE_QUATERNION stream),
//! wanders by ±5 cm horizontally and ±0.2 m vertically at a standstill and
//! by up to 0.6 m / 1.3 m over take-offs and landings (SIH's GPS is white
//! noise of 0.2 m / 0.5 m at 8 Hz, and the EKF's height follows it); and its
//! velocity disagrees with its own position (vz +0.2 m/s for seconds while
//! z rose 0.015 m/s). Modelled as seeded first-order Gauss–Markov
//! processes: a position error, and a velocity bias independent of it.

use crate::sim::noise::Rng;
use nalgebra::Vector3;
use serde::Deserialize;

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DriftSpec {
    /// Stationary deviation of the position error, world x, y, z (m).
    pub position_std_m: [f64; 3],
    /// Stationary deviation of the velocity bias, each axis (m/s).
    pub velocity_bias_std: f64,
    /// Correlation time of both processes (s).
    pub time_constant_s: f64,
}

#[derive(Debug, Clone)]
pub struct Drift {
    spec: DriftSpec,
    p: Vector3<f64>,
    v: Vector3<f64>,
    rng: Rng,
}

impl Drift {
    pub fn new(spec: DriftSpec, seed: u64) -> Self {
        Drift {
            spec,
            p: Vector3::zeros(),
            v: Vector3::zeros(),
            // Its own stream: the white noise's draws stay as they were.
            rng: Rng::new(seed ^ 0x5eed_e57a_0000_d71f),
        }
    }

    /// Advance by `dt`; the position error and the velocity bias now.
    pub fn step(&mut self, dt: f64) -> (Vector3<f64>, Vector3<f64>) {
        let tau = self.spec.time_constant_s.max(1e-3);
        let a = (-dt / tau).exp();
        let k = (1.0 - a * a).sqrt();
        for i in 0..3 {
            self.p[i] = a * self.p[i] + k * self.spec.position_std_m[i] * self.rng.normal();
            self.v[i] = a * self.v[i] + k * self.spec.velocity_bias_std * self.rng.normal();
        }
        (self.p, self.v)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spec() -> DriftSpec {
        DriftSpec {
            position_std_m: [0.05, 0.05, 0.2],
            velocity_bias_std: 0.1,
            time_constant_s: 5.0,
        }
    }

    #[test]
    fn it_wanders_with_the_configured_deviation_and_slowly() {
        let mut d = Drift::new(spec(), 7);
        let dt = 0.01;
        let n = 200_000; // 2000 s: 400 correlation times
        let (mut sz, mut sv, mut step) = (0.0, 0.0, 0.0);
        let mut last = 0.0;
        for _ in 0..n {
            let (p, v) = d.step(dt);
            sz += p.z * p.z;
            sv += v.x * v.x;
            step += (p.z - last) * (p.z - last);
            last = p.z;
        }
        let (sz, sv) = ((sz / n as f64).sqrt(), (sv / n as f64).sqrt());
        assert!((sz / 0.2 - 1.0).abs() < 0.2, "{sz}");
        assert!((sv / 0.1 - 1.0).abs() < 0.2, "{sv}");
        // Correlated, not white: a tick moves it by a small part of its
        // deviation (white noise would move it by √2 of it).
        let step = (step / n as f64).sqrt();
        assert!(step < 0.1 * 0.2, "{step}");
    }

    #[test]
    fn the_same_seed_gives_the_same_drift() {
        let (mut a, mut b) = (Drift::new(spec(), 3), Drift::new(spec(), 3));
        for _ in 0..100 {
            assert_eq!(a.step(0.01), b.step(0.01));
        }
        assert_ne!(
            Drift::new(spec(), 4).step(0.01),
            Drift::new(spec(), 3).step(0.01)
        );
    }
}
