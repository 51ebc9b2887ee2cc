//! σb,r = [θr, φr] from the ζ loop's force, eq. (54).
//!
//! The thrust must point along τζ(1:3), the force the ζ loop wants from the
//! rotors. (54) is the small-angle form; the exact one is the solution of
//! (23)–(24) and costs nothing more.

use crate::kinematics::{sigma_from_thrust_direction, ConstraintError};
use nalgebra::Vector3;
use serde::Deserialize;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum SigmaForm {
    /// (54) as printed: [θ; φ] = (1/Fz)·[[Cψ, Sψ], [Sψ, −Cψ]]·[Fx; Fy].
    SmallAngle,
    /// θ = atan2(Fx Cψ + Fy Sψ, Fz), φ = asin((Fx Sψ − Fy Cψ)/|F|).
    #[default]
    Exact,
}

/// σb,r for the force `f` (world frame, N) at yaw `psi`.
pub fn sigma_reference(
    f: &Vector3<f64>,
    psi: f64,
    form: SigmaForm,
) -> Result<[f64; 2], ConstraintError> {
    match form {
        SigmaForm::Exact => sigma_from_thrust_direction(f, psi),
        SigmaForm::SmallAngle => {
            if !f.iter().all(|v| v.is_finite()) {
                return Err(ConstraintError::NotFinite);
            }
            if f.z <= 0.0 {
                return Err(ConstraintError::NoUpwardThrust(f.x, f.y, f.z));
            }
            let (s, c) = psi.sin_cos();
            Ok([(c * f.x + s * f.y) / f.z, (s * f.x - c * f.y) / f.z])
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rotation::euler_zyx_to_matrix;

    #[test]
    fn both_forms_agree_for_small_tilts_and_exact_is_exact() {
        let (psi, theta, phi) = (0.7, 0.02, -0.015);
        let f = euler_zyx_to_matrix(psi, theta, phi) * Vector3::new(0.0, 0.0, 12.0);
        let e = sigma_reference(&f, psi, SigmaForm::Exact).unwrap();
        let s = sigma_reference(&f, psi, SigmaForm::SmallAngle).unwrap();
        assert!((e[0] - theta).abs() < 1e-12 && (e[1] - phi).abs() < 1e-12);
        assert!((s[0] - theta).abs() < 1e-3 && (s[1] - phi).abs() < 1e-3);
        // At 0.4 rad the small-angle form is visibly off.
        let f = euler_zyx_to_matrix(0.0, 0.4, 0.0) * Vector3::new(0.0, 0.0, 12.0);
        let s = sigma_reference(&f, 0.0, SigmaForm::SmallAngle).unwrap();
        assert!((s[0] - 0.4).abs() > 0.02);
    }

    #[test]
    fn downward_force_is_refused() {
        let f = Vector3::new(1.0, 0.0, -1.0);
        for form in [SigmaForm::Exact, SigmaForm::SmallAngle] {
            assert!(sigma_reference(&f, 0.0, form).is_err());
        }
    }
}
