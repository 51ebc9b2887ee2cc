//! The mixer, eq. (55): generalised forces to rotor forces and joint torques.
//!
//! B6 = B(3:8, 1:6) with B = H(q)·N is block diagonal: the rotor block maps
//! [F1..F4] to the generalised forces of (z, ψ, θ, φ), the joint block is the
//! identity. Its rotor block factors into the plus-frame allocation of N (21)
//! (thrust, roll, pitch, yaw torques in body axes) and the map from body
//! torques to Euler-angle generalised forces, Wᵀ with ω_b = W·[ψ̇, θ̇, φ̇].
//! Saturating each actuator and mapping back gives the forces actually
//! applied, which is what the observers must see. The rotor limits are met
//! by priority (roll and pitch, then thrust, then yaw: `desaturation.rs`)
//! or, as the paper's mixer does, by clipping each rotor.

use super::desaturation::{prioritised, Compromise, Desaturation};
use crate::config::Config;
use nalgebra::{Matrix3, Matrix4, Vector3, Vector4};

#[derive(Debug, Clone, PartialEq)]
pub struct MixerParams {
    /// Nominal rotor coefficients (Table I), N/(rad/s)² and N·m/(rad/s)².
    pub kf: [f64; 4],
    pub km: [f64; 4],
    /// Centre to rotor axis, m.
    pub arm_length: f64,
    /// Per-rotor thrust limit, N.
    pub max_rotor_thrust: f64,
    /// Joint torque limits, N·m.
    pub joint_torque: [f64; 2],
    pub desaturation: Desaturation,
}

impl MixerParams {
    pub fn from_config(c: &Config) -> Self {
        MixerParams {
            kf: c.vehicle.kf,
            km: c.vehicle.km,
            arm_length: c.vehicle.arm_length,
            max_rotor_thrust: c.vehicle.max_rotor_thrust,
            joint_torque: c.limits.joint_torque,
            desaturation: c.limits.desaturation,
        }
    }

    /// Rows [T, τx, τy, τz] of N (21) for rotor forces [F1..F4]: rotor 1 on
    /// +xb, 2 on −yb, 3 on −xb, 4 on +yb; drag torque γj·Fj, γj = KMj/KFj,
    /// rotors 1 and 3 turning one way, 2 and 4 the other.
    pub fn allocation(&self) -> Matrix4<f64> {
        let d = self.arm_length;
        let g: [f64; 4] = std::array::from_fn(|j| self.km[j] / self.kf[j]);
        Matrix4::new(
            1.0, 1.0, 1.0, 1.0, //
            0.0, -d, 0.0, d, //
            -d, 0.0, d, 0.0, //
            g[0], -g[1], g[2], -g[3],
        )
    }
}

/// W of ω_b = W·[ψ̇, θ̇, φ̇] (ZYX angles, body-frame rates).
#[inline]
pub fn euler_to_body_rates(theta: f64, phi: f64) -> Matrix3<f64> {
    let (st, ct) = theta.sin_cos();
    let (sp, cp) = phi.sin_cos();
    Matrix3::new(-st, 0.0, 1.0, ct * sp, cp, 0.0, ct * cp, -sp, 0.0)
}

/// What the actuators deliver after saturation, as generalised forces.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Applied {
    /// Rotor forces and joint torques, saturated.
    pub u: [f64; 6],
    /// Which of them differ from the demand (a limit was met).
    pub saturated: [bool; 6],
    /// What the desaturation gave up to meet the rotor limits.
    pub compromise: Compromise,
    /// Collective thrust ΣFj, N.
    pub thrust: f64,
    /// Body torques from the rotors, N·m (body FLU).
    pub body_torque: Vector3<f64>,
    /// Generalised forces in q order [x, y, z, ψ, θ, φ, θ1, θ2].
    pub tau: [f64; 8],
}

#[derive(Debug, Clone)]
pub struct Mixer {
    p: MixerParams,
    alloc: Matrix4<f64>,
    alloc_inv: Matrix4<f64>,
}

impl Mixer {
    pub fn new(p: MixerParams) -> Self {
        let alloc = p.allocation();
        let alloc_inv = alloc
            .try_inverse()
            .expect("the plus-frame allocation is invertible for d > 0");
        Mixer {
            p,
            alloc,
            alloc_inv,
        }
    }

    pub fn params(&self) -> &MixerParams {
        &self.p
    }

