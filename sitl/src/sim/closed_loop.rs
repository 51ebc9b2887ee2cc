//! The closed loop of section VII: trajectory → IK → DOb controller → plant,
//! with noisy 1 kHz sensing and timed events. Errors are scored on the
//! plant's true state.

use super::metrics::{Metrics, Series};
use super::noise::Noise;
use super::scenario::{Event, IkSigma, Scenario};
use crate::fcu::control::{FcuController, FcuState};
use crate::live::vehicle::{fcu_controller, identical_rotor_gains, servo_physics};
use crate::live::{FcuSpec, ServoSpec};
use crate::plant::{Plant, PlantParams};
use crate::ssc32_board::ServoPhysics;
use aeromanip::config::ControlGains;
use aeromanip::control::{ControlLoop, ControlLoopParams, Measurement, Setpoint};
use aeromanip::kinematics::Q8;
use aeromanip::rotation::euler_zyx_to_matrix;
use aeromanip::rotation::{matrix_to_euler_zyx, rotation_angle_between, unwrap_near};
use anyhow::{Context, Result};
use nalgebra::Vector3;
use std::time::Instant;

/// What may differ from the scenario file for one run.
#[derive(Debug, Clone, Default)]
pub struct RunOptions {
    /// Run the PD loops without observers (nominal feed-forward instead).
    pub no_dob: bool,
    pub seed: Option<u64>,
    /// Control and sensing rate, Hz (default: the gains file's).
    pub rate_hz: Option<f64>,
    pub gains: Option<ControlGains>,
    /// A plant that differs from the configuration (the sweep).
    pub plant: Option<PlantParams>,
    pub duration: Option<f64>,
    /// Keep decimated log rows (off for the sweep).
    pub log: bool,
    /// Stop early once the end-effector is this far off (m).
    pub divergence_limit: Option<f64>,
    /// Fly as the daemon does: the loop's body rates and throttle through
    /// this emulated FCU, the joints through the servos (the live SITL's
    /// models), instead of the paper's rotor forces and joint torques.
    pub fcu: Option<FcuModel>,
    /// The mixer's desaturation, in place of the configuration's.
    pub desaturation: Option<aeromanip::control::Desaturation>,
    /// References from the exact planner (planned before the run) in place
    /// of the quasi-static tracker's.
    pub planned: bool,
}

/// The FCU and servos the daemon flies through (from the SITL's config).
#[derive(Debug, Clone)]
pub struct FcuModel {
    pub fcu: FcuSpec,
    pub servos: ServoSpec,
    /// The daemon's configuration of its side (rate mode, thrust curve).
    pub daemon: aeromanip::config::DaemonSettings,
}

/// The FCU's rate loop and the servos, turning a rate setpoint and the
/// joint references into rotor forces and joint torques.
struct FcuSide {
    ctl: FcuController,
    servo: [ServoPhysics; 2],
}

impl FcuSide {
    fn actuate(
        &mut self,
        est: &FcuState,
        sp: &Setpoint,
        joints: [f64; 2],
        plant: &Plant,
        dt: f64,
    ) -> [f64; 6] {
        let Setpoint::Rates {
            body_rates,
            throttle,
        } = *sp
        else {
            unreachable!("the FCU path flies rate setpoints")
        };
        let f = self.ctl.rates(est, body_rates, throttle, dt);
        let (q, qd) = (plant.q(), plant.qd());
        let tau: [f64; 2] =
            std::array::from_fn(|j| self.servo[j].torque(Some(joints[j]), q[6 + j], qd[6 + j], dt));
        [f[0], f[1], f[2], f[3], tau[0], tau[1]]
    }
}

/// One row of log.csv.
#[derive(Debug, Clone, Copy)]
pub struct LogRow {
    pub t: f64,
    /// Reference and actual end-effector pose [x, y, z, ψ, θ, φ].
    pub ee_ref: [f64; 6],
    pub ee: [f64; 6],
    pub pos_err: f64,
    pub ori_err: f64,
    pub q: [f64; 8],
    pub zeta_r: [f64; 6],
    pub sigma_r: [f64; 2],
    pub u: [f64; 6],
    pub dob: [f64; 8],
    pub payload: f64,
    pub loss: f64,
}

pub struct RunResult {
    pub rows: Vec<LogRow>,
    pub series: Series,
    pub metrics: Metrics,
    /// Wall time of the simulation loop alone, s.
    pub wall: f64,
    pub ticks: usize,
    pub rate_hz: f64,
    /// Why and when the run stopped early.
    pub stopped: Option<(f64, String)>,
    /// Ticks where σb,r needed the joints outside their limits and the
    /// plan's ζr was flown instead.
    pub ik_fallbacks: u64,
}

