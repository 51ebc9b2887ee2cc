//! The second-order nonholonomic constraints (23)–(24).
//!
//! From (12)–(14) the thrust T·Rb·e3 equals m·f with
//! f = [ẍ − Fx/m, ÿ − Fy/m, z̈ + g − Fz/m] (Fm,q in the world frame), so
//! Rz(−ψ) f = |f|·[Sθ·Cφ, −Sφ, Cθ·Cφ]. Solving that for θ and φ is exact;
//! (23) and (24) are its two components.

use nalgebra::{Matrix2x3, Vector2, Vector3};

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ConstraintError {
    #[error("the trajectory asks for a downward (or zero) thrust: f = [{0:.4}, {1:.4}, {2:.4}] m/s² has f_z <= 0")]
    NoUpwardThrust(f64, f64, f64),
    #[error("thrust direction is not finite")]
    NotFinite,
}

/// f of (23)–(24): the specific thrust the rotors must supply, world frame.
#[inline]
pub fn specific_thrust(
    body_acc: &Vector3<f64>,
    arm_force: &Vector3<f64>,
    body_mass: f64,
    g: f64,
) -> Vector3<f64> {
    Vector3::new(
        body_acc.x - arm_force.x / body_mass,
        body_acc.y - arm_force.y / body_mass,
        body_acc.z + g - arm_force.z / body_mass,
    )
}

/// σb = [θ, φ] that points the thrust along f for yaw ψ: the exact solution
/// of (23)–(24).
#[inline]
pub fn sigma_from_thrust_direction(
    f: &Vector3<f64>,
    psi: f64,
) -> Result<[f64; 2], ConstraintError> {
    if !f.iter().all(|v| v.is_finite()) {
        return Err(ConstraintError::NotFinite);
    }
    if f.z <= 0.0 {
        return Err(ConstraintError::NoUpwardThrust(f.x, f.y, f.z));
    }
    let (s, c) = psi.sin_cos();
    let fwd = f.x * c + f.y * s;
    let side = f.x * s - f.y * c;
    // atan2 rather than asin(side/|f|), which rounding can push past 1.
    let phi = side.atan2(fwd.hypot(f.z));
    let theta = fwd.atan2(f.z);
    Ok([theta, phi])
}

/// ∂σb/∂f and ∂σb/∂ψ of [`sigma_from_thrust_direction`], analytic (the
/// planner's Jacobian: a finite difference through the atan2s is spoilt by
/// their curvature, since moving σ by h moves f by h/Δt²).
pub fn sigma_jacobian(f: &Vector3<f64>, psi: f64) -> (Matrix2x3<f64>, Vector2<f64>) {
    let (s, c) = psi.sin_cos();
    let fwd = f.x * c + f.y * s;
    let side = f.x * s - f.y * c;
    let rho2 = fwd * fwd + f.z * f.z;
    let rho = rho2.sqrt();
    let n2 = rho2 + side * side;
    let d_theta = Vector3::new(f.z * c, f.z * s, -fwd) / rho2;
    let d_phi =
        (Vector3::new(s, -c, 0.0) * rho - Vector3::new(fwd * c, fwd * s, f.z) * (side / rho)) / n2;
    (
        Matrix2x3::from_rows(&[d_theta.transpose(), d_phi.transpose()]),
        Vector2::new(-side * f.z / rho2, fwd / rho),
    )
}

/// Residuals of (23) and (24) as printed: sin φ − (xf Sψ − yf Cψ)/|f| and
/// tan θ − (xf Cψ + yf Sψ)/zf.
#[inline]
pub fn constraint_residuals(f: &Vector3<f64>, psi: f64, theta: f64, phi: f64) -> [f64; 2] {
    let (s, c) = psi.sin_cos();
    [
        phi.sin() - (f.x * s - f.y * c) / f.norm(),
        theta.tan() - (f.x * c + f.y * s) / f.z,
    ]
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rotation::euler_zyx_to_matrix;
    use approx::assert_relative_eq;

    #[test]
    fn the_sigma_jacobian_matches_central_differences() {
        let h = 1e-6;
        for (f, psi) in [
            (Vector3::new(0.3, -0.2, 9.8), 0.4),
            (Vector3::new(-4.0, 3.0, 7.0), -2.5),
            (Vector3::new(0.0, 0.0, 9.8), 0.0),
        ] {
            let (df, dpsi) = sigma_jacobian(&f, psi);
            let sig = |f: &Vector3<f64>, psi: f64| {
                Vector2::from(sigma_from_thrust_direction(f, psi).unwrap())
            };
            for i in 0..3 {
                let e = Vector3::ith(i, h);
                let fd = (sig(&(f + e), psi) - sig(&(f - e), psi)) / (2.0 * h);
                assert_relative_eq!(fd, df.column(i).into_owned(), epsilon = 1e-9);
            }
            let fd = (sig(&f, psi + h) - sig(&f, psi - h)) / (2.0 * h);
            assert_relative_eq!(fd, dpsi, epsilon = 1e-9);
        }
    }

    #[test]
    fn inverts_the_thrust_direction_exactly() {
        for (psi, th, ph) in [(0.3, 0.2, -0.1), (-2.0, -0.4, 0.5), (3.0, 0.0, 0.0)] {
            let f = euler_zyx_to_matrix(psi, th, ph) * Vector3::z() * 11.3;
            let [t, p] = sigma_from_thrust_direction(&f, psi).unwrap();
            assert_relative_eq!(t, th, epsilon = 1e-14);
            assert_relative_eq!(p, ph, epsilon = 1e-14);
            let r = constraint_residuals(&f, psi, t, p);
            assert!(r[0].abs() < 1e-15 && r[1].abs() < 1e-15);
        }
    }

    #[test]
    fn hover_is_level_and_free_fall_is_refused() {
        let f = specific_thrust(&Vector3::zeros(), &Vector3::new(0.0, 0.0, -3.9), 1.0, 9.81);
        assert_relative_eq!(f.z, 13.71, epsilon = 1e-12);
        assert_eq!(sigma_from_thrust_direction(&f, 1.0).unwrap(), [0.0, 0.0]);
        let f = specific_thrust(&Vector3::new(0.0, 0.0, -9.81), &Vector3::zeros(), 1.0, 9.81);
        assert!(matches!(
            sigma_from_thrust_direction(&f, 0.0),
            Err(ConstraintError::NoUpwardThrust(..))
        ));
    }

    #[test]
    fn forward_acceleration_pitches_the_nose_down() {
        // Paper frame: +θ is nose down (Ry turns x toward −z), which tilts the
        // thrust forward.
        let f = specific_thrust(&Vector3::new(1.0, 0.0, 0.0), &Vector3::zeros(), 1.0, 9.81);
        let [t, p] = sigma_from_thrust_direction(&f, 0.0).unwrap();
        assert!(t > 0.0);
        assert_relative_eq!(p, 0.0);
        // Accelerating to the left (+y) rolls left-wing down: φ < 0 in FLU.
        let f = specific_thrust(&Vector3::new(0.0, 1.0, 0.0), &Vector3::zeros(), 1.0, 9.81);
        assert!(sigma_from_thrust_direction(&f, 0.0).unwrap()[1] < 0.0);
    }
}