    /// u from the generalised forces of (z, ψ, θ, φ) and the joints, at the
    /// body attitude (ψ, θ, φ), saturated; returns what is applied.
    pub fn mix(
        &self,
        attitude: [f64; 3],
        tau_z: f64,
        tau_euler: Vector3<f64>,
        tau_joints: [f64; 2],
    ) -> Applied {
        let [_, theta, phi] = attitude;
        let w = euler_to_body_rates(theta, phi);
        // (55): the z row of B is Cθ·Cφ·ΣF, the Euler rows are Wᵀ·τ_b.
        let tilt = (theta.cos() * phi.cos()).max(0.1);
        let thrust = tau_z / tilt;
        let body_torque = w
            .transpose()
            .lu()
            .solve(&tau_euler)
            .unwrap_or_else(Vector3::zeros);
        let demand = Vector4::new(thrust, body_torque.x, body_torque.y, body_torque.z);
        let demand = demand.map(|v| if v.is_finite() { v } else { 0.0 });
        let f = self.alloc_inv * demand;
        let max = self.p.max_rotor_thrust;
        let (rotors, compromise) = match self.p.desaturation {
            Desaturation::Clip => (f.map(|v| v.clamp(0.0, max)), Compromise::NONE),
            Desaturation::Prioritised => prioritised(&self.alloc_inv, demand, max),
        };
        let finite = [thrust, body_torque.x, body_torque.y, body_torque.z]
            .iter()
            .all(|v| v.is_finite());
        let mut u = [0.0; 6];
        let mut saturated = [false; 6];
        for j in 0..4 {
            u[j] = rotors[j];
            saturated[j] = !finite || (u[j] - f[j]).abs() > 1e-9 * max;
        }
        for (k, t) in tau_joints.iter().enumerate() {
            let lim = self.p.joint_torque[k];
            let v = if t.is_finite() { *t } else { 0.0 };
            u[4 + k] = v.clamp(-lim, lim);
            saturated[4 + k] = u[4 + k] != *t;
        }
        Applied {
            compromise,
            ..self.applied(attitude, u, saturated)
        }
    }

    /// The generalised forces that actuator inputs `u` produce at `attitude`
    /// (nominal model).
    pub fn applied(&self, attitude: [f64; 3], u: [f64; 6], saturated: [bool; 6]) -> Applied {
        let [psi, theta, phi] = attitude;
        let out = self.alloc * Vector4::new(u[0], u[1], u[2], u[3]);
        let thrust = out[0];
        let body_torque = Vector3::new(out[1], out[2], out[3]);
        let b3 = crate::rotation::euler_zyx_to_matrix(psi, theta, phi).column(2) * thrust;
        let te = euler_to_body_rates(theta, phi).transpose() * body_torque;
        Applied {
            u,
            saturated,
            compromise: Compromise::NONE,
            thrust,
            body_torque,
            tau: [b3.x, b3.y, b3.z, te.x, te.y, te.z, u[4], u[5]],
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn mixer() -> Mixer {
        Mixer::new(MixerParams::from_config(&Config::embedded()))
    }

    #[test]
    fn mixing_then_applying_returns_the_demand_inside_the_limits() {
        let m = mixer();
        let att = [0.4, 0.05, -0.03];
        let (tz, te, tj) = (11.5, Vector3::new(0.01, -0.02, 0.015), [0.1, -0.05]);
        let a = m.mix(att, tz, te, tj);
        assert!(a.saturated.iter().all(|s| !s));
        assert!((a.tau[2] - tz).abs() < 1e-12);
        for k in 0..3 {
            assert!((a.tau[3 + k] - te[k]).abs() < 1e-12);
        }
        assert_eq!([a.tau[6], a.tau[7]], tj);
    }

    #[test]
    fn saturation_is_reported_and_applied_forces_reflect_it() {
        let m = mixer();
        let a = m.mix([0.0; 3], 40.0, Vector3::zeros(), [2.0, -2.0]);
        assert!(a.saturated.iter().all(|&s| s));
        // Prioritised: all the thrust the rotors give, at the cost of the
        // yaw torque their unequal drag ratios then leave.
        assert!(a.u[..4].iter().all(|&f| (f - 6.0).abs() < 1e-9), "{a:?}");
        assert!((a.thrust - 24.0).abs() < 1e-9, "{a:?}");
        assert!(a.body_torque.x.abs() < 1e-12 && a.body_torque.y.abs() < 1e-12);
        assert!((a.compromise.thrust_shift + 16.0).abs() < 1e-9);
        assert!((a.compromise.yaw_shift - a.body_torque.z).abs() < 1e-12);
        assert_eq!([a.u[4], a.u[5]], [0.7, -0.4]);
        let clip = Mixer::new(MixerParams {
            desaturation: Desaturation::Clip,
            ..m.params().clone()
        });
        let a = clip.mix([0.0; 3], 40.0, Vector3::zeros(), [2.0, -2.0]);
        assert!(a.u[..4].iter().all(|&f| f == 6.0));
        assert!((a.thrust - 24.0).abs() < 1e-12);
        // A demand for negative thrust gives zero, not a negative force.
        let a = m.mix([0.0; 3], -5.0, Vector3::zeros(), [0.0; 2]);
        assert!(a.u[..4].iter().all(|&f| f == 0.0));
        // Non-finite demands are zeroed and flagged, never passed on.
        let a = m.mix([0.0; 3], f64::NAN, Vector3::zeros(), [f64::INFINITY, 0.0]);
        assert!(a.u.iter().all(|v| v.is_finite()) && a.saturated[4]);
    }

    #[test]
    fn allocation_matches_the_layout() {
        let m = mixer();
        let d = m.params().arm_length;
        // Rotor 4 (+yb) alone rolls positive, rotor 1 (+xb) pitches negative.
        let a = m.applied([0.0; 3], [0.0, 0.0, 0.0, 1.0, 0.0, 0.0], [false; 6]);
        assert!((a.body_torque.x - d).abs() < 1e-15 && a.body_torque.y == 0.0);
        let a = m.applied([0.0; 3], [1.0, 0.0, 0.0, 0.0, 0.0, 0.0], [false; 6]);
        assert!((a.body_torque.y + d).abs() < 1e-15);
        assert!(a.body_torque.z > 0.0);
    }
}