fn ee_pose6(p: &Vector3<f64>, r: &nalgebra::Matrix3<f64>, prev: Option<&[f64; 6]>) -> [f64; 6] {
    let [mut psi, theta, mut phi] = matrix_to_euler_zyx(r);
    if let Some(prev) = prev {
        psi = unwrap_near(psi, prev[3]);
        phi = unwrap_near(phi, prev[5]);
    }
    [p.x, p.y, p.z, psi, theta, phi]
}

/// The paper's loop (or the daemon's, through an FCU) with the scenario's
/// gains, (54) form, IK σ and rate.
fn loop_params(s: &Scenario, o: &RunOptions, rate: f64) -> ControlLoopParams {
    let gains = o.gains.clone().unwrap_or_else(|| s.gains.control.clone());
    let mut p =
        ControlLoopParams::paper(&s.config, gains.clone(), rate, s.file.sigma_form, !o.no_dob);
    if let Some(f) = &o.fcu {
        let mut c = s.config.clone();
        c.daemon = f.daemon.clone();
        c.daemon.actuation = aeromanip::config::ActuationMode::Rates;
        c.control = gains;
        let mut d = ControlLoopParams::for_fcu(&c, rate);
        d.controller.sigma_form = s.file.sigma_form;
        d.controller.use_dob = !o.no_dob;
        p = d;
    }
    if let Some(d) = o.desaturation {
        p.controller.mixer.desaturation = d;
    }
    p.ik_sigma = match s.file.ik_sigma {
        IkSigma::Controller => aeromanip::control::IkSigma::Controller,
        IkSigma::Plan => aeromanip::control::IkSigma::Plan,
    };
    p
}

/// The configured plant (or the sweep's), with the scenario's integration.
fn plant_params(s: &Scenario, o: &RunOptions) -> PlantParams {
    let mut p = o
        .plant
        .clone()
        .unwrap_or_else(|| PlantParams::from_config(&s.config));
    p.substeps = s.file.plant.substeps;
    p.rotors.time_constant = s.file.plant.motor_time_constant;
    if o.fcu.is_some() {
        identical_rotor_gains(&mut p);
    }
    p
}

fn apply(e: &Event, plant: &mut Plant) {
    match *e {
        Event::ActuatorLoss { factor, .. } => plant.set_actuator_loss(factor),
        Event::Pick { mass, .. } => plant.pick(mass),
        Event::Release { .. } => plant.release(),
    }
}

