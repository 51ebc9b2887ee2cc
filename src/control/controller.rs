//! The ζ and σ loops with their observers, eqs. (50)–(54), and the mixer (55).

use super::dob::{TranslationObserver, VelocityDob};
use super::hold_bound::HoldBound;
use super::mixer::{Mixer, MixerParams};
use super::nominal::NominalModel;
use super::reference::Reference;
use super::sigma_ref::{sigma_reference, SigmaForm};
use super::thrust_curve::ThrustCurve;
use super::thrust_limit::{Limited, ThrustLimit};
use super::{SIGMA_IN_Q, ZETA_IN_Q};
use crate::config::ControlGains;
use crate::kinematics::{idx, ConstraintError, Q8};
use crate::rotation::wrap_pi;
use nalgebra::Vector3;

/// The z observer's estimate stays within this range of the nominal weight.
pub const DOB_WEIGHT_RANGE: (f64, f64) = (0.5, 1.5);
/// The x and y observers' estimates stay within this fraction of it.
pub const DOB_SIDE_FRACTION: f64 = 0.3;

#[derive(Debug, Clone)]
pub struct ControllerParams {
    pub gains: ControlGains,
    pub sigma_form: SigmaForm,
    /// Off: the same PD loops with the nominal gravity G(q) as feed-forward
    /// instead of the observers' estimates (the ablation).
    pub use_dob: bool,
    pub nominal: NominalModel,
    pub mixer: MixerParams,
    pub actuation: Actuation,
    /// The largest body tilt asked for, rad (limits.max_tilt_deg).
    pub max_tilt: f64,
    /// The least vertical force, as a fraction of the nominal weight.
    pub min_lift_fraction: f64,
}

/// What the loops drive (docs/control.md, "Actuation modes").
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Actuation {
    /// Rotor forces and joint torques through the mixer (55): offline only.
    Paper,
    /// Body rates and normalised thrust for an FCU's rate loop.
    Rates(RateMode),
}

/// The FCU's rate loop, modelled as ω̇ = kω (ωcmd − ω).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RateMode {
    /// kω, rad/s.
    pub rate_bandwidth: f64,
    /// Largest body rate commanded, rad/s.
    pub max_rate: f64,
    /// The daemon's guess of the FCU's thrust curve.
    pub curve: ThrustCurve,
}

/// A rate-mode setpoint, paper frame (body FLU).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RateSetpoint {
    pub body_rates: Vector3<f64>,
    /// 0..1.
    pub throttle: f64,
    /// The collective thrust asked for, N.
    pub thrust: f64,
}

