//! The one place where the paper's frames meet MAVLink's.
//!
//! Internally: world NWU (x north, y west, z up) and body FLU (x forward,
//! y left, z up), as in the paper. MAVLink: world NED and body FRD. Both pairs
//! differ by the same rotation by π about x, F = diag(1, -1, -1), so
//! p_ned = F p_nwu, R_ned_frd = F R_nwu_flu F, roll is unchanged, pitch and yaw
//! change sign, and body rates are (p, -q, -r). F is its own inverse, so every
//! conversion here works in both directions; the two names exist so that call
//! sites say which way they go.

use nalgebra::{Matrix3, Vector3};

/// F = diag(1, -1, -1) applied to a vector.
#[inline]
fn flip(v: &Vector3<f64>) -> Vector3<f64> {
    Vector3::new(v.x, -v.y, -v.z)
}

/// F R F: negates the off-diagonal entries that mix x with y/z.
#[inline]
fn flip_rotation(r: &Matrix3<f64>) -> Matrix3<f64> {
    let mut out = *r;
    for (i, j) in [(0, 1), (0, 2), (1, 0), (2, 0)] {
        out[(i, j)] = -r[(i, j)];
    }
    out
}

/// A world-frame vector (position, velocity, acceleration) from NED to NWU.
#[inline]
pub fn world_ned_to_nwu(v: &Vector3<f64>) -> Vector3<f64> {
    flip(v)
}

/// A world-frame vector (position, velocity, acceleration) from NWU to NED.
#[inline]
pub fn world_nwu_to_ned(v: &Vector3<f64>) -> Vector3<f64> {
    flip(v)
}

/// A body-frame vector (body rates, specific force, body velocity) from FRD to FLU.
#[inline]
pub fn body_frd_to_flu(v: &Vector3<f64>) -> Vector3<f64> {
    flip(v)
}

/// A body-frame vector from FLU to FRD.
#[inline]
pub fn body_flu_to_frd(v: &Vector3<f64>) -> Vector3<f64> {
    flip(v)
}

/// Attitude (body to world) from R_ned_frd to R_nwu_flu.
#[inline]
pub fn rotation_ned_frd_to_nwu_flu(r: &Matrix3<f64>) -> Matrix3<f64> {
    flip_rotation(r)
}

/// Attitude (body to world) from R_nwu_flu to R_ned_frd.
#[inline]
pub fn rotation_nwu_flu_to_ned_frd(r: &Matrix3<f64>) -> Matrix3<f64> {
    flip_rotation(r)
}

/// Attitude quaternion [w, x, y, z] (body to world) between NED/FRD and NWU/FLU.
///
/// Conjugating by a rotation of π about x maps the axis (x, y, z) to (x, -y, -z).
#[inline]
pub fn quaternion_ned_frd_to_nwu_flu(q: [f64; 4]) -> [f64; 4] {
    [q[0], q[1], -q[2], -q[3]]
}

/// Inverse of [`quaternion_ned_frd_to_nwu_flu`] (the same map).
#[inline]
pub fn quaternion_nwu_flu_to_ned_frd(q: [f64; 4]) -> [f64; 4] {
    [q[0], q[1], -q[2], -q[3]]
}

/// ZYX angles [yaw, pitch, roll] from MAVLink (NED/FRD) to the paper's [psi, theta, phi].
#[inline]
pub fn euler_ned_frd_to_nwu_flu(e: [f64; 3]) -> [f64; 3] {
    [-e[0], -e[1], e[2]]
}