pub fn run(s: &Scenario, o: &RunOptions, mut progress: impl FnMut(f64)) -> Result<RunResult> {
    let rate = o.rate_hz.unwrap_or(s.gains.rate_hz);
    let dt = 1.0 / rate;
    let duration = o.duration.unwrap_or(s.file.duration);
    let params = loop_params(s, o, rate);
    let mut lp = ControlLoop::new(params.clone());
    let traj = &s.trajectory;
    let plan = if o.planned {
        let opts = aeromanip::planner::PlanOptions::default();
        Some(aeromanip::planner::plan(traj, &params.tracker, &opts).context("the exact planner")?)
    } else {
        None
    };
    let (_, q0) =
        ControlLoop::first_plan(&params.tracker, &traj.sample(0.0)).context("IK at t = 0")?;
    let mut plant = Plant::new(plant_params(s, o), &q0, &Q8::zeros());
    let mut fcu = o.fcu.as_ref().map(|f| FcuSide {
        ctl: fcu_controller(&f.fcu, &s.config),
        servo: servo_physics(&f.servos, &s.config),
    });
    let mut noise = Noise::new(
        s.file.noise.mean,
        s.file.noise.std,
        o.seed.unwrap_or(s.file.noise.seed),
    );

    let n = (duration * rate).round() as usize;
    let log_every = ((rate / s.file.log_rate_hz).round() as usize).max(1);
    let mut rows = Vec::with_capacity(if o.log { n / log_every + 2 } else { 0 });
    let mut series = Series::with_capacity(n + 1, dt);
    let mut events: Vec<Event> = s.file.events.clone();
    events.sort_by(|a, b| a.at().total_cmp(&b.at()));
    let mut next_event = 0;
    let mut prev_ee: Option<[f64; 6]> = None;
    let mut prev_ref: Option<[f64; 6]> = None;
    let limit = o.divergence_limit.unwrap_or(5.0);
    let mut stopped = None;
    let started = Instant::now();
    let progress_every = (n / 200).max(1);

    // A plan starts before the trajectory (its body tilts ahead of the
    // end-effector): fly its lead-in, the end-effector held at the start,
    // and score from t = 0 as without one.
    let lead = plan
        .as_ref()
        .map_or(0, |p| (p.lead_in() / dt).round() as i64);
    for k in -lead..=n as i64 {
        let t = k as f64 * dt;
        while next_event < events.len() && events[next_event].at() <= t + 0.5 * dt {
            apply(&events[next_event], &mut plant);
            next_event += 1;
        }
        let ee_ref = if k < 0 {
            traj.sample(0.0).at_rest()
        } else {
            traj.sample(t)
        };
        let planned = plan.as_ref().map(|p| p.at(t));
        let (q, qd) = (plant.q(), plant.qd());
        let acc = plant.accel();
        let m = Measurement {
            q: q.map(|v| noise.corrupt(v)),
            qd: qd.map(|v| noise.corrupt(v)),
            accel: acc.map(|v| noise.corrupt(v)),
        };
        // The daemon's fallback policy: an infeasible σb,r flies the plan's
        // ζr for that tick (counted in the result).
        let lo = match lp.step_planned(dt, &ee_ref, planned.as_ref(), &m) {
            Ok(lo) => lo,
            Err(e) => {
                stopped = Some((t, e.to_string()));
                break;
            }
        };
        let u = match (&mut fcu, lo.setpoint) {
            (None, Setpoint::Forces(u)) => u,
            (Some(f), sp) => {
                let est = FcuState {
                    p: Vector3::new(m.q[0], m.q[1], m.q[2]),
                    v: Vector3::new(m.qd[0], m.qd[1], m.qd[2]),
                    r: euler_zyx_to_matrix(m.q[3], m.q[4], m.q[5]),
                    w: plant.body_rates().map(|v| noise.corrupt(v)),
                };
                f.actuate(&est, &sp, lo.joints(), &plant, dt)
            }
            (None, _) => unreachable!("the paper's loop flies rotor forces"),
        };
        let out = &lo.control;

        let (pe, re) = plant.end_effector();
        let pos_err = (pe - ee_ref.p).norm();
        let ori_err = rotation_angle_between(&re, &ee_ref.r);
        if k == -lead {
            // In hover from the start: the rotors are already at the first
            // command, past any motor lag.
            plant.set_rotor_thrust([u[0], u[1], u[2], u[3]]);
        }
        // What the plant delivers (after its own limits and lag), not the
        // command; saturated when the controller's demand or the plant's
        // delivery hits a limit.
        let mut delivered = u;
        delivered[..4].copy_from_slice(&plant.rotor_thrust());
        let limit_f = plant.params().rotors.max_thrust;
        let saturated = out.saturated.iter().any(|&s| s)
            || delivered[..4].iter().any(|&f| f >= limit_f || f <= 0.0);
        if k >= 0 {
            series.push(t, pos_err, ori_err, &delivered, saturated);
        }
        if o.log && k >= 0 {
            let ee = ee_pose6(&pe, &re, prev_ee.as_ref());
            let er = ee_pose6(&ee_ref.p, &ee_ref.r, prev_ref.as_ref());
            prev_ee = Some(ee);
            prev_ref = Some(er);
            if k as usize % log_every == 0 {
                rows.push(LogRow {
                    t,
                    ee_ref: er,
                    ee,
                    pos_err,
                    ori_err,
                    q: std::array::from_fn(|i| q[i]),
                    zeta_r: lo.reference.zeta,
                    sigma_r: out.sigma_r,
                    u,
                    dob: out.disturbance,
                    payload: plant.payload(),
                    loss: plant.actuator_loss(),
                });
            }
        }
        if pos_err.is_nan() || pos_err >= limit {
            stopped = Some((
                t,
                format!("diverged: end-effector {pos_err:.3} m off its reference"),
            ));
            break;
        }
        if k < n as i64 {
            plant.step(dt, &u);
        }
        if k >= 0 && k as usize % progress_every == 0 {
            progress(k as f64 / n as f64);
        }
    }
    let wall = started.elapsed().as_secs_f64();
    progress(1.0);
    let metrics = Metrics::compute(
        &series,
        &events,
        duration,
        s.config.vehicle.max_rotor_thrust,
        s.config.limits.joint_torque,
        stopped.is_some(),
    );
    Ok(RunResult {
        rows,
        metrics,
        wall,
        ticks: series.len(),
        series,
        rate_hz: rate,
        stopped,
        ik_fallbacks: lp.fallbacks(),
    })
}
