//! Forward kinematics (2)–(3), the velocity kinematics (7)–(9) and their
//! time derivative.
//!
//! Arm convention (reconstructed; it makes every IK equation (26)–(47) hold):
//! Rbe = Rx(θ1)·Rz(θ2 − π/2) and, in body coordinates, a point at distance a
//! along link 1 and b along link 2 is c(a, b) = [0, 0, −L0] + a·u1 + b·u2 with
//! u1 = [0, −C1, −S1] and u2 = [S2, −C1·C2, −S1·C2]. The end-effector is
//! c(L1, L2); the axis of joint 2 (and the end-effector z axis) is [0, −S1, C1].

use super::{idx, ArmGeometry, Q8};
use crate::rotation::{euler_zyx_to_matrix, skew};
use nalgebra::{Matrix3, SMatrix, Vector3, Vector6};

/// A position and orientation in the world frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pose {
    pub p: Vector3<f64>,
    pub r: Matrix3<f64>,
}

/// sin/cos of the joint angles.
#[derive(Debug, Clone, Copy)]
pub(crate) struct JointTrig {
    pub s1: f64,
    pub c1: f64,
    pub s2: f64,
    pub c2: f64,
}

impl JointTrig {
    #[inline]
    pub fn new(th1: f64, th2: f64) -> Self {
        let (s1, c1) = th1.sin_cos();
        let (s2, c2) = th2.sin_cos();
        JointTrig { s1, c1, s2, c2 }
    }
}

/// Rbe = Rx(θ1) Rz(θ2 − π/2), written out.
#[inline]
pub(crate) fn arm_rotation(t: &JointTrig) -> Matrix3<f64> {
    // Rz(θ2 − π/2) has columns [S2, −C2, 0], [C2, S2, 0], [0, 0, 1].
    Matrix3::new(
        t.s2,
        t.c2,
        0.0,
        -t.c1 * t.c2,
        t.c1 * t.s2,
        -t.s1,
        -t.s1 * t.c2,
        t.s1 * t.s2,
        t.c1,
    )
}

/// A point fixed on the arm: `a` metres along link 1, `b` along link 2.
/// Returns its body-frame position and first and second partial derivatives
/// with respect to (θ1, θ2): (c, ∂1, ∂2, ∂11, ∂12, ∂22).
#[inline]
pub(crate) fn arm_point(l0: f64, a: f64, b: f64, t: &JointTrig) -> [Vector3<f64>; 6] {
    let JointTrig { s1, c1, s2, c2 } = *t;
    [
        Vector3::new(b * s2, -a * c1 - b * c1 * c2, -l0 - a * s1 - b * s1 * c2),
        Vector3::new(0.0, a * s1 + b * s1 * c2, -a * c1 - b * c1 * c2),
        Vector3::new(b * c2, b * c1 * s2, b * s1 * s2),
        Vector3::new(0.0, a * c1 + b * c1 * c2, a * s1 + b * s1 * c2),
        Vector3::new(0.0, -b * s1 * s2, b * c1 * s2),
        Vector3::new(-b * s2, b * c1 * c2, b * s1 * c2),
    ]
}

/// Forward kinematics: end-effector pose from q, eqs. (2)–(3).
#[inline]
pub fn fk(g: &ArmGeometry, q: &Q8) -> Pose {
    let rb = euler_zyx_to_matrix(q[idx::PSI], q[idx::THETA], q[idx::PHI]);
    let t = JointTrig::new(q[idx::TH1], q[idx::TH2]);
    let c = arm_point(g.l0, g.l1, g.l2, &t)[0];
    Pose {
        p: Vector3::new(q[0], q[1], q[2]) + rb * c,
        r: rb * arm_rotation(&t),
    }
}

