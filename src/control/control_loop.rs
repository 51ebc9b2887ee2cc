//! One tick of the paper's Fig. 7 loop, as one type: end-effector reference
//! → IK tracker and IK at σb,r → ζ and σ loops with their observers → the
//! setpoint for whatever flies the vehicle (the paper's rotor forces, or an
//! FCU's rates or attitude plus thrust).
//!
//! The daemon, the offline `sim`/`sweep` and the benches all fly through this
//! type, so what the offline figures show is what the daemon flies.

use super::controller::{
    Actuation, ControlError, ControlOutput, Controller, ControllerParams, RateMode,
};
use super::mixer::MixerParams;
use super::nominal::NominalModel;
use super::reference::{Reference, ReferenceGenerator};
use super::sigma_ref::SigmaForm;
use super::thrust_curve::ThrustCurve;
use crate::config::{ActuationMode, ArmAttitude, Config, ControlGains};
use crate::kinematics::{idx, Q8};
use crate::rotation::euler_zyx_to_matrix;
use crate::tracker::{TrackError, TrackPoint, TrackerParams};
use crate::trajectory::EeReference;
use nalgebra::{Matrix3, Vector3};

/// What the loop's output drives.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SetpointKind {
    /// Rotor forces and joint torques through the mixer (55): the plant
    /// directly (offline). Needs `Actuation::Paper`.
    Forces,
    /// Body rates (FLU) and throttle for an FCU's rate loop. Needs
    /// `Actuation::Rates`.
    Rates,
    /// Attitude (ψr, σb,r) and throttle for an FCU's attitude loop. Needs
    /// `Actuation::Rates` (its thrust curve gives the throttle).
    Attitude,
}

/// Which σ the IK solves ζr at (docs/control.md).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum IkSigma {
    /// The controller's σb,r of the previous tick (Fig. 7).
    #[default]
    Controller,
    /// The plan's σ.
    Plan,
}

#[derive(Debug, Clone)]
pub struct ControlLoopParams {
    pub tracker: TrackerParams,
    pub controller: ControllerParams,
    pub setpoint: SetpointKind,
    pub ik_sigma: IkSigma,
}

impl ControlLoopParams {
    /// The loop the daemon flies: the configuration's gains, the exact (54),
    /// observers on, rate or attitude setpoints (daemon.actuation) through
    /// the configured FCU model, discretised at `rate_hz`.
    pub fn for_fcu(c: &Config, rate_hz: f64) -> Self {
        let d = &c.daemon;
        let rate_mode = RateMode {
            rate_bandwidth: d.rate_bandwidth,
            max_rate: d.max_body_rate,
            curve: ThrustCurve {
                max_thrust: d.thrust_max,
                model_factor: d.thrust_model_factor,
            },
        };
        let mut p = Self::paper(c, c.control.clone(), rate_hz, SigmaForm::Exact, true);
        p.controller.actuation = Actuation::Rates(rate_mode);
        p.setpoint = match d.actuation {
            ActuationMode::Rates => SetpointKind::Rates,
            ActuationMode::Attitude => SetpointKind::Attitude,
        };
        p
    }

    /// The paper's loop: rotor forces and joint torques through the mixer
    /// (55), as the offline reproduction flies it.
    pub fn paper(
        c: &Config,
        gains: ControlGains,
        rate_hz: f64,
        sigma_form: SigmaForm,
        use_dob: bool,
    ) -> Self {
        let mut tracker = TrackerParams::from_config(c);
        tracker.dt = 1.0 / rate_hz;
        ControlLoopParams {
            tracker,
            controller: ControllerParams {
                gains,
                sigma_form,
                use_dob,
                nominal: NominalModel::from_config(c),
                mixer: MixerParams::from_config(c),
                actuation: Actuation::Paper,
                max_tilt: c.limits.max_tilt,
                min_lift_fraction: super::thrust_limit::MIN_LIFT_FRACTION,
            },
            setpoint: SetpointKind::Forces,
            ik_sigma: IkSigma::Controller,
        }
    }
}

