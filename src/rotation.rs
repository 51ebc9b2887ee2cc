//! Elementary rotations, ZYX Euler angles, quaternions and the SO(3) exponential.
//!
//! Orientations are kept as rotation matrices internally; Euler angles are for
//! the user interface only (the arm's home pose is exactly the ZYX gimbal lock).

use nalgebra::{Matrix3, Rotation3, UnitQuaternion, Vector3};

/// Rotation about x by `a` radians.
#[inline]
pub fn rot_x(a: f64) -> Matrix3<f64> {
    let (s, c) = a.sin_cos();
    Matrix3::new(1.0, 0.0, 0.0, 0.0, c, -s, 0.0, s, c)
}

/// Rotation about y by `a` radians.
#[inline]
pub fn rot_y(a: f64) -> Matrix3<f64> {
    let (s, c) = a.sin_cos();
    Matrix3::new(c, 0.0, s, 0.0, 1.0, 0.0, -s, 0.0, c)
}

/// Rotation about z by `a` radians.
#[inline]
pub fn rot_z(a: f64) -> Matrix3<f64> {
    let (s, c) = a.sin_cos();
    Matrix3::new(c, -s, 0.0, s, c, 0.0, 0.0, 0.0, 1.0)
}

/// R = Rz(psi) Ry(theta) Rx(phi), the paper's eq. (1).
#[inline]
pub fn euler_zyx_to_matrix(psi: f64, theta: f64, phi: f64) -> Matrix3<f64> {
    let (sps, cps) = psi.sin_cos();
    let (sth, cth) = theta.sin_cos();
    let (sph, cph) = phi.sin_cos();
    Matrix3::new(
        cps * cth,
        sph * sth * cps - sps * cph,
        sps * sph + cps * sth * cph,
        sps * cth,
        cps * cph + sps * sth * sph,
        sps * sth * cph - cps * sph,
        -sth,
        cth * sph,
        cth * cph,
    )
}

/// Below this value of cos(theta) the ZYX decomposition is treated as gimbal
/// locked: only psi - phi (theta = +90°) or psi + phi (theta = -90°) is defined.
pub const GIMBAL_LOCK_TOL: f64 = 1e-12;

/// ZYX angles [psi, theta, phi] of a rotation matrix, theta in [-pi/2, pi/2].
///
/// At gimbal lock phi is set to 0 and psi carries the whole rotation about the
/// vertical, so the angles always reproduce the matrix.
pub fn matrix_to_euler_zyx(r: &Matrix3<f64>) -> [f64; 3] {
    let ct = r[(0, 0)].hypot(r[(1, 0)]);
    let theta = (-r[(2, 0)]).atan2(ct);
    if ct > GIMBAL_LOCK_TOL {
        [
            r[(1, 0)].atan2(r[(0, 0)]),
            theta,
            r[(2, 1)].atan2(r[(2, 2)]),
        ]
    } else {
        // theta = ±pi/2: R = Rz(psi ∓ phi) Ry(±pi/2); take phi = 0.
        [(-r[(0, 1)]).atan2(r[(1, 1)]), theta, 0.0]
    }
}

/// Unit quaternion [w, x, y, z] of a rotation matrix (w >= 0).
pub fn matrix_to_quaternion(r: &Matrix3<f64>) -> [f64; 4] {
    let q = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(*r));
    let (w, x, y, z) = (q.w, q.i, q.j, q.k);
    if w < 0.0 {
        [-w, -x, -y, -z]
    } else {
        [w, x, y, z]
    }
}

/// Rotation matrix of a quaternion [w, x, y, z] (normalised first).
pub fn quaternion_to_matrix(q: [f64; 4]) -> Matrix3<f64> {
    let uq = UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(q[0], q[1], q[2], q[3]));
    *uq.to_rotation_matrix().matrix()
}

/// Skew-symmetric matrix: skew(a) b = a × b.
#[inline]
pub fn skew(a: &Vector3<f64>) -> Matrix3<f64> {
    Matrix3::new(0.0, -a.z, a.y, a.z, 0.0, -a.x, -a.y, a.x, 0.0)
}

/// exp: rotation vector (axis × angle) to matrix.
pub fn so3_exp(w: &Vector3<f64>) -> Matrix3<f64> {
    *Rotation3::from_scaled_axis(*w).matrix()
}

/// log: matrix to rotation vector, angle in [0, pi].
///
/// Written out rather than taken from nalgebra, whose angle comes from acos of
/// the trace and keeps only about 8 digits for small rotations (finite
/// differences of orientation need all of them).
pub fn so3_log(r: &Matrix3<f64>) -> Vector3<f64> {
    let v = Vector3::new(
        r[(2, 1)] - r[(1, 2)],
        r[(0, 2)] - r[(2, 0)],
        r[(1, 0)] - r[(0, 1)],
    );
    let s = 0.5 * v.norm();
    let c = 0.5 * (r.trace() - 1.0);
    let angle = s.atan2(c);
    if angle < 1e-6 {
        // θ / (2 sin θ) = 1/2 + θ²/12 + …
        return v * (0.5 + angle * angle / 12.0);
    }
    if std::f64::consts::PI - angle > 1e-4 {
        return v * (angle / (2.0 * s));
    }
    // Near π the antisymmetric part vanishes; (R + Rᵀ)/2 = c·I + (1 − c)·a·aᵀ.
    let sym = (r + r.transpose()) * 0.5;
    let k = (0..3)
        .max_by(|&i, &j| sym[(i, i)].total_cmp(&sym[(j, j)]))
        .unwrap_or(0);
    let mut a: Vector3<f64> = (sym.column(k) - Vector3::ith(k, c)) / (1.0 - c);
    a /= a.norm();
    if a.dot(&v) < 0.0 {
        a = -a;
    }
    a * angle
}