/// Tb of eq. (9): ωb = Tb(Φ) [ψ̇, θ̇, φ̇]ᵀ (world frame).
#[inline]
pub fn euler_rate_matrix(psi: f64, theta: f64) -> Matrix3<f64> {
    let (sps, cps) = psi.sin_cos();
    let (sth, cth) = theta.sin_cos();
    Matrix3::new(0.0, -sps, cps * cth, 0.0, cps, sps * cth, 1.0, 0.0, -sth)
}

/// Ṫb for Euler rates [ψ̇, θ̇, φ̇].
#[inline]
fn euler_rate_matrix_dot(psi: f64, theta: f64, psid: f64, thetad: f64) -> Matrix3<f64> {
    let (sps, cps) = psi.sin_cos();
    let (sth, cth) = theta.sin_cos();
    Matrix3::new(
        0.0,
        -cps * psid,
        -sps * cth * psid - cps * sth * thetad,
        0.0,
        -sps * psid,
        cps * cth * psid - sps * sth * thetad,
        0.0,
        0.0,
        -cth * thetad,
    )
}

/// The body's rotation and its world-frame motion.
#[derive(Debug, Clone, Copy)]
pub(crate) struct BodyMotion {
    pub rb: Matrix3<f64>,
    pub pd: Vector3<f64>,
    pub pdd: Vector3<f64>,
    pub omega: Vector3<f64>,
    pub alpha: Vector3<f64>,
}

impl BodyMotion {
    #[inline]
    pub fn new(q: &Q8, qd: &Q8, qdd: &Q8) -> Self {
        let (psi, th) = (q[idx::PSI], q[idx::THETA]);
        let rb = euler_zyx_to_matrix(psi, th, q[idx::PHI]);
        let tb = euler_rate_matrix(psi, th);
        let ed = Vector3::new(qd[idx::PSI], qd[idx::THETA], qd[idx::PHI]);
        let edd = Vector3::new(qdd[idx::PSI], qdd[idx::THETA], qdd[idx::PHI]);
        let tbd = euler_rate_matrix_dot(psi, th, ed.x, ed.y);
        BodyMotion {
            rb,
            pd: Vector3::new(qd[0], qd[1], qd[2]),
            pdd: Vector3::new(qdd[0], qdd[1], qdd[2]),
            omega: tb * ed,
            alpha: tb * edd + tbd * ed,
        }
    }

    /// World velocity and acceleration of an arm point given its body-frame
    /// position and joint-induced body-frame velocity and acceleration.
    #[inline]
    pub fn point(
        &self,
        c: &Vector3<f64>,
        cd: &Vector3<f64>,
        cdd: &Vector3<f64>,
    ) -> (Vector3<f64>, Vector3<f64>) {
        let r = self.rb * c;
        let rd = self.rb * cd;
        let w = &self.omega;
        let v = self.pd + w.cross(&r) + rd;
        let a = self.pdd
            + self.alpha.cross(&r)
            + w.cross(&w.cross(&r))
            + 2.0 * w.cross(&rd)
            + self.rb * cdd;
        (v, a)
    }
}

/// Body-frame velocity and acceleration of an arm point from its partials.
#[inline]
pub(crate) fn arm_point_rates(
    d: &[Vector3<f64>; 6],
    t1d: f64,
    t2d: f64,
    t1dd: f64,
    t2dd: f64,
) -> (Vector3<f64>, Vector3<f64>) {
    let cd = d[1] * t1d + d[2] * t2d;
    let cdd = d[1] * t1dd
        + d[2] * t2dd
        + d[3] * (t1d * t1d)
        + d[4] * (2.0 * t1d * t2d)
        + d[5] * (t2d * t2d);
    (cd, cdd)
}