/// ZYX angles [psi, theta, phi] from the paper's frames to MAVLink [yaw, pitch, roll].
#[inline]
pub fn euler_nwu_flu_to_ned_frd(e: [f64; 3]) -> [f64; 3] {
    [-e[0], -e[1], e[2]]
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rotation::{euler_zyx_to_matrix, matrix_to_euler_zyx, matrix_to_quaternion};
    use approx::assert_relative_eq;

    const D: f64 = std::f64::consts::PI / 180.0;

    /// Hand-worked: nose 10° down, heading 30° east of north.
    /// In NED/FRD (MAVLink): yaw +30°, pitch -10°, roll 0; the nose points
    /// north cos10·cos30 = 0.852869, east cos10·sin30 = 0.492404,
    /// down sin10 = 0.173648.
    #[test]
    fn pitched_down_and_yawed_east() {
        let nose_ned = Vector3::new(
            0.852_868_531_952_443,
            0.492_403_876_506_104,
            0.173_648_177_666_930,
        );
        let nose_nwu = Vector3::new(
            0.852_868_531_952_443,
            -0.492_403_876_506_104,
            -0.173_648_177_666_930,
        );

        let r_ned = euler_zyx_to_matrix(30.0 * D, -10.0 * D, 0.0);
        assert_relative_eq!(r_ned * Vector3::x(), nose_ned, epsilon = 1e-14);

        let e_paper = euler_ned_frd_to_nwu_flu([30.0 * D, -10.0 * D, 0.0]);
        assert_relative_eq!(e_paper[0], -30.0 * D);
        assert_relative_eq!(e_paper[1], 10.0 * D);
        let r_nwu = rotation_ned_frd_to_nwu_flu(&r_ned);
        assert_relative_eq!(r_nwu * Vector3::x(), nose_nwu, epsilon = 1e-14);
        assert_relative_eq!(
            r_nwu,
            euler_zyx_to_matrix(e_paper[0], e_paper[1], e_paper[2]),
            epsilon = 1e-14
        );
        assert_relative_eq!(world_ned_to_nwu(&nose_ned), nose_nwu);

        // Body up (FLU z) is world up tilted forward: NWU z component cos10.
        assert_relative_eq!((r_nwu * Vector3::z()).z, (10.0 * D).cos(), epsilon = 1e-15);

        let q_nwu = quaternion_ned_frd_to_nwu_flu(matrix_to_quaternion(&r_ned));
        assert_relative_eq!(
            nalgebra::Vector4::from(q_nwu),
            nalgebra::Vector4::from(matrix_to_quaternion(&r_nwu)),
            epsilon = 1e-14
        );
        assert_relative_eq!(
            nalgebra::Vector4::from(quaternion_nwu_flu_to_ned_frd(q_nwu)),
            nalgebra::Vector4::from(matrix_to_quaternion(&r_ned)),
            epsilon = 1e-14
        );
        let back = euler_nwu_flu_to_ned_frd(matrix_to_euler_zyx(&r_nwu));
        assert_relative_eq!(
            nalgebra::Vector3::from(back),
            Vector3::new(30.0 * D, -10.0 * D, 0.0),
            epsilon = 1e-14
        );
    }

    /// Rolled right wing down 20° (NED roll +20°): the FLU roll is +20° too,
    /// since rolling right about forward is the same physical motion in both.
    #[test]
    fn roll_keeps_its_sign() {
        let r_ned = euler_zyx_to_matrix(0.0, 0.0, 20.0 * D);
        // Right wing (FRD +y) goes down: its NED z component is +sin20.
        assert_relative_eq!((r_ned * Vector3::y()).z, (20.0 * D).sin(), epsilon = 1e-15);
        let r_nwu = rotation_ned_frd_to_nwu_flu(&r_ned);
        // Left wing (FLU +y) goes up: NWU z component +sin20.
        assert_relative_eq!((r_nwu * Vector3::y()).z, (20.0 * D).sin(), epsilon = 1e-15);
        assert_relative_eq!(matrix_to_euler_zyx(&r_nwu)[2], 20.0 * D, epsilon = 1e-15);
    }

    /// A vehicle yawing east (NED r > 0) turns clockwise seen from above: in
    /// FLU that is a negative rate about up. Rates are the time derivative of
    /// the same physical rotation, so R_nwu(t) must follow the flipped rates.
    #[test]
    fn body_rates_and_vectors() {
        let w_frd = Vector3::new(0.1, 0.2, 0.3);
        let w_flu = body_frd_to_flu(&w_frd);
        assert_eq!(w_flu, Vector3::new(0.1, -0.2, -0.3));
        assert_eq!(body_flu_to_frd(&w_flu), w_frd);
        assert_eq!(world_nwu_to_ned(&world_ned_to_nwu(&w_frd)), w_frd);

        let r0 = euler_zyx_to_matrix(0.3, -0.2, 0.1);
        let dt = 1e-7;
        let r1_ned = r0 * crate::rotation::so3_exp(&(w_frd * dt));
        let r1_nwu = rotation_ned_frd_to_nwu_flu(&r0) * crate::rotation::so3_exp(&(w_flu * dt));
        assert_relative_eq!(
            rotation_ned_frd_to_nwu_flu(&r1_ned),
            r1_nwu,
            epsilon = 1e-14
        );
        assert_relative_eq!(
            rotation_nwu_flu_to_ned_frd(&r1_nwu),
            r1_ned,
            epsilon = 1e-14
        );
    }
}
