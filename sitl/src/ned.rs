//! The SITL's own frame conventions at the MAVLink boundary, written from the
//! convention rather than taken from the daemon's `frames` module (so that an
//! error in one is caught by the other):
//!
//! - MAVLink's world frame is NED, its body frame FRD; the plant's (and the
//!   paper's) are NWU and FLU. Both pairs differ by negating y and z, i.e. by
//!   T = diag(1, −1, −1) (a half turn about x, T = T⁻¹ = Tᵀ).
//! - A vector: v_ned = T·v_nwu, and a body vector (x, y, z) FRD is
//!   (x, −y, −z) FLU.
//! - An attitude (body → world): R_ned_frd = T·R_nwu_flu·T, and back the same.

use nalgebra::{Matrix3, Quaternion, UnitQuaternion, Vector3};

/// diag(1, −1, −1): NWU ↔ NED and FLU ↔ FRD.
pub const T: Matrix3<f64> = Matrix3::new(1.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, -1.0);

/// A vector from NWU to NED (or FLU to FRD; the map is its own inverse).
pub fn ned(v: &Vector3<f64>) -> Vector3<f64> {
    T * v
}

/// A body vector (rates, forces) from FRD to FLU.
pub fn frd_to_flu(v: &Vector3<f64>) -> Vector3<f64> {
    T * v
}

/// An attitude (body → world) from R_nwu_flu to R_ned_frd.
pub fn attitude_to_ned_frd(r_nwu_flu: &Matrix3<f64>) -> Matrix3<f64> {
    T * r_nwu_flu * T
}

/// A MAVLink attitude quaternion [w, x, y, z] (body FRD → world NED, as
/// SET_ATTITUDE_TARGET.q carries it) as R_nwu_flu. The quaternion need not
/// be exactly unit (it went through f32); it is normalised.
pub fn attitude_from_ned_frd_quaternion(q: [f64; 4]) -> Matrix3<f64> {
    let r_ned_frd = UnitQuaternion::from_quaternion(Quaternion::new(q[0], q[1], q[2], q[3]))
        .to_rotation_matrix()
        .into_inner();
    T * r_ned_frd * T
}

/// ZYX angles (yaw, pitch, roll) of a rotation.
pub fn zyx(r: &Matrix3<f64>) -> (f64, f64, f64) {
    let pitch = (-r[(2, 0)]).clamp(-1.0, 1.0).asin();
    (
        r[(1, 0)].atan2(r[(0, 0)]),
        pitch,
        r[(2, 1)].atan2(r[(2, 2)]),
    )
}

/// The rotation Rz(yaw)·Ry(pitch)·Rx(roll).
pub fn from_zyx(yaw: f64, pitch: f64, roll: f64) -> Matrix3<f64> {
    let (z, y, x) = (Vector3::z_axis(), Vector3::y_axis(), Vector3::x_axis());
    (UnitQuaternion::from_axis_angle(&z, yaw)
        * UnitQuaternion::from_axis_angle(&y, pitch)
        * UnitQuaternion::from_axis_angle(&x, roll))
    .to_rotation_matrix()
    .into_inner()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: &Matrix3<f64>, b: &Matrix3<f64>) -> bool {
        (a - b).abs().max() < 1e-12
    }

    #[test]
    fn a_nose_right_ned_yaw_is_a_negative_nwu_yaw() {
        let yaw = 30f64.to_radians();
        // +30° about NED's down: the nose swings right (east of north).
        let q = [(yaw / 2.0).cos(), 0.0, 0.0, (yaw / 2.0).sin()];
        let r = attitude_from_ned_frd_quaternion(q);
        let (c, s) = (yaw.cos(), yaw.sin());
        // −30° about NWU's up.
        let expected = Matrix3::new(c, s, 0.0, -s, c, 0.0, 0.0, 0.0, 1.0);
        assert!(close(&r, &expected), "{r}");
        // The nose (body x) points north and to the east = −y in NWU.
        let nose = r * Vector3::x();
        assert!((nose - Vector3::new(c, -s, 0.0)).norm() < 1e-12);
    }

    #[test]
    fn zyx_angles_map_as_yaw_and_pitch_negated_roll_kept() {
        let (yaw, pitch, roll) = (0.4, -0.3, 0.2);
        let q = UnitQuaternion::from_matrix(&from_zyx(yaw, pitch, roll));
        let r = attitude_from_ned_frd_quaternion([q.w, q.i, q.j, q.k]);
        let (y2, p2, r2) = zyx(&r);
        assert!((y2 + yaw).abs() < 1e-12 && (p2 + pitch).abs() < 1e-12);
        assert!((r2 - roll).abs() < 1e-12);
        // Back to NED gives the original; the quaternion's scale is irrelevant.
        assert!(close(&attitude_to_ned_frd(&r), &from_zyx(yaw, pitch, roll)));
        let r3 = attitude_from_ned_frd_quaternion([2.0 * q.w, 2.0 * q.i, 2.0 * q.j, 2.0 * q.k]);
        assert!(close(&r3, &r));
    }

    #[test]
    fn body_vectors_flip_y_and_z() {
        assert_eq!(
            frd_to_flu(&Vector3::new(0.1, 0.2, 0.3)),
            Vector3::new(0.1, -0.2, -0.3)
        );
        assert_eq!(
            ned(&Vector3::new(1.0, 2.0, 3.0)),
            Vector3::new(1.0, -2.0, -3.0)
        );
        let (y, p, r) = zyx(&from_zyx(0.5, 0.2, -0.1));
        assert!((y - 0.5).abs() < 1e-12 && (p - 0.2).abs() < 1e-12 && (r + 0.1).abs() < 1e-12);
    }
}
