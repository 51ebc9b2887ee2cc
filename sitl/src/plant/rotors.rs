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

/// Rotor thrusts as they are (behind the lag), N.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct RotorState {
    pub thrust: [f64; 4],
}

impl RotorState {
    /// Saturate the command and move the thrusts towards it over `dt`.
    pub fn advance(&mut self, p: &RotorParams, command: &[f64; 4], dt: f64) {
        for ((f, c), k) in self.thrust.iter_mut().zip(command).zip(&p.thrust_gain) {
            let c = if c.is_finite() {
                (c * k).clamp(0.0, p.max_thrust)
            } else {
                0.0
            };
            if p.time_constant <= 0.0 {
                *f = c;
            } else {
                *f += (c - *f) * -(-dt / p.time_constant).exp_m1();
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
