//! The arm's geometry and the kinematics of the whole vehicle–arm chain
//! (paper sections III and V).
//!
//! q = [x, y, z, ψ, θ, φ, θ1, θ2]: body position (world NWU), ZYX yaw–pitch–roll,
//! joint angles. ζ = [x, y, z, ψ, θ1, θ2] are controlled, σb = [θ, φ] follow
//! from the dynamics. The arm convention is documented in docs/kinematics.md.

pub mod arm_force;
pub mod constraints;
pub mod fk;
pub mod ik;

pub use arm_force::{arm_force_on_body, ArmMass};
pub use constraints::{
    constraint_residuals, sigma_from_thrust_direction, sigma_jacobian, specific_thrust,
    ConstraintError,
};
pub use fk::{ee_motion, fk, jacobian, Pose};
pub use ik::{solve_ik, IkCase, IkError, IkHint, IkSolution, JointLimits};

use nalgebra::SVector;

/// Generalised coordinates, in the order of the paper's q.
pub type Q8 = SVector<f64, 8>;

/// Indices into q.
pub mod idx {
    pub const X: usize = 0;
    pub const Y: usize = 1;
    pub const Z: usize = 2;
    pub const PSI: usize = 3;
    pub const THETA: usize = 4;
    pub const PHI: usize = 5;
    pub const TH1: usize = 6;
    pub const TH2: usize = 7;
}

/// Link lengths (Table I), m.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ArmGeometry {
    pub l0: f64,
    pub l1: f64,
    pub l2: f64,
}

impl ArmGeometry {
    /// The paper's Table I.
    pub const PELICAN: ArmGeometry = ArmGeometry {
        l0: 0.030,
        l1: 0.070,
        l2: 0.085,
    };
}