/// Angle of the rotation that takes `a` to `b`: |log(aᵀ b)|.
pub fn rotation_angle_between(a: &Matrix3<f64>, b: &Matrix3<f64>) -> f64 {
    // acos of the trace loses half the digits near zero; the sine form keeps them.
    let d = a.transpose() * b;
    let s = Vector3::new(
        d[(2, 1)] - d[(1, 2)],
        d[(0, 2)] - d[(2, 0)],
        d[(1, 0)] - d[(0, 1)],
    )
    .norm()
        * 0.5;
    let c = (d.trace() - 1.0) * 0.5;
    s.atan2(c)
}

/// Wrap an angle to (-pi, pi].
#[inline]
pub fn wrap_pi(a: f64) -> f64 {
    let w = (a + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU) - std::f64::consts::PI;
    if w <= -std::f64::consts::PI {
        w + std::f64::consts::TAU
    } else {
        w
    }
}

/// The representative of `a` (mod 2π) nearest to `near`.
#[inline]
pub fn unwrap_near(a: f64, near: f64) -> f64 {
    near + wrap_pi(a - near)
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_relative_eq;
    use std::f64::consts::{FRAC_PI_2, PI};

    #[test]
    fn euler_matrix_matches_elementary_product() {
        let (psi, th, ph) = (0.7, -0.3, 1.1);
        let r = euler_zyx_to_matrix(psi, th, ph);
        assert_relative_eq!(r, rot_z(psi) * rot_y(th) * rot_x(ph), epsilon = 1e-15);
        let e = matrix_to_euler_zyx(&r);
        assert_relative_eq!(e[0], psi, epsilon = 1e-14);
        assert_relative_eq!(e[1], th, epsilon = 1e-14);
        assert_relative_eq!(e[2], ph, epsilon = 1e-14);
    }

    #[test]
    fn gimbal_lock_angles_reproduce_the_matrix() {
        for th in [FRAC_PI_2, -FRAC_PI_2] {
            let r = euler_zyx_to_matrix(0.4, th, -0.9);
            let e = matrix_to_euler_zyx(&r);
            assert_eq!(e[2], 0.0);
            assert_relative_eq!(euler_zyx_to_matrix(e[0], e[1], e[2]), r, epsilon = 1e-12);
        }
    }

    #[test]
    fn quaternion_round_trip_and_sign() {
        let r = euler_zyx_to_matrix(2.9, 0.2, -0.4);
        let q = matrix_to_quaternion(&r);
        assert!(q[0] >= 0.0);
        assert_relative_eq!((q.iter().map(|v| v * v).sum::<f64>()), 1.0, epsilon = 1e-15);
        assert_relative_eq!(quaternion_to_matrix(q), r, epsilon = 1e-14);
    }

    #[test]
    fn log_exp_and_angle_between() {
        for w in [
            Vector3::new(0.3, -0.2, 0.5),
            Vector3::new(1e-9, -2e-9, 3e-10),
            Vector3::new(0.0, 0.0, 0.0),
            Vector3::new(PI - 1e-4, 0.0, 0.0),
            Vector3::new(0.0, -(PI - 3e-6), 0.0),
            Vector3::new(1.8, -1.2, 2.1).normalize() * (PI - 1e-7),
        ] {
            let back = so3_log(&so3_exp(&w));
            assert!(
                (back - w).norm() <= 1e-12 * (1.0 + w.norm())
                    || (w.norm() - PI).abs() < 1e-3 && (back - w).norm() < 1e-8,
                "{w:?} -> {back:?}"
            );
        }
        let a = euler_zyx_to_matrix(0.1, 0.2, 0.3);
        let b = a * so3_exp(&Vector3::new(0.0, 1e-10, 0.0));
        assert!((rotation_angle_between(&a, &b) - 1e-10).abs() < 1e-15);
        assert_relative_eq!(
            rotation_angle_between(&a, &(a * rot_x(PI))),
            PI,
            epsilon = 1e-12
        );
    }

    #[test]
    fn wrapping() {
        assert_relative_eq!(wrap_pi(3.0 * PI), PI, epsilon = 1e-12);
        assert_relative_eq!(wrap_pi(-PI), PI);
        assert_relative_eq!(
            unwrap_near(-3.1, 3.1),
            std::f64::consts::TAU - 3.1,
            epsilon = 1e-12
        );
    }
}
