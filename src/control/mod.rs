//! The paper's DOb-based motion controller (section VI, Fig. 7), pure.
//!
//! Per tick: the reference generator turns the end-effector reference into
//! ζr (IK at the σb,r of the previous tick, Fig. 7's feedback), the ζ loop
//! ([`controller`]) computes the generalised forces τζ, (54) turns τζ's force
//! into σb,r ([`sigma_ref`]), the σ loop computes τσ, and the mixer (55)
//! ([`mixer`]) turns both into four rotor forces and two joint torques. Time
//! steps and measurements are arguments; nothing here reads a clock.

pub mod control_loop;
pub mod controller;
pub mod desaturation;
pub mod dob;
pub mod hold_bound;
pub mod mixer;
pub mod nominal;
pub mod reference;
pub mod servo_sag;
pub mod sigma_ref;
pub mod thrust_curve;
pub mod thrust_limit;

pub use control_loop::{
    ControlLoop, ControlLoopParams, IkSigma, LoopError, LoopOutput, Setpoint, SetpointKind,
};
pub use controller::{
    Actuation, ControlError, ControlOutput, Controller, ControllerParams, Measurement, RateMode,
    RateSetpoint,
};
pub use desaturation::{Compromise, Desaturation};
pub use dob::{AccelerationDob, VelocityDob};
pub use hold_bound::HoldBound;
pub use mixer::{Applied, Mixer, MixerParams};
pub use nominal::NominalModel;
pub use reference::{Reference, ReferenceGenerator};
pub use sigma_ref::{sigma_reference, SigmaForm};
pub use thrust_curve::ThrustCurve;

/// Indices of ζ = [x, y, z, ψ, θ1, θ2] in q.
pub const ZETA_IN_Q: [usize; 6] = [0, 1, 2, 3, 6, 7];
/// Indices of σb = [θ, φ] in q.
pub const SIGMA_IN_Q: [usize; 2] = [4, 5];
