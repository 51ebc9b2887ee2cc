//! Rotors: thrust Fj = KFj Ωj² and drag moment Mj = KMj Ωj² (18), the plus
//! layout of N (21), the gyroscopic torque, a first-order motor lag and the
//! thrust limit.
//!
//! The gyroscopic sign follows the physics, not (15)–(16) as printed. N's yaw
//! row gives the body +γ1F1, so the motor on rotor 1 pushes its rotor about
//! −z: rotors 1 and 3 spin about −z, 2 and 4 about +z. The rotors' momentum is
//! then −Ir·Ω·e3 with Ω = Ω1 − Ω2 + Ω3 − Ω4, and the torque on the body is
//! −ω × (−Ir Ω e3) = Ir·Ω·(q, −p, 0). The paper's (−q, p, 0) would need the
//! opposite spins and so the opposite yaw row; docs/control.md.

use nalgebra::Vector3;

#[derive(Debug, Clone, PartialEq)]
pub struct RotorParams {
    pub kf: [f64; 4],
    pub km: [f64; 4],
    /// Centre to rotor axis, m.
    pub arm_length: f64,
    /// Rotor inertia Ir, kg·m².
    pub inertia: f64,
    /// Per-rotor thrust limit, N.
    pub max_thrust: f64,
    /// Motor time constant, s (0: thrust follows the command at once).
    pub time_constant: f64,
    /// True thrust per commanded newton, per rotor: a command is a rotor
    /// speed worked out with the nominal KFj, so a true KFj off by some
    /// factor gives that factor more or less thrust (1 = exact).
    pub thrust_gain: [f64; 4],
}

/// Rotor thrusts behind the lag, N.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct RotorState {
    /// What acts over the step being taken: the lag's mean over it (the
    /// integrator holds it through the step's stages, so the end value
    /// would lead the motor by half a step).
    pub thrust: [f64; 4],
    /// The lag's state at the end of the last step.
    end: [f64; 4],
}

impl RotorState {
    /// Thrusts already settled at `f` (past the lag).
    pub fn settled(f: [f64; 4]) -> Self {
        RotorState { thrust: f, end: f }
    }

    /// Saturate the command and move the thrusts towards it over `dt`.
    pub fn advance(&mut self, p: &RotorParams, command: &[f64; 4], dt: f64) {
        let lanes = self.thrust.iter_mut().zip(&mut self.end);
        for ((acting, end), (c, k)) in lanes.zip(command.iter().zip(&p.thrust_gain)) {
            let c = if c.is_finite() {
                (c * k).clamp(0.0, p.max_thrust)
            } else {
                0.0
            };
            if p.time_constant <= 0.0 || dt <= 0.0 {
                (*acting, *end) = (c, c);
            } else {
                // f(s) = c + (f0 − c)·e^(−s/τ) over the step.
                let r = dt / p.time_constant;
                let decay = -(-r).exp_m1();
                *acting = c + (*end - c) * decay / r;
                *end += (c - *end) * decay;
            }
        }
    }

    /// Ω = Ω1 − Ω2 + Ω3 − Ω4 (19), rad/s.
    pub fn net_spin(&self, p: &RotorParams) -> f64 {
        let om: [f64; 4] = std::array::from_fn(|j| (self.thrust[j].max(0.0) / p.kf[j]).sqrt());
        om[0] - om[1] + om[2] - om[3]
    }

    /// Collective thrust (N, along body z) and body torque (N·m, body FLU)
    /// for body rates `w`, with the actuator effectiveness `loss` (1 = intact).
    pub fn wrench(&self, p: &RotorParams, w: &Vector3<f64>, loss: f64) -> (f64, Vector3<f64>) {
        let f = self.thrust.map(|x| x * loss);
        let d = p.arm_length;
        let gamma: [f64; 4] = std::array::from_fn(|j| p.km[j] / p.kf[j]);
        let thrust = f.iter().sum();
        let omega = self.net_spin(p);
        let torque = Vector3::new(
            d * (f[3] - f[1]) + p.inertia * w.y * omega,
            d * (f[2] - f[0]) - p.inertia * w.x * omega,
            gamma[0] * f[0] - gamma[1] * f[1] + gamma[2] * f[2] - gamma[3] * f[3],
        );
        (thrust, torque)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn params(tau: f64) -> RotorParams {
        RotorParams {
            kf: [1e-5; 4],
            km: [1e-7; 4],
            arm_length: 0.2,
            inertia: 1e-5,
            max_thrust: 6.0,
            time_constant: tau,
            thrust_gain: [1.0; 4],
        }
    }

    /// Over each step the thrust that acts is the lag's mean, so the
    /// impulse of any number of steps is the exact one, whatever the step:
    /// ∫ f = c·T − (c − f0)·τ·(1 − e^(−T/τ)) from f0 = 0.
    #[test]
    fn the_lag_delivers_the_exact_impulse_at_any_step() {
        let (tau, c, total): (f64, f64, f64) = (0.02, 4.0, 0.05);
        let exact = c * total - c * tau * (1.0 - (-total / tau).exp());
        for n in [1usize, 5, 50] {
            let h = total / n as f64;
            let mut r = RotorState::default();
            let mut impulse = 0.0;
            for _ in 0..n {
                r.advance(&params(tau), &[c; 4], h);
                impulse += r.thrust[0] * h;
            }
            assert!(
                (impulse - exact).abs() < 1e-12,
                "{n} steps: {impulse} vs {exact}"
            );
            let end = c * (1.0 - (-total / tau).exp());
            assert!((r.end[0] - end).abs() < 1e-12);
        }
        // Without a lag the command acts at once; a bad one gives nothing.
        let mut r = RotorState::settled([1.0; 4]);
        r.advance(&params(0.0), &[2.0, 9.0, f64::NAN, -1.0], 1e-3);
        assert_eq!(r.thrust, [2.0, 6.0, 0.0, 0.0]);
    }
}