/// End-effector twist ve = [ṗe; ωe] and its derivative [p̈e; ω̇e], world frame.
pub fn ee_motion(g: &ArmGeometry, q: &Q8, qd: &Q8, qdd: &Q8) -> (Vector6<f64>, Vector6<f64>) {
    let body = BodyMotion::new(q, qd, qdd);
    let t = JointTrig::new(q[idx::TH1], q[idx::TH2]);
    let d = arm_point(g.l0, g.l1, g.l2, &t);
    let (t1d, t2d) = (qd[idx::TH1], qd[idx::TH2]);
    let (cd, cdd) = arm_point_rates(&d, t1d, t2d, qdd[idx::TH1], qdd[idx::TH2]);
    let (v, a) = body.point(&d[0], &cd, &cdd);

    // Relative angular velocity of the end-effector in the body frame:
    // θ̇1·x + θ̇2·a2 with a2 = [0, −S1, C1] the joint-2 axis.
    let a2 = Vector3::new(0.0, -t.s1, t.c1);
    let a2d = Vector3::new(0.0, -t.c1, -t.s1) * t1d;
    let w_rel = body.rb * (Vector3::x() * t1d + a2 * t2d);
    let wd_rel = body.rb * (Vector3::x() * qdd[idx::TH1] + a2 * qdd[idx::TH2] + a2d * t2d);
    let we = body.omega + w_rel;
    let ae = body.alpha + body.omega.cross(&w_rel) + wd_rel;
    (
        Vector6::new(v.x, v.y, v.z, we.x, we.y, we.z),
        Vector6::new(a.x, a.y, a.z, ae.x, ae.y, ae.z),
    )
}