/// What the controller is given each tick, paper frame, SI.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Measurement {
    pub q: Q8,
    /// q̇ with Euler-angle rates [ψ̇, θ̇, φ̇] (converted from body rates).
    pub qd: Q8,
    /// Linear acceleration of the body, world frame.
    pub accel: Vector3<f64>,
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ControlOutput {
    /// Rotor forces F1..F4 (N) and joint torques (N·m), saturated (paper
    /// mode; zero in rate mode).
    pub u: [f64; 6],
    /// Rate mode's setpoint.
    pub rates: Option<RateSetpoint>,
    pub saturated: [bool; 6],
    pub sigma_r: [f64; 2],
    /// Generalised forces demanded by the loops, q order (τζ and τσ).
    pub tau_demand: [f64; 8],
    /// Generalised forces the saturated u delivers (nominal model).
    pub tau_applied: [f64; 8],
    /// Disturbance estimates τ̂dis, q order (the feed-forward when off).
    pub disturbance: [f64; 8],
    /// What the thrust limit cut from the ζ loop's force.
    pub limited: Limited,
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ControlError {
    #[error("measurement {what}[{index}] is not finite ({value})")]
    NotFinite {
        what: &'static str,
        index: usize,
        value: f64,
    },
    #[error("σb,r: {0}")]
    Sigma(#[from] ConstraintError),
}

#[derive(Debug, Clone)]
pub struct Controller {
    p: ControllerParams,
    mixer: Mixer,
    /// x, y, z: on the acceleration or the velocity (`translation_dob`).
    translation_dob: [TranslationObserver; 3],
    /// ψ, θ, φ, θ1, θ2 (q indices 3..8).
    vel_dob: [VelocityDob; 5],
    /// Generalised forces delivered over the last tick, q order.
    last_applied: Option<[f64; 8]>,
    /// Rate mode: how long the FCU would hold a command (`HoldBound`).
    hold: Option<HoldBound>,
}

impl Controller {
    pub fn new(p: ControllerParams) -> Self {
        let g = &p.gains;
        let mn = mn_in_q(g);
        let bw = g.dob_bandwidth;
        Controller {
            mixer: Mixer::new(p.mixer.clone()),
            translation_dob: std::array::from_fn(|i| {
                TranslationObserver::new(g.translation_dob, mn[i], bw[i])
            }),
            vel_dob: std::array::from_fn(|i| VelocityDob::new(mn[3 + i], bw[3 + i])),
            last_applied: None,
            hold: None,
            p,
        }
    }

    pub fn params(&self) -> &ControllerParams {
        &self.p
    }

    /// New PD gains from the next tick; Mn and the observers keep their
    /// state (changing those needs a new controller, on the ground).
    pub fn retune(&mut self, g: &ControlGains) {
        self.p.gains.kp_zeta = g.kp_zeta;
        self.p.gains.kd_zeta = g.kd_zeta;
        self.p.gains.kp_sigma = g.kp_sigma;
        self.p.gains.kd_sigma = g.kd_sigma;
    }

    /// New thrust limits from the next tick: the tilt (LIM_TILT) and the
    /// least lift as a fraction of the weight.
    pub fn set_thrust_limits(&mut self, max_tilt: f64, min_lift_fraction: f64) {
        self.p.max_tilt = max_tilt;
        self.p.min_lift_fraction = min_lift_fraction;
    }

    /// The translational estimates within a plausible disturbance: the
    /// weight within ±50 % (a wrong thrust curve, a payload), sideways at
    /// most 30 % of it. Why: accelerometer spikes (a landing gear leaving
    /// the ground, PX4 SIH's contact) once drove the z estimate from 10 to
    /// 2.2 N in 0.8 s after a lift-off, the throttle to 0.13, and the
    /// vehicle back onto the ground.
    fn bound_translation(&mut self) {
        let w = self.p.nominal.gravity * self.p.nominal.total_mass();
        let side = DOB_SIDE_FRACTION * w;
        self.translation_dob[0].bound(-side, side);
        self.translation_dob[1].bound(-side, side);
        let (lo, hi) = DOB_WEIGHT_RANGE;
        self.translation_dob[2].bound(lo * w, hi * w);
    }

    /// The least lift is a fraction of the weight as the z observer now
    /// sees it (the nominal one without observers): with a thrust curve
    /// off by tens of percent, a floor on the nominal weight could keep the
    /// vehicle from hovering or descending.
    fn thrust_limit(&self) -> ThrustLimit {
        let weight = if self.p.use_dob {
            self.translation_dob[2].estimate()
        } else {
            self.p.nominal.gravity * self.p.nominal.total_mass()
        };
        ThrustLimit {
            max_tilt: self.p.max_tilt,
            min_lift: self.p.min_lift_fraction * weight,
        }
    }

    /// From the next tick, rate commands are kept to ones the FCU could
    /// hold for `hold.seconds` (None: unbounded).
    pub fn set_hold_bound(&mut self, hold: Option<HoldBound>) {
        self.hold = hold;
    }

    /// Current disturbance estimates, q order.
    pub fn estimates(&self) -> [f64; 8] {
        std::array::from_fn(|i| {
            if i < 3 {
                self.translation_dob[i].estimate()
            } else {
                self.vel_dob[i - 3].estimate()
            }
        })
    }

    /// One tick: `dt` is the time since the previous tick (measured).
    pub fn step(
        &mut self,
        dt: f64,
        m: &Measurement,
        r: &Reference,
    ) -> Result<ControlOutput, ControlError> {
        check_finite("q", m.q.as_slice())?;
        check_finite("qd", m.qd.as_slice())?;
        check_finite("accel", m.accel.as_slice())?;
        let (q, qd) = (&m.q, &m.qd);
        match self.last_applied {
            // The vehicle starts in hover: the observers start at the
            // nominal holding forces, not at zero.
            None => {
                let g0 = self.p.nominal.gravity_forces(q);
                for (k, dob) in self.translation_dob.iter_mut().enumerate() {
                    dob.reset(g0[k], qd[k]);
                }
                for (k, dob) in self.vel_dob.iter_mut().enumerate() {
                    dob.reset(g0[3 + k], qd[3 + k]);
                }
            }
            Some(prev) => {
                for (k, dob) in self.translation_dob.iter_mut().enumerate() {
                    dob.update(prev[k], m.accel[k], qd[k], dt);
                }
                self.bound_translation();
                for (k, dob) in self.vel_dob.iter_mut().enumerate() {
                    dob.update(prev[3 + k], qd[3 + k], dt);
                }
            }
        }
        let disturbance = if self.p.use_dob {
            self.estimates()
        } else {
            self.p.nominal.gravity_forces(q)
        };

        let g = &self.p.gains;
        let mut tau = [0.0; 8];
        // ζ loop, (50) and (52).
        for (k, &i) in ZETA_IN_Q.iter().enumerate() {
            let mut e = r.zeta[k] - q[i];
            if i == idx::PSI {
                e = wrap_pi(e);
            }
            let a = r.zeta_dd[k] + g.kp_zeta[k] * e + g.kd_zeta[k] * (r.zeta_d[k] - qd[i]);
            tau[i] = g.mn_zeta[k] * a + disturbance[i];
        }
        // σb,r from the force the ζ loop wants (54), within what the
        // rotors can give, then the σ loop.
        let tau_demand = tau;
        let (force, limited) = self
            .thrust_limit()
            .apply(Vector3::new(tau[0], tau[1], tau[2]));
        tau[..3].copy_from_slice(force.as_slice());
        let sigma_r = sigma_reference(&force, q[idx::PSI], self.p.sigma_form)?;
        for (k, &i) in SIGMA_IN_Q.iter().enumerate() {
            let e = sigma_r[k] - q[i];
            let a = r.sigma_dd[k] + g.kp_sigma[k] * e + g.kd_sigma[k] * (r.sigma_d[k] - qd[i]);
            tau[i] = g.mn_sigma[k] * a + disturbance[i];
        }
        let attitude = [q[idx::PSI], q[idx::THETA], q[idx::PHI]];
        let (u, saturated, tau_applied, rates) = match self.p.actuation {
            Actuation::Paper => {
                let a = self.mixer.mix(
                    attitude,
                    tau[idx::Z],
                    Vector3::new(tau[idx::PSI], tau[idx::THETA], tau[idx::PHI]),
                    [tau[idx::TH1], tau[idx::TH2]],
                );
                (a.u, a.saturated, a.tau, None)
            }
            Actuation::Rates(rm) => {
                let (sp, applied) = self.rate_setpoint(&rm, q, qd, &tau, &disturbance, sigma_r);
                ([0.0; 6], [false; 6], applied, Some(sp))
            }
        };
        self.last_applied = Some(tau_applied);
        Ok(ControlOutput {
            u,
            rates,
            saturated,
            sigma_r,
            tau_demand,
            tau_applied,
            disturbance,
            limited,
        })
    }

    /// Rate mode: the thrust of (55) through the thrust curve, and the body
    /// rates that make the FCU's first-order rate loop deliver the angular
    /// acceleration τ/Mn: ωcmd = ω + W·η̈/kω.
    fn rate_setpoint(
        &self,
        rm: &RateMode,
        q: &Q8,
        qd: &Q8,
        tau: &[f64; 8],
        disturbance: &[f64; 8],
        sigma_r: [f64; 2],
    ) -> (RateSetpoint, [f64; 8]) {
        let (theta, phi) = (q[idx::THETA], q[idx::PHI]);
        let tilt = (theta.cos() * phi.cos()).max(0.1);
        let thrust = (tau[idx::Z] / tilt).clamp(0.0, rm.curve.max_thrust);
        let throttle = rm.curve.throttle(thrust);
        let mn = mn_in_q(&self.p.gains);
        let w = super::mixer::euler_to_body_rates(theta, phi);
        let eta_dd = Vector3::new(tau[3] / mn[3], tau[4] / mn[4], tau[5] / mn[5]);
        let omega = w * Vector3::new(qd[3], qd[4], qd[5]);
        let want = omega + w * eta_dd / rm.rate_bandwidth;
        let mut body_rates = want.map(|r| r.clamp(-rm.max_rate, rm.max_rate));
        if let Some(h) = &self.hold {
            // Held, the FCU's rate settles at the command less the part
            // that offsets what its rate loop misses (the observers',
            // within the rate limit): the rate the vehicle would turn at
            // is the rest, and only that is scaled.
            let offset = (w * Vector3::new(
                disturbance[3] / mn[3],
                disturbance[4] / mn[4],
                disturbance[5] / mn[5],
            ) / rm.rate_bandwidth)
                .map(|r| r.clamp(-rm.max_rate, rm.max_rate));
            let turn = body_rates - offset;
            let wanted = (sigma_r[0] * sigma_r[0] + sigma_r[1] * sigma_r[1]).sqrt();
            let s = h.scale(phi, theta, turn.x, turn.y, wanted);
            body_rates.x = (offset.x + s * turn.x).clamp(-rm.max_rate, rm.max_rate);
            body_rates.y = (offset.y + s * turn.y).clamp(-rm.max_rate, rm.max_rate);
        }
        // What that rate command delivers, back in Euler coordinates.
        let got = w
            .lu()
            .solve(&((body_rates - omega) * rm.rate_bandwidth))
            .unwrap_or_else(Vector3::zeros);
        let b3 = crate::rotation::euler_zyx_to_matrix(q[idx::PSI], theta, phi).column(2) * thrust;
        let applied = [
            b3.x,
            b3.y,
            b3.z,
            mn[3] * got.x,
            mn[4] * got.y,
            mn[5] * got.z,
            0.0,
            0.0,
        ];
        (
            RateSetpoint {
                body_rates,
                throttle,
                thrust,
            },
            applied,
        )
    }
}

/// Nominal inertias in q order: Mnζ for x, y, z, ψ; Mnσ for θ, φ; Mnζ for θ1, θ2.
fn mn_in_q(g: &ControlGains) -> [f64; 8] {
    let z = g.mn_zeta;
    let s = g.mn_sigma;
    [z[0], z[1], z[2], z[3], s[0], s[1], z[4], z[5]]
}

fn check_finite(what: &'static str, v: &[f64]) -> Result<(), ControlError> {
    match v.iter().position(|x| !x.is_finite()) {
        Some(index) => Err(ControlError::NotFinite {
            what,
            index,
            value: v[index],
        }),
        None => Ok(()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::Config;
    use crate::control::thrust_limit::MIN_LIFT_FRACTION;

    fn controller(use_dob: bool) -> Controller {
        let c = Config::embedded();
        Controller::new(ControllerParams {
            gains: c.control.clone(),
            sigma_form: SigmaForm::Exact,
            use_dob,
            nominal: NominalModel::from_config(&c),
            mixer: MixerParams::from_config(&c),
            actuation: Actuation::Paper,
            max_tilt: c.limits.max_tilt,
            min_lift_fraction: MIN_LIFT_FRACTION,
        })
    }

    fn hover() -> (Measurement, Reference) {
        let mut q = Q8::zeros();
        q[idx::Z] = 1.0;
        q[idx::TH1] = std::f64::consts::FRAC_PI_2;
        let m = Measurement {
            q,
            qd: Q8::zeros(),
            accel: Vector3::zeros(),
        };
        let r = Reference {
            zeta: [0.0, 0.0, 1.0, 0.0, q[idx::TH1], 0.0],
            zeta_d: [0.0; 6],
            zeta_dd: [0.0; 6],
            sigma_d: [0.0; 2],
            sigma_dd: [0.0; 2],
        };
        (m, r)
    }

    #[test]
    fn hover_at_the_reference_asks_for_the_weight_and_a_level_body() {
        for use_dob in [true, false] {
            let mut c = controller(use_dob);
            let (m, r) = hover();
            let out = c.step(1e-3, &m, &r).unwrap();
            let weight = 9.81 * 1.197;
            let thrust: f64 = out.u[..4].iter().sum();
            assert!((thrust - weight).abs() < 1e-9, "{thrust}");
            assert!(out.sigma_r[0].abs() < 1e-12 && out.sigma_r[1].abs() < 1e-12);
            assert!(out.saturated.iter().all(|s| !s));
        }
    }

    #[test]
    fn a_position_error_tilts_the_thrust_towards_the_reference() {
        let mut c = controller(true);
        let (m, mut r) = hover();
        r.zeta[0] = 0.5; // reference ahead in +x (north)
        r.zeta[1] = 0.5; // and to the left (+y, west)
        let out = c.step(1e-3, &m, &r).unwrap();
        // Pitch forward (positive θ tips thrust to +x), roll to +y is negative φ.
        assert!(
            out.sigma_r[0] > 0.0 && out.sigma_r[1] < 0.0,
            "{:?}",
            out.sigma_r
        );
    }

    #[test]
    fn non_finite_measurements_are_refused_by_name() {
        let mut c = controller(true);
        let (mut m, r) = hover();
        m.qd[5] = f64::NAN;
        let e = c.step(1e-3, &m, &r).unwrap_err();
        assert!(e.to_string().contains("qd[5]"), "{e}");
    }

    /// A level body that can only move vertically, carrying 200 g the
    /// controller does not know about: the observer removes the offset, the
    /// ablation keeps the PD's steady error 0.2·g/(Mn·KP).
    fn vertical_offset_after(use_dob: bool, seconds: f64) -> f64 {
        let mut c = controller(use_dob);
        let (mut m, r) = hover();
        let mass = 1.197 + 0.2;
        let dt = 1e-3;
        let (mut z, mut v) = (1.0, 0.0);
        for _ in 0..(seconds / dt) as usize {
            m.q[idx::Z] = z;
            m.qd[idx::Z] = v;
            let out = c.step(dt, &m, &r).unwrap();
            let a = out.u[..4].iter().sum::<f64>() / mass - 9.81;
            z += v * dt + 0.5 * a * dt * dt;
            v += a * dt;
            m.accel.z = a;
        }
        z - 1.0
    }

    #[test]
    fn the_observer_takes_up_an_unmodelled_payload() {
        let with = vertical_offset_after(true, 10.0);
        let without = vertical_offset_after(false, 10.0);
        assert!(with.abs() < 1e-4, "with the observer: {with}");
        let expected = -0.2 * 9.81 / (2.0 * 10.0);
        assert!(
            (without - expected).abs() < 2e-3,
            "without: {without} vs {expected}"
        );
    }

    #[test]
    fn accelerometer_spikes_cannot_drive_the_observers_past_a_plausible_disturbance() {
        let mut c = controller(true);
        let (mut m, r) = hover();
        let weight = 9.81 * 1.197;
        // A second of the IMU reading 7 m/s² up and 20 m/s² sideways (a
        // bouncing contact) with the vehicle held.
        m.accel = Vector3::new(20.0, -20.0, 7.0);
        for _ in 0..1000 {
            c.step(1e-3, &m, &r).unwrap();
        }
        let e = c.estimates();
        assert!((e[idx::Z] - 0.5 * weight).abs() < 1e-9, "{e:?}");
        assert!((e[idx::X] + 0.3 * weight).abs() < 1e-9, "{e:?}");
        assert!((e[idx::Y] - 0.3 * weight).abs() < 1e-9, "{e:?}");
    }

    #[test]
    fn a_demand_for_downward_thrust_is_flown_as_the_minimum_lift() {
        let mut c = controller(true);
        let (m, mut r) = hover();
        // 3 m below: the PD wants far less than nothing from the rotors.
        r.zeta[2] = -2.0;
        let out = c.step(1e-3, &m, &r).unwrap();
        assert!(out.limited.lift && out.tau_demand[idx::Z] < 0.0);
        let thrust: f64 = out.u[..4].iter().sum();
        assert!(thrust > 0.0, "{thrust}");
        assert!(out.sigma_r.iter().all(|s| s.is_finite()));
    }

    #[test]
    fn the_commanded_tilt_never_exceeds_the_limit() {
        let mut c = controller(true);
        let (m, mut r) = hover();
        r.zeta[0] = 30.0; // far ahead: the PD wants a steep pitch
        let out = c.step(1e-3, &m, &r).unwrap();
        let limit = Config::embedded().limits.max_tilt;
        assert!(out.limited.tilt);
        assert!(
            (out.sigma_r[0] - limit).abs() < 1e-9,
            "{:?} vs {limit}",
            out.sigma_r
        );
        c.set_thrust_limits(0.1, MIN_LIFT_FRACTION);
        let out = c.step(1e-3, &m, &r).unwrap();
        assert!((out.sigma_r[0] - 0.1).abs() < 1e-9, "{:?}", out.sigma_r);
    }
}
