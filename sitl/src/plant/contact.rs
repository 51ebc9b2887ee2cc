//! A flat ground at z = 0 touching the landing-gear feet: a stiff spring and
//! damper along z and regularised Coulomb friction. The arm is assumed to
//! clear the ground whenever the feet do (the feet sit below the arm's reach).

use nalgebra::{Matrix3, Vector3};
use serde::Deserialize;

#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Ground {
    /// Feet in the body frame, m.
    pub feet: Vec<[f64; 3]>,
    /// Per foot, N/m and N·s/m.
    pub stiffness: f64,
    pub damping: f64,
    /// Friction coefficient.
    pub friction: f64,
}

impl Ground {
    /// Total force (world) and torque about the base centre (body frame) for
    /// base position `p`, attitude `r`, velocity `v` (world) and rates `w` (body).
    pub fn wrench(
        &self,
        p: &Vector3<f64>,
        r: &Matrix3<f64>,
        v: &Vector3<f64>,
        w: &Vector3<f64>,
    ) -> (Vector3<f64>, Vector3<f64>, usize) {
        let mut force = Vector3::zeros();
        let mut torque_world = Vector3::zeros();
        let mut touching = 0;
        let w_world = r * w;
        for foot in &self.feet {
            let arm = r * Vector3::from(*foot);
            let c = p + arm;
            if c.z >= 0.0 {
                continue;
            }
            touching += 1;
            let vc = v + w_world.cross(&arm);
            let normal = (-self.stiffness * c.z - self.damping * vc.z).max(0.0);
            let vt = Vector3::new(vc.x, vc.y, 0.0);
            // Regularised below 1 cm/s so that resting contact is smooth.
            let friction = -vt * (self.friction * normal / (vt.norm_squared() + 1e-4).sqrt());
            let f = Vector3::new(friction.x, friction.y, normal);
            force += f;
            torque_world += arm.cross(&f);
        }
        (force, r.transpose() * torque_world, touching)
    }
}
