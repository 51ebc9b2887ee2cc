//! The controller's nominal static model: the generalised gravity force G(q)
//! of (20) for the configured masses. It gives the observers their starting
//! value at hover and the no-observer ablation its feed-forward.

use crate::config::Config;
use crate::kinematics::fk::{arm_point, JointTrig};
use crate::kinematics::{idx, ArmGeometry, ArmMass, Q8};
use crate::rotation::euler_zyx_to_matrix;

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NominalModel {
    pub geometry: ArmGeometry,
    pub arm_mass: ArmMass,
    pub body_mass: f64,
    pub gravity: f64,
}

impl NominalModel {
    pub fn from_config(c: &Config) -> Self {
        let t = crate::tracker::TrackerParams::from_config(c);
        NominalModel {
            geometry: t.geometry,
            arm_mass: t.arm_mass,
            body_mass: t.body_mass,
            gravity: t.gravity,
        }
    }

    pub fn total_mass(&self) -> f64 {
        self.body_mass + self.arm_mass.total()
    }

    /// Height of the arm's centre of mass above the body's, m.
    fn arm_height(&self, q: &Q8) -> f64 {
        let (a, b) = self.arm_mass.centroid(&self.geometry);
        let t = JointTrig::new(q[idx::TH1], q[idx::TH2]);
        let c = arm_point(self.geometry.l0, a, b, &t)[0];
        let rb = euler_zyx_to_matrix(q[idx::PSI], q[idx::THETA], q[idx::PHI]);
        (rb * c).z
    }

    /// G(q) = ∂V/∂q, V the potential energy: the generalised force that
    /// holds the vehicle and arm still against gravity.
    pub fn gravity_forces(&self, q: &Q8) -> [f64; 8] {
        let g = self.gravity;
        let ma = self.arm_mass.total();
        let mut out = [0.0; 8];
        out[idx::Z] = g * self.total_mass();
        // Central differences: this runs once per tick at most, and only in
        // the no-observer ablation or at start.
        let h = 1e-6;
        for i in [idx::PSI, idx::THETA, idx::PHI, idx::TH1, idx::TH2] {
            let (mut up, mut dn) = (*q, *q);
            up[i] += h;
            dn[i] -= h;
            out[i] = g * ma * (self.arm_height(&up) - self.arm_height(&dn)) / (2.0 * h);
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn gravity_torque_on_joint_one_vanishes_with_the_arm_hanging() {
        let m = NominalModel::from_config(&Config::embedded());
        let mut q = Q8::zeros();
        q[idx::TH1] = std::f64::consts::FRAC_PI_2;
        let g = m.gravity_forces(&q);
        assert!(g[idx::TH1].abs() < 1e-8 && g[idx::TH2].abs() < 1e-8);
        assert!((g[idx::Z] - 9.81 * (1.0 + 0.197)).abs() < 1e-9);
        // At θ1 = 60° the arm's weight pulls θ1 up towards hanging (90°): the
        // holding torque is negative, the weight times the horizontal lever.
        q[idx::TH1] = 60f64.to_radians();
        let g = m.gravity_forces(&q);
        let lever = (0.5 * 0.055 * 0.07 + 0.112 * (0.07 + 0.5 * 0.085)) * 60f64.to_radians().cos();
        assert!((g[idx::TH1] + 9.81 * lever).abs() < 1e-6, "{}", g[idx::TH1]);
    }
}
