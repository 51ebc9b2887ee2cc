//! Disturbance observers, eq. (51), one coordinate each.
//!
//! Both estimate τdis = Q(s)[τ − Mn q̈] with Q = g/(s + g). The filter is
//! discretised exactly for a zero-order-held input (the input is constant
//! over a tick): y⁺ = y + α(u − y), α = 1 − e^(−gΔt). The estimate at tick k
//! uses τ applied over the tick before and the measurement at k.

use crate::config::TranslationDob;

/// α of the ZOH-exact discretisation of g/(s + g) at step `dt`.
#[inline]
pub fn lowpass_alpha(bandwidth: f64, dt: f64) -> f64 {
    -(-bandwidth * dt).exp_m1()
}

/// Acceleration-based DOb (translation): τ̂ = Q[τ − Mn·a], a measured.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AccelerationDob {
    mn: f64,
    bandwidth: f64,
    estimate: f64,
}

impl AccelerationDob {
    pub fn new(mn: f64, bandwidth: f64) -> Self {
        AccelerationDob {
            mn,
            bandwidth,
            estimate: 0.0,
        }
    }

    /// Start from a known disturbance (e.g. the weight at hover).
    pub fn reset(&mut self, estimate: f64) {
        self.estimate = estimate;
    }

    /// Fold in the generalised force applied over the last `dt` and the
    /// acceleration measured at its end; returns the new estimate.
    pub fn update(&mut self, tau_applied: f64, accel: f64, dt: f64) -> f64 {
        let a = lowpass_alpha(self.bandwidth, dt);
        self.estimate += a * (tau_applied - self.mn * accel - self.estimate);
        self.estimate
    }

    pub fn estimate(&self) -> f64 {
        self.estimate
    }

    /// Keep the estimate within what the disturbance can physically be.
    pub fn bound(&mut self, lo: f64, hi: f64) {
        self.estimate = self.estimate.clamp(lo, hi);
    }
}

/// Velocity-based DOb (rotations, joints): τ̂ = Q[τ + g·Mn·v] − g·Mn·v, which
/// equals Q[τ − Mn·v̇]. Discretised for a held τ and the tick's mean
/// acceleration (v_k − v_{k−1})/Δt, the velocity's increment is all it needs:
/// τ̂⁺ = τ̂ + α(τ − Mn·Δv/Δt − τ̂), exact where the continuous form's g·Mn·v
/// becomes α·Mn/Δt·Δv.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct VelocityDob {
    mn: f64,
    bandwidth: f64,
    /// Velocity at the previous update.
    last_velocity: f64,
    estimate: f64,
}

impl VelocityDob {
    pub fn new(mn: f64, bandwidth: f64) -> Self {
        VelocityDob {
            mn,
            bandwidth,
            last_velocity: 0.0,
            estimate: 0.0,
        }
    }

    /// Start from a known disturbance at velocity `v`.
    pub fn reset(&mut self, estimate: f64, v: f64) {
        self.last_velocity = v;
        self.estimate = estimate;
    }

    /// Fold in τ applied over the last `dt` and the velocity measured now.
    pub fn update(&mut self, tau_applied: f64, v: f64, dt: f64) -> f64 {
        let a = lowpass_alpha(self.bandwidth, dt);
        let accel = (v - self.last_velocity) / dt;
        self.last_velocity = v;
        self.estimate += a * (tau_applied - self.mn * accel - self.estimate);
        self.estimate
    }

    pub fn estimate(&self) -> f64 {
        self.estimate
    }

    /// Keep the estimate within what the disturbance can physically be.
    pub fn bound(&mut self, lo: f64, hi: f64) {
        self.estimate = self.estimate.clamp(lo, hi);
    }
}

/// One translational coordinate's observer, on the measured acceleration
/// (the paper's) or on the velocity (`TranslationDob`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum TranslationObserver {
    Acceleration(AccelerationDob),
    Velocity(VelocityDob),
}

impl TranslationObserver {
    pub fn new(kind: TranslationDob, mn: f64, bandwidth: f64) -> Self {
        match kind {
            TranslationDob::Acceleration => Self::Acceleration(AccelerationDob::new(mn, bandwidth)),
            TranslationDob::Velocity => Self::Velocity(VelocityDob::new(mn, bandwidth)),
        }
    }

    /// Start from a known disturbance at velocity `v`.
    pub fn reset(&mut self, estimate: f64, v: f64) {
        match self {
            Self::Acceleration(d) => d.reset(estimate),
            Self::Velocity(d) => d.reset(estimate, v),
        }
    }

    /// The force applied over the last `dt`, and the acceleration and
    /// velocity measured at its end.
    pub fn update(&mut self, tau_applied: f64, accel: f64, v: f64, dt: f64) -> f64 {
        match self {
            Self::Acceleration(d) => d.update(tau_applied, accel, dt),
            Self::Velocity(d) => d.update(tau_applied, v, dt),
        }
    }