/// The 6×8 Jacobian of eq. (8): ve = J(q) q̇.
pub fn jacobian(g: &ArmGeometry, q: &Q8) -> SMatrix<f64, 6, 8> {
    let (psi, th) = (q[idx::PSI], q[idx::THETA]);
    let rb = euler_zyx_to_matrix(psi, th, q[idx::PHI]);
    let tb = euler_rate_matrix(psi, th);
    let t = JointTrig::new(q[idx::TH1], q[idx::TH2]);
    let d = arm_point(g.l0, g.l1, g.l2, &t);
    let r = rb * d[0];
    let lin_euler = -skew(&r) * tb;
    let mut j = SMatrix::<f64, 6, 8>::zeros();
    for i in 0..3 {
        j[(i, i)] = 1.0;
    }
    j.fixed_view_mut::<3, 3>(0, 3).copy_from(&lin_euler);
    j.fixed_view_mut::<3, 3>(3, 3).copy_from(&tb);
    let a1 = rb.column(0).into_owned();
    let a2 = rb * Vector3::new(0.0, -t.s1, t.c1);
    j.fixed_view_mut::<3, 1>(0, 6).copy_from(&(rb * d[1]));
    j.fixed_view_mut::<3, 1>(0, 7).copy_from(&(rb * d[2]));
    j.fixed_view_mut::<3, 1>(3, 6).copy_from(&a1);
    j.fixed_view_mut::<3, 1>(3, 7).copy_from(&a2);
    j
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rotation::{rot_x, rot_z, so3_log};
    use approx::assert_relative_eq;
    use std::f64::consts::FRAC_PI_2;

    const G: ArmGeometry = ArmGeometry::PELICAN;

    fn q(v: [f64; 8]) -> Q8 {
        Q8::from(v)
    }

    #[test]
    fn home_configuration_hangs_straight_down() {
        let p = fk(&G, &q([0.0, 0.0, 1.0, 0.0, 0.0, 0.0, FRAC_PI_2, 0.0]));
        assert_relative_eq!(p.p, Vector3::new(0.0, 0.0, 1.0 - 0.185), epsilon = 1e-15);
        // Joint-2 axis (end-effector z) parallel to body y.
        assert_relative_eq!(
            p.r.column(2).into_owned(),
            Vector3::new(0.0, -1.0, 0.0),
            epsilon = 1e-15
        );
    }

    #[test]
    fn arm_rotation_is_rx_rz() {
        let (t1, t2) = (0.7, -0.4);
        let r = arm_rotation(&JointTrig::new(t1, t2));
        assert_relative_eq!(r, rot_x(t1) * rot_z(t2 - FRAC_PI_2), epsilon = 1e-15);
        // Link 2 runs along the end-effector x axis.
        let d = arm_point(0.0, 0.0, 1.0, &JointTrig::new(t1, t2));
        assert_relative_eq!(d[0], r.column(0).into_owned(), epsilon = 1e-15);
    }

    #[test]
    fn arm_point_partials_match_finite_differences() {
        let (t1, t2, a, b) = (0.9, 0.3, 0.07, 0.05);
        let h = 1e-6;
        let c = |x: f64, y: f64| arm_point(0.03, a, b, &JointTrig::new(x, y));
        let d = c(t1, t2);
        assert_relative_eq!(
            d[1],
            (c(t1 + h, t2)[0] - c(t1 - h, t2)[0]) / (2.0 * h),
            epsilon = 1e-9
        );
        assert_relative_eq!(
            d[2],
            (c(t1, t2 + h)[0] - c(t1, t2 - h)[0]) / (2.0 * h),
            epsilon = 1e-9
        );
        assert_relative_eq!(
            d[3],
            (c(t1 + h, t2)[1] - c(t1 - h, t2)[1]) / (2.0 * h),
            epsilon = 1e-8
        );
        assert_relative_eq!(
            d[4],
            (c(t1, t2 + h)[1] - c(t1, t2 - h)[1]) / (2.0 * h),
            epsilon = 1e-8
        );
        assert_relative_eq!(
            d[5],
            (c(t1, t2 + h)[2] - c(t1, t2 - h)[2]) / (2.0 * h),
            epsilon = 1e-8
        );
    }

    /// q(t) = q0 + qd t + qdd t²/2 around t = 0; central differences of FK.
    fn fd_twist(q0: &Q8, qd: &Q8, qdd: &Q8, h: f64) -> (Vector6<f64>, Vector6<f64>) {
        let at = |t: f64| fk(&G, &(q0 + qd * t + qdd * (0.5 * t * t)));
        let (pm, p0, pp) = (at(-h), at(0.0), at(h));
        let v = (pp.p - pm.p) / (2.0 * h);
        let a = (pp.p - 2.0 * p0.p + pm.p) / (h * h);
        // ω from R(t+h) R(t−h)ᵀ ≈ exp(2h ω); ω̇ from the change of ω.
        let w_at = |t: f64| so3_log(&(at(t + h).r * at(t - h).r.transpose())) / (2.0 * h);
        let w = w_at(0.0);
        let wd = (w_at(h) - w_at(-h)) / (2.0 * h);
        (
            Vector6::new(v.x, v.y, v.z, w.x, w.y, w.z),
            Vector6::new(a.x, a.y, a.z, wd.x, wd.y, wd.z),
        )
    }

    #[test]
    fn jacobian_and_accelerations_match_finite_differences_of_fk() {
        let cases = [
            [0.5, -0.3, 1.2, 0.8, 0.05, -0.04, 1.1, -0.6],
            [-1.0, 2.0, 0.5, -2.5, -0.2, 0.15, 2.2, 0.9],
            [0.0, 0.0, 1.0, 0.0, 0.3, 0.0, FRAC_PI_2, 0.0],
        ];
        let qd = q([0.3, -0.2, 0.1, 0.5, -0.4, 0.7, 1.3, -0.9]);
        let qdd = q([1.0, 0.5, -0.3, -0.8, 0.6, 0.2, -1.1, 2.0]);
        for c in cases {
            let q0 = q(c);
            let (v_fd, a_fd) = fd_twist(&q0, &qd, &qdd, 1e-4);
            let j = jacobian(&G, &q0);
            assert_relative_eq!(j * qd, v_fd, epsilon = 1e-7);
            let (v, a) = ee_motion(&G, &q0, &qd, &qdd);
            assert_relative_eq!(v, j * qd, epsilon = 1e-13);
            assert_relative_eq!(a, a_fd, epsilon = 1e-5);
        }
    }
}
