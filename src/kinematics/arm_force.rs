//! The force the arm exerts on the body, Fm,q in (12)–(14) and (23)–(24).
//!
//! Newton's law for the arm as a whole (the link-by-link Newton–Euler force
//! recursion summed from the tip to the base): the body must supply the
//! momentum rate of every arm mass and hold up its weight, so the arm pulls on
//! the body with Fm,q = −Σ mi (a_ci − g_vec), g_vec = [0, 0, −g], world frame.
//! Every arm point is affine in (a, b), its distances along the two links, so
//! the sum equals the total mass times the acceleration of one mass-weighted
//! point: one point evaluation instead of four.

use super::fk::{arm_point, arm_point_rates, BodyMotion, JointTrig};
use super::{idx, ArmGeometry, Q8};
use nalgebra::Vector3;

/// The arm's masses and where they sit (see docs/kinematics.md).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ArmMass {
    /// Joint-1 bracket, lumped at joint 1.
    pub m0: f64,
    /// Link 1, centre of mass at `f1`·L1 from joint 1.
    pub m1: f64,
    /// Link 2, centre of mass at `f2`·L2 from joint 2.
    pub m2: f64,
    pub f1: f64,
    pub f2: f64,
    /// Payload held at the end-effector (0 when empty).
    pub payload: f64,
}

impl ArmMass {
    pub fn total(&self) -> f64 {
        self.m0 + self.m1 + self.m2 + self.payload
    }

    /// (a, b) of the arm's centre of mass.
    pub(crate) fn centroid(&self, g: &ArmGeometry) -> (f64, f64) {
        let m = self.total();
        if m <= 0.0 {
            return (0.0, 0.0);
        }
        let a = (self.m1 * self.f1 * g.l1 + (self.m2 + self.payload) * g.l1) / m;
        let b = (self.m2 * self.f2 * g.l2 + self.payload * g.l2) / m;
        (a, b)
    }
}

/// Fm,q (world frame, N) for the motion (q, q̇, q̈) and gravity `g` (m/s²).
pub fn arm_force_on_body(
    geom: &ArmGeometry,
    mass: &ArmMass,
    q: &Q8,
    qd: &Q8,
    qdd: &Q8,
    g: f64,
) -> Vector3<f64> {
    let m = mass.total();
    let (a, b) = mass.centroid(geom);
    let t = JointTrig::new(q[idx::TH1], q[idx::TH2]);
    let d = arm_point(geom.l0, a, b, &t);
    let (cd, cdd) = arm_point_rates(&d, qd[idx::TH1], qd[idx::TH2], qdd[idx::TH1], qdd[idx::TH2]);
    let (_, acc) = BodyMotion::new(q, qd, qdd).point(&d[0], &cd, &cdd);
    -(acc + Vector3::new(0.0, 0.0, g)) * m
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kinematics::fk::arm_point;
    use approx::assert_relative_eq;
    use std::f64::consts::FRAC_PI_2;

    const G: ArmGeometry = ArmGeometry::PELICAN;
    const M: ArmMass = ArmMass {
        m0: 0.030,
        m1: 0.055,
        m2: 0.112,
        f1: 0.5,
        f2: 0.5,
        payload: 0.2,
    };

    #[test]
    fn at_rest_it_is_the_arms_weight_pointing_down() {
        let q = Q8::from([0.0, 0.0, 1.0, 0.4, 0.1, -0.2, FRAC_PI_2, 0.3]);
        let f = arm_force_on_body(&G, &M, &q, &Q8::zeros(), &Q8::zeros(), 9.81);
        assert_relative_eq!(f, Vector3::new(0.0, 0.0, -0.397 * 9.81), epsilon = 1e-12);
    }

    /// The lumped centroid equals the sum over the four masses, each moved by
    /// finite differences of its own world position.
    #[test]
    fn matches_the_sum_over_masses_by_finite_differences() {
        let q0 = Q8::from([0.2, -0.1, 1.0, 0.5, 0.15, -0.1, 1.2, -0.4]);
        let qd = Q8::from([0.4, -0.3, 0.2, 0.6, -0.5, 0.4, 1.5, -1.0]);
        let qdd = Q8::from([0.8, 0.2, -0.5, -0.4, 0.7, 0.3, -1.2, 1.6]);
        let f = arm_force_on_body(&G, &M, &q0, &qd, &qdd, 9.81);
        let pos = |t: f64, a: f64, b: f64| {
            let q = q0 + qd * t + qdd * (0.5 * t * t);
            let rb = crate::rotation::euler_zyx_to_matrix(q[3], q[4], q[5]);
            Vector3::new(q[0], q[1], q[2])
                + rb * arm_point(G.l0, a, b, &JointTrig::new(q[6], q[7]))[0]
        };
        let h = 1e-4;
        let mut expected = Vector3::zeros();
        for (m, a, b) in [
            (M.m0, 0.0, 0.0),
            (M.m1, 0.5 * G.l1, 0.0),
            (M.m2, G.l1, 0.5 * G.l2),
            (M.payload, G.l1, G.l2),
        ] {
            let acc = (pos(h, a, b) - 2.0 * pos(0.0, a, b) + pos(-h, a, b)) / (h * h);
            expected -= m * (acc + Vector3::new(0.0, 0.0, 9.81));
        }
        assert_relative_eq!(f, expected, epsilon = 1e-6);
    }
}