    pub fn estimate(&self) -> f64 {
        match self {
            Self::Acceleration(d) => d.estimate(),
            Self::Velocity(d) => d.estimate(),
        }
    }

    pub fn bound(&mut self, lo: f64, hi: f64) {
        match self {
            Self::Acceleration(d) => d.bound(lo, hi),
            Self::Velocity(d) => d.bound(lo, hi),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// One axis, M v̇ = τ − d, τ = Mn·a_des + τ̂: the observer must recover a
    /// constant d and then cancel it.
    fn run_velocity_axis(m: f64, mn: f64, g: f64, dt: f64, seconds: f64) -> (f64, f64) {
        let d = 0.3;
        let mut dob = VelocityDob::new(mn, g);
        let (mut x, mut v) = (0.0, 0.0);
        let mut tau = 0.0;
        let mut worst: f64 = 0.0;
        let n = (seconds / dt) as usize;
        for _ in 0..n {
            let est = dob.update(tau, v, dt);
            let a_des = -4.0 * x - 4.0 * v;
            tau = mn * a_des + est;
            // exact integration of the held input over dt
            let acc = (tau - d) / m;
            x += v * dt + 0.5 * acc * dt * dt;
            v += acc * dt;
            worst = worst.max(x.abs());
        }
        (dob.estimate(), worst)
    }

    #[test]
    fn velocity_dob_recovers_a_constant_disturbance() {
        let (est, worst) = run_velocity_axis(0.02, 0.02, 50.0, 1e-3, 5.0);
        assert!((est - 0.3).abs() < 1e-6, "estimate {est}");
        assert!(worst < 0.5, "excursion {worst}");
    }

    #[test]
    fn velocity_dob_with_oversized_nominal_inertia_needs_a_fast_loop() {
        // Table II's pitch: Mn = 0.5 against ≈ 0.0125 kg m², g = 100 rad/s,
        // so the inner pole sits near g·Mn/M = 4000 rad/s.
        let (_, worst_1k) = run_velocity_axis(0.0125, 0.5, 100.0, 1e-3, 0.5);
        let (est_10k, worst_10k) = run_velocity_axis(0.0125, 0.5, 100.0, 1e-4, 5.0);
        assert!(!worst_1k.is_finite() || worst_1k > 1e3, "1 kHz: {worst_1k}");
        assert!((est_10k - 0.3).abs() < 1e-4 && worst_10k < 0.5);
    }

    #[test]
    fn acceleration_dob_tracks_a_step() {
        let mut dob = AccelerationDob::new(2.0, 10.0);
        // τ = 5 N applied, body at rest (a = 0): the disturbance is 5 N.
        let mut est = 0.0;
        for _ in 0..1000 {
            est = dob.update(5.0, 0.0, 1e-3);
        }
        assert!((est - 5.0).abs() < 5.0 * (-10.0f64).exp() * 1.01);
        // One time constant (0.1 s) after a reset gets 63 % of the way.
        dob.reset(0.0);
        for _ in 0..100 {
            est = dob.update(1.0, 0.0, 1e-3);
        }
        assert!((est - (1.0 - (-1.0f64).exp())).abs() < 1e-12, "{est}");
    }

    #[test]
    fn a_translation_observer_on_the_velocity_sees_what_the_imu_cannot() {
        // The estimate the loops fly on moves at 0.5 m/s² with the vehicle
        // still (an estimator's correction): the IMU reads 0, the velocity
        // rises. Only the velocity form attributes a force to it.
        let (mn, dt) = (1.2, 0.004);
        let mut acc = TranslationObserver::new(TranslationDob::Acceleration, mn, 10.0);
        let mut vel = TranslationObserver::new(TranslationDob::Velocity, mn, 10.0);
        acc.reset(0.0, 0.0);
        vel.reset(0.0, 0.0);
        for k in 1..=500 {
            let v = 0.5 * k as f64 * dt;
            acc.update(0.0, 0.0, v, dt);
            vel.update(0.0, 0.0, v, dt);
        }
        assert_eq!(acc.estimate(), 0.0);
        assert!(
            (vel.estimate() + mn * 0.5).abs() < 1e-6,
            "{}",
            vel.estimate()
        );
        vel.bound(-0.1, 0.1);
        assert_eq!(vel.estimate(), -0.1);
    }

    #[test]
    fn reset_gives_the_estimate_back_at_steady_state() {
        let mut dob = VelocityDob::new(0.5, 100.0);
        dob.reset(1.25, 0.3);
        // Steady: the same τ and v keep the estimate where it is.
        let est = dob.update(1.25, 0.3, 1e-3);
        assert!((est - 1.25).abs() < 1e-12);
    }
}