/// The typed setpoint of one tick, paper frames (world NWU, body FLU).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Setpoint {
    /// F1..F4 (N), τ1, τ2 (N·m), saturated by the mixer.
    Forces([f64; 6]),
    Rates {
        body_rates: Vector3<f64>,
        throttle: f64,
    },
    Attitude {
        /// World ← body rotation asked for.
        r: Matrix3<f64>,
        throttle: f64,
    },
}

/// A tick's setpoint and what produced it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LoopOutput {
    pub setpoint: Setpoint,
    /// The joint angles the arm's servos are told to hold: ζr's, or solved
    /// at the measured attitude (`arm_attitude`).
    pub joints: [f64; 2],
    /// ζr and its rates, what the loops tracked.
    pub reference: Reference,
    /// The tracker's planned q (nominal dynamics).
    pub plan: TrackPoint,
    pub control: ControlOutput,
    /// The IK at σb,r needed the joints outside their limits and the plan's
    /// ζr stood in (the loop's one fallback policy).
    pub ik_fallback: bool,
}

impl LoopOutput {
    /// The joint angles the arm's servos are told to hold.
    pub fn joints(&self) -> [f64; 2] {
        self.joints
    }
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum LoopError {
    /// A reference field is NaN or infinite: nothing is flown from it.
    #[error("reference {field} is not finite")]
    Reference { field: &'static str },
    /// The tracker's plan itself failed (no IK for the pose).
    #[error("IK: {0}")]
    Ik(#[from] TrackError),
    #[error("controller: {0}")]
    Control(#[from] ControlError),
}

#[derive(Debug, Clone)]
pub struct ControlLoop {
    params: ControlLoopParams,
    refgen: ReferenceGenerator,
    controller: Controller,
    /// The σ the IK re-solves ζr at: σb,r of the last tick, low passed
    /// when `ik_sigma_bandwidth` says.
    ik_sigma: Option<[f64; 2]>,
}

impl ControlLoop {
    pub fn new(params: ControlLoopParams) -> Self {
        let rates = matches!(params.controller.actuation, Actuation::Rates(_));
        assert_eq!(
            rates,
            params.setpoint != SetpointKind::Forces,
            "rates and attitude setpoints need rate actuation, forces the paper's"
        );
        ControlLoop {
            refgen: ReferenceGenerator::new(params.tracker.clone()),
            controller: Controller::new(params.controller.clone()),
            ik_sigma: None,
            params,
        }
    }

    pub fn params(&self) -> &ControlLoopParams {
        &self.params
    }

    /// Ticks where the IK at σb,r fell back to the plan.
    pub fn fallbacks(&self) -> u64 {
        self.refgen.fallbacks
    }

    /// The observers' current estimates, q order.
    pub fn disturbance(&self) -> [f64; 8] {
        self.controller.estimates()
    }

    /// New PD gains from the next tick; the observers keep their state.
    pub fn retune(&mut self, g: &ControlGains) {
        self.controller.retune(g);
    }

    /// Rate commands held safe from the next tick (see `HoldBound`).
    pub fn set_hold_bound(&mut self, hold: Option<super::HoldBound>) {
        self.controller.set_hold_bound(hold);
    }

    /// New thrust limits from the next tick (see `Controller`).
    pub fn set_thrust_limits(&mut self, max_tilt: f64, min_lift_fraction: f64) {
        self.controller
            .set_thrust_limits(max_tilt, min_lift_fraction);
    }

    /// One tick: `dt` is the time since the previous tick, `ee` the
    /// end-effector reference now, `m` the vehicle's measured state.
    pub fn step(
        &mut self,
        dt: f64,
        ee: &EeReference,
        m: &super::Measurement,
    ) -> Result<LoopOutput, LoopError> {
        self.step_planned(dt, ee, None, m)
    }

    /// [`step`](Self::step) with the exact planner's point for this time
    /// (`planner::Plan::at`) as the reference's q, q̇, q̈.
    pub fn step_planned(
        &mut self,
        dt: f64,
        ee: &EeReference,
        planned: Option<&TrackPoint>,
        m: &super::Measurement,
    ) -> Result<LoopOutput, LoopError> {
        check_reference(ee)?;
        let at = match self.params.ik_sigma {
            IkSigma::Controller => self.ik_sigma,
            IkSigma::Plan => None,
        };
        let before = self.refgen.fallbacks;
        let (reference, plan) = self.refgen.step_planned(ee, at, planned)?;
        let ik_fallback = self.refgen.fallbacks > before;
        let control = self.controller.step(dt, m, &reference)?;
        let gains = &self.controller.params().gains;
        self.ik_sigma = Some(ik_sigma_next(
            self.ik_sigma,
            control.sigma_r,
            gains.ik_sigma_bandwidth,
            dt,
        ));
        let planned_joints = [reference.zeta[4], reference.zeta[5]];
        let joints = match gains.arm_attitude {
            ArmAttitude::Reference => planned_joints,
            // Where the IK at the body's attitude has no solution (a
            // transient past a joint limit) the arm holds ζr's.
            ArmAttitude::Measured => self
                .refgen
                .joints_at(ee, [m.q[idx::THETA], m.q[idx::PHI]])
                .unwrap_or(planned_joints),
        };
        let setpoint = match (self.params.setpoint, control.rates) {
            (SetpointKind::Rates, Some(sp)) => Setpoint::Rates {
                body_rates: sp.body_rates,
                throttle: sp.throttle,
            },
            (SetpointKind::Attitude, Some(sp)) => Setpoint::Attitude {
                r: euler_zyx_to_matrix(reference.zeta[3], control.sigma_r[0], control.sigma_r[1]),
                throttle: sp.throttle,
            },
            _ => Setpoint::Forces(control.u),
        };
        Ok(LoopOutput {
            setpoint,
            joints,
            reference,
            plan,
            control,
            ik_fallback,
        })
    }

    /// The first plan of a fresh tracker at `ee`: where the vehicle starts.
    pub fn first_plan(
        params: &TrackerParams,
        ee: &EeReference,
    ) -> Result<(Reference, Q8), TrackError> {
        let mut rg = ReferenceGenerator::new(params.clone());
        rg.step(ee, None).map(|(r, p)| (r, p.q))
    }

    /// The plan at a pose held at rest: whether (and how) the vehicle could
    /// hover the end-effector there.
    pub fn plan_at_rest(
        params: &TrackerParams,
        ee: &EeReference,
    ) -> Result<(Reference, Q8), TrackError> {
        Self::first_plan(params, &ee.at_rest())
    }
}

/// σb,r for the IK's next tick. Low passed, the σ loop's fast motion no
/// longer moves ζr (through the arm's lever, a tilt moves the body's
/// position reference, which asks for more tilt: a positive feedback of
/// gain kp·ℓ/g that destabilised the pitch loop against PX4 at kp = 20);
/// the steady σb,r, a payload's, still reaches the IK as Fig. 7 wants.
fn ik_sigma_next(
    prev: Option<[f64; 2]>,
    sigma_r: [f64; 2],
    bandwidth: Option<f64>,
    dt: f64,
) -> [f64; 2] {
    match (prev, bandwidth) {
        (Some(p), Some(b)) => {
            let a = super::dob::lowpass_alpha(b, dt);
            [
                p[0] + a * (sigma_r[0] - p[0]),
                p[1] + a * (sigma_r[1] - p[1]),
            ]
        }
        _ => sigma_r,
    }
}

fn check_reference(ee: &EeReference) -> Result<(), LoopError> {
    let fields: [(&'static str, &[f64]); 6] = [
        ("p", ee.p.as_slice()),
        ("v", ee.v.as_slice()),
        ("a", ee.a.as_slice()),
        ("r", ee.r.as_slice()),
        ("w", ee.w.as_slice()),
        ("wd", ee.wd.as_slice()),
    ];
    match fields
        .iter()
        .find(|(_, v)| v.iter().any(|x| !x.is_finite()))
    {
        Some((field, _)) => Err(LoopError::Reference { field }),
        None => Ok(()),
    }
}

#[cfg(test)]
mod tests;
