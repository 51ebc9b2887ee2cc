//! The companion's flight logic, pure: the supervisor, the FCU session, what
//! the loops follow, the control loop and the servo driver, stepped once per
//! tick with the FCU's view and the time as arguments. What it wants sent
//! goes into an [`Outbox`]; the daemon's control task (the shell) sends it.

use super::fcu_view::FcuView;
use super::follow::{takeoff_path, Follow};
use super::liftoff::{self, Liftoff};
use super::profile;
use super::session::{FcuMode, FcuRequest, FcuSession, Stream};
use super::telemetry::{self, LoopTiming};
use super::{log, to_fcu};
use crate::config::{Config, Profile, TickSource};
use crate::control::servo_sag::SagCompensation;
use crate::control::{ControlLoop, ControlLoopParams, LoopError, LoopOutput, Measurement};
use crate::mav::dialect::{MavAutopilot, MavCmd, MavResult, MavSeverity};
use crate::mav::{status_texts, MavMessage};
use crate::params::{FlightPhase, ParamTable};
use crate::planner::{Plan, PlanOptions};
use crate::servo::ServoDriver;
use crate::supervisor::{Progress, State, Status, Supervisor, Transition};
use crate::trajectory::{EeReference, Trajectory};
use nalgebra::Vector3;
use std::sync::Arc;

/// What one call wants sent; the shell drains it.
#[derive(Debug, Default)]
pub struct Outbox {
    pub to_fcu: Vec<MavMessage>,
    pub to_gcs: Vec<MavMessage>,
    /// The servo move of this tick.
    pub servo: Option<crate::ssc32::Command>,
    /// A row of daemon.csv.
    pub log: Option<String>,
    /// A control-loop setpoint went to the FCU this tick.
    pub flew: bool,
}

impl Outbox {
    /// A STATUSTEXT for the ground stations, in chunks if long.
    pub fn say(&mut self, severity: MavSeverity, text: &str) {
        self.to_gcs.extend(status_texts(severity, text));
    }
}

/// The control clock of one tick.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Tick {
    /// The control clock (the FCU's sample time in lockstep), s.
    pub t: f64,
    pub dt: f64,
    /// A new sample (or timer tick) to act on; a stale wake-up only keeps
    /// the supervisor and the commands going.
    pub fresh: bool,
    /// The companion's monotonic clock, s (ground stations stream on it).
    pub now: f64,
}

/// The last tick's reference and observer estimates, for telemetry.
#[derive(Debug, Clone, Copy)]
struct Flown {
    ee: EeReference,
    dob: [f64; 8],
}

/// An FCU's reason arrives at most this long before its refusal, s.
const REFUSAL_TEXT_BEFORE: f64 = 0.5;

/// The companion's requests by short names, for a STATUSTEXT's 50 characters.
fn short_command(c: MavCmd) -> String {
    match c {
        MavCmd::MAV_CMD_COMPONENT_ARM_DISARM => "ARM".into(),
        MavCmd::MAV_CMD_DO_SET_MODE => "MODE".into(),
        MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL => "INTERVAL".into(),
        c => format!("{c:?}").trim_start_matches("MAV_CMD_").to_string(),
    }
}

/// LOCAL_POSITION_NED's id, and how old it may be at a take-off, s.
const LOCAL_POSITION: u32 = 32;
const POSITION_FRESH: f64 = 0.2;
/// The tilt a rate command held by PX4 after the companion stops may
/// reach, rad (`HoldBound`): with PX4's attitude loop taking over after
/// it, under the 30° the PX4 tests allow.
pub const HOLD_TILT: f64 = 25.0 * std::f64::consts::PI / 180.0;
/// PX4's hold time assumed until COM_OF_LOSS_T is read, s, and the most
/// the bound assumes: what the connect check calls safe. Beyond it the
/// bound would leave the loops no authority (at 5 s, 0.09 rad/s away from
/// level); the connect check warns instead.
pub const HOLD_ASSUMED: f64 = 0.5;

/// Under PX4 in rate mode, each rate command is one it could hold for
/// COM_OF_LOSS_T. Not in attitude mode (PX4 holds an attitude), and not
/// under ArduPilot: its hold (GUID_TIMEOUT, after which GUIDED levels the
/// vehicle) is not read.
fn hold_bound(d: &crate::config::DaemonSettings, v: &FcuView) -> Option<crate::control::HoldBound> {
    if d.profile != Profile::Px4 || d.actuation != crate::config::ActuationMode::Rates {
        return None;
    }
    let seconds = v
        .params
        .get("COM_OF_LOSS_T")
        .map(|(t, _)| f64::from(*t))
        .filter(|t| t.is_finite() && *t >= 0.0)
        .map_or(HOLD_ASSUMED, |t| t.min(HOLD_ASSUMED));
    Some(crate::control::HoldBound {
        seconds,
        max_tilt: HOLD_TILT,
    })
}

/// After a gripper command, this long is not an impact, s: the gripper's
/// travel (about 0.1 s) and the grasp.
pub const GRIPPER_JOLT: f64 = 1.0;

/// A profile that does not match the FCU is said again this often, s.
const MISMATCH_SAY_EVERY: f64 = 10.0;
/// EXTENDED_SYS_STATE comes at 1 Hz: three missed is unknown.
const LANDED_STATE_FRESH: f64 = 3.0;
/// The FCU's heartbeat (1 Hz) counts as lost after this long, s. MAVLink's
/// heartbeat protocol counts a system gone after four or five missed; at
/// 3 s two lost on a 5 % lossy link, plus its latency, were a failsafe
/// (seen in the soak) with every control stream arriving.
pub const FCU_HEARTBEAT_LOST: f64 = 5.0;

pub struct Companion {
    pub(super) cfg: Config,
    pub(super) trajectories: Vec<Trajectory>,
    pub(super) trajectory: Trajectory,
    /// The exact planner's plan of each trajectory (`ik.references =
    /// "planned"`), and the current one's.
    plans: Vec<Option<Arc<Plan>>>,
    plan: Option<Arc<Plan>>,
    pub(super) sup: Supervisor,
    session: FcuSession,
    pub(super) follow: Follow,
    control: Option<ControlLoop>,
    pub(super) last_ee: Option<EeReference>,
    last_flown: Option<Flown>,
    pub(super) joints_ref: [f64; 2],
    /// What the FCU would hold if the companion stopped (`hold_bound`).
    hold: Option<crate::control::HoldBound>,
    pub(super) servo: ServoDriver,
    /// The servos' static deflection, fed forward.
    sag: SagCompensation,
    /// The deflection added to the last move, rad.
    sag_now: [f64; 2],
    /// The z observer's estimate when the gripper closed, N.
    pub(super) weight_at_grab: Option<f64>,
    pub(super) gripper_closed: bool,
    /// When the gripper was last told to move (control clock, s).
    pub(super) gripper_moved_at: f64,
    pause_offset: Option<f64>,
    pending_cfg: Option<Config>,
    params: ParamTable,
    pub(super) targets: super::targets::TargetStream,
    /// The FCU's system id and body position, as last observed.
    pub(super) fcu_system: u8,
    body_now: Vector3<f64>,
    /// The body's yaw at the last lift-off.
    yaw_now: f64,
    /// The body's height at the last lift-off.
    liftoff_z: Option<f64>,
    on_ground: bool,
    last_servo: f64,
    last_log: f64,
    /// The FCU stream rate changed: the shell asks the FCU again.
    pub telemetry_changed: bool,
    /// The FCU's failsafe parameters, checked once per connection.
    param_check: super::fcu_params::ParamCheck,
    /// The FCU reboots already reported (`FcuView::reboots`).
    reboots_seen: u64,
    fcu_link: bool,
    /// When an airborne FCU found with nobody in control was adopted (or
    /// last asked to hold); None on the ground or without a link.
    adopted: Option<f64>,
    /// Our own stalls, not held against the FCU link.
    stall: super::stall::StallWatch,
    /// The servo controller's state as last reported, and when watching began.
    pub(super) servo_up: Option<bool>,
    servo_watch_from: Option<f64>,
    /// When a trusted ground station was last heard (the daemon's clock).
    gcs_heard: Option<f64>,
    gcs_loss: super::gcs_loss::GcsLossWatch,
    /// How old the FCU's position and landed state were at the last
    /// observation, s (a take-off needs both fresh).
    observed_at: f64,
    position_age: f64,
    landed_state_age: f64,
    /// The heartbeat's autopilot does not match the profile (said once).
    mismatch: Option<String>,
    mismatch_said: f64,
    /// The FCU's answers to our commands already reported.
    acks_seen: u64,
}

impl Companion {
    /// `trajectories[0]` is daemon.trajectory, then daemon.trajectories.
    pub fn new(cfg: Config, trajectories: Vec<Trajectory>) -> Self {
        assert!(!trajectories.is_empty(), "at least one trajectory");
        let n = trajectories.len();
        let trajectory = trajectories[cfg.daemon.trajectory_index.min(n - 1)].clone();
        Companion {
            servo: ServoDriver::new(&cfg.servos),
            sag: SagCompensation::from_config(&cfg),
            sag_now: [0.0; 2],
            weight_at_grab: None,
            session: FcuSession::new(cfg.daemon.profile),
            joints_ref: [cfg.ik.initial_theta1, 20f64.to_radians()],
            hold: None,
            plans: vec![None; n],
            plan: None,
            cfg,
            trajectories,
            trajectory,
            sup: Supervisor::default(),
            follow: Follow::Nothing,
            control: None,
            last_ee: None,
            last_flown: None,
            gripper_closed: false,
            gripper_moved_at: f64::NEG_INFINITY,
            pause_offset: None,
            pending_cfg: None,
            params: ParamTable::new(n),
            targets: Default::default(),
            fcu_system: 1,
            body_now: Vector3::zeros(),
            yaw_now: 0.0,
            liftoff_z: None,
            on_ground: false,
            last_servo: f64::NEG_INFINITY,
            last_log: f64::NEG_INFINITY,
            telemetry_changed: false,
            param_check: Default::default(),
            reboots_seen: 0,
            fcu_link: false,
            adopted: None,
            stall: Default::default(),
            servo_up: None,
            servo_watch_from: None,
            gcs_heard: None,
            gcs_loss: Default::default(),
            observed_at: 0.0,
            position_age: f64::INFINITY,
            landed_state_age: f64::INFINITY,
            mismatch: None,
            mismatch_said: f64::NEG_INFINITY,
            acks_seen: 0,
        }
    }

    pub fn config(&self) -> &Config {
        &self.cfg
    }

    pub fn state(&self) -> State {
        self.sup.state()
    }

    pub fn trajectory(&self) -> &Trajectory {
        &self.trajectory
    }

    pub fn transitions(&self) -> &[Transition] {
        &self.sup.transitions
    }

    /// Seconds into the trajectory (0 when not tracking).
    pub fn trajectory_time(&self, t: f64) -> f64 {
        self.follow.trajectory_time(t).unwrap_or(0.0)
    }

    /// Take-off progress for IN_PROGRESS reports (None: unknown, e.g. the
    /// FCU's landing).
    pub fn takeoff_percent(&self, t: f64) -> Option<u8> {
        self.follow.takeoff_percent(t)
    }

    /// The end-effector reference the loops followed last.
    pub fn reference(&self) -> Option<EeReference> {
        self.last_ee
    }

    /// Ticks where the IK at σb,r fell back to the plan.
    pub fn ik_fallbacks(&self) -> u64 {
        self.control.as_ref().map_or(0, |c| c.fallbacks())
    }

    /// The control rate the loops are discretised for, Hz.
    pub fn tick_rate(&self) -> f64 {
        match self.cfg.daemon.tick {
            TickSource::Timer => self.cfg.daemon.rate_hz,
            TickSource::Telemetry => self.cfg.daemon.telemetry_hz,
        }
    }

    /// Read the links' health from the FCU view at `now`; remembers what
    /// commands need (the FCU's id, where the body is, on the ground).
    pub fn observe(&mut self, v: &FcuView, now: f64, servo_alive: bool) -> Status {
        let timeout = self.cfg.daemon.link_timeout.max(0.05);
        self.stall.observe(now);
        let silent = |id| self.stall.silence(v.age(id, now), now);
        // The link is any frame: a stream stalled behind a busy FCU (or a
        // loaded SITL) with its heartbeat and other streams coming is not
        // a lost link; it is a stale stream, said so.
        let newest = self.stall.silence(v.newest_age(now), now);
        let fcu_link = silent(0) < FCU_HEARTBEAT_LOST && newest < timeout;
        // A stream is stale only while other frames still come: when the
        // FCU dies its last ATTITUDE may precede its last frame by a few
        // ms, and that is a lost link, not a stale stream.
        let others_coming = newest < 0.5 * timeout;
        let mut fcu_stream = silent(30) < timeout || !others_coming;
        if self.cfg.daemon.tick == TickSource::Telemetry {
            // Ticks come from HIGHRES_IMU: without it nothing can fly.
            fcu_stream &= silent(105) < timeout || !others_coming;
        }
        self.fcu_system = v.system_id.unwrap_or(1);
        let (position_age, landed_state_age) =
            (silent(LOCAL_POSITION), silent(to_fcu::LANDED_STATE));
        self.observed_at = now;
        self.position_age = position_age;
        self.landed_state_age = landed_state_age;
        self.body_now = v.position;
        self.on_ground = v.landed && !v.armed;
        Status {
            fcu_link,
            fcu_stream,
            servo_link: servo_alive,
            armed: v.armed,
            offboard: self.session.is_offboard(&FcuMode::of(v)),
            landed: v.landed,
            in_air: v.in_air,
        }
    }

    /// Landed and disarmed as the FCU said at the last observation.
    pub fn fcu_on_ground(&self) -> bool {
        self.on_ground
    }

    /// Plan every trajectory with the exact planner (before flight: 0.3 s
    /// per minute of trajectory at 1 kHz), each inside the tilt and thrust
    /// limits; the first that cannot be is the error (name, why). On an
    /// error no plan is kept: the tracker flies every trajectory.
    pub fn plan_trajectories(&mut self) -> Result<(), (String, String)> {
        let r = self.try_plans();
        if r.is_err() {
            self.plans.iter_mut().for_each(|p| *p = None);
        }
        self.plan = self.plans[self.cfg.daemon.trajectory_index.min(self.plans.len() - 1)].clone();
        r
    }

    fn try_plans(&mut self) -> Result<(), (String, String)> {
        for (k, t) in self.trajectories.iter().enumerate() {
            let plan = plan_within_limits(&self.cfg, t).map_err(|why| (t.name.clone(), why))?;
            tracing::info!(trajectory = %t.name, residual = plan.max_residual, iterations = plan.iterations, "trajectory planned");
            self.plans[k] = Some(Arc::new(plan));
        }
        Ok(())
    }

    /// The z observer's latest estimate, N (None before the loops fly).
    pub(crate) fn z_estimate(&self) -> Option<f64> {
        self.last_flown.map(|f| f.dob[2])
    }

    /// The mass the closed gripper holds, kg (0 open): the parameter, or
    /// what the z observer has added since the grab.
    pub fn payload(&self) -> f64 {
        if !self.gripper_closed {
            return 0.0;
        }
        let g = &self.cfg.servos.gripper;
        match g.payload_source {
            crate::config::PayloadSource::Parameter => g.payload_kg,
            crate::config::PayloadSource::Observer => {
                match (self.z_estimate(), self.weight_at_grab) {
                    (Some(w), Some(w0)) => ((w - w0) / self.cfg.environment.gravity)
                        .clamp(0.0, self.cfg.arm.max_payload),
                    _ => 0.0,
                }
            }
        }
    }

    /// The joints where the servos were last told to hold them: the
    /// pulses sent less the sag fed forward (the plan's start before).
    pub fn joints_estimate(&self) -> [f64; 2] {
        match self.servo.commanded_angles() {
            Some(c) => [c[0] - self.sag_now[0], c[1] - self.sag_now[1]],
            None => self.joints_ref,
        }
    }

    /// The move that holds the arm where it is (on shutdown).
    pub fn servo_hold(&self) -> Option<crate::ssc32::Command> {
        self.servo.hold()
    }

    pub fn measurement(&self, v: &FcuView) -> Measurement {
        v.measurement(self.joints_estimate())
    }

    /// One tick: the supervisor's progress, then (on a fresh sample) the
    /// session's stream, the loops, the servos and the log.
    pub fn tick(&mut self, k: &Tick, v: &FcuView, st: &Status, out: &mut Outbox) {
        if let Some(gap) = self.stall.take_report() {
            tracing::warn!(stalled_s = gap, fcu_link = st.fcu_link, state = %self.sup.state(), "the companion itself stalled: the FCU's silence is counted from the resume");
            out.say(
                MavSeverity::MAV_SEVERITY_WARNING,
                &format!("companion stalled {gap:.2} s (not the FCU)"),
            );
        }
        self.watch_servo(k, st.servo_link, out);
        self.watch_gcs(k, st, out);
        self.targets_housekeeping(k.now, out);
        self.check_fcu_params(k.now, v, st.fcu_link, out);
        self.hold = hold_bound(&self.cfg.daemon, v);
        self.adopt_airborne(k.now, v, st, out);
        let progress = Progress {
            takeoff_done: self.follow.takeoff_done(k.t),
            trajectory_done: self
                .follow
                .trajectory_time(k.t)
                .is_some_and(|tt| tt >= self.trajectory.duration() + self.plan_run_out()),
        };
        if let Some(tr) = self.sup.update(k.t, st, progress) {
            self.on_transition(&tr, k.t, out);
        }
        if !k.fresh {
            return;
        }
        let m = self.measurement(v);
        self.check_impact(k, &m, st, out);
        let state = self.sup.state();
        let fcu = FcuMode::of(v);
        let (stream, request) = self.session.step(k.t, state, self.sup.in_control(), &fcu);
        if let Some(r) = request {
            tracing::info!(request = ?r, "asking the FCU");
            out.to_fcu.push(to_fcu::request(self.fcu_system, &r));
        }
        let flown = match stream {
            Stream::Nothing => None,
            Stream::Idle => {
                out.to_fcu.push(to_fcu::idle(self.fcu_system, v.sample_ms));
                None
            }
            Stream::Control if matches!(self.follow, Follow::Ground(_)) => {
                self.lift_off(k, v, &m, out)
            }
            Stream::Control => self.fly(k, &m, v.sample_ms, out),
        };
        self.step_servos(k.t, v, out);
        if k.t - self.last_log >= 0.01 {
            self.last_log = k.t;
            // Empty when not tracking: a plan's lead-in has negative times.
            let traj_t = self.follow.trajectory_time(k.t).unwrap_or(f64::NAN);
            out.log = Some(log::row(k.t, state, traj_t, &m, flown.as_ref()));
        }
    }

    /// Why a take-off cannot start now, if it cannot: the result and the
    /// reason (the FCU's autopilot, its parameters, stale or starved
    /// telemetry).
    pub fn takeoff_blocker(&self, v: &FcuView) -> Option<(MavResult, String)> {
        use MavResult::*;
        if let Some(m) = &self.mismatch {
            return Some((MAV_RESULT_DENIED, m.clone()));
        }
        if self.position_age > POSITION_FRESH {
            let why = match self.position_age {
                age if age.is_finite() => format!("no position ({age:.1} s old)"),
                _ => "no position (never)".to_string(),
            };
            return Some((MAV_RESULT_TEMPORARILY_REJECTED, why));
        }
        if self.landed_state_age > LANDED_STATE_FRESH {
            return Some((
                MAV_RESULT_TEMPORARILY_REJECTED,
                "landed state unknown".into(),
            ));
        }
        let d = &self.cfg.daemon;
        if let Some(why) = self.param_check.not_ready_to_fly(d.profile) {
            return Some((MAV_RESULT_TEMPORARILY_REJECTED, why));
        }
        let watched = self.param_check.is_ok("AMW_ENABLE");
        if d.profile == Profile::Ardupilot && d.require_companion_watch && !watched {
            let why = "no companion watch (AMW_ENABLE)".to_string();
            return Some((MAV_RESULT_TEMPORARILY_REJECTED, why));
        }
        to_fcu::starved(v, self.observed_at).map(|why| (MAV_RESULT_TEMPORARILY_REJECTED, why))
    }

    /// An FCU that refused one of our requests (arm, mode, a stream, a
    /// parameter write) is reported with its reason: the STATUSTEXT it sent
    /// with the refusal (ArduPilot's way, just before the ACK; PX4's
    /// events are not MAVLink text).
    fn report_fcu_refusal(&mut self, v: &FcuView, out: &mut Outbox) {
        use MavResult::*;
        let seen = self.acks_seen;
        self.acks_seen = v.acks;
        for &(_, cmd, result, at) in v.recent_acks.iter().filter(|a| a.0 > seen) {
            if matches!(result, MAV_RESULT_ACCEPTED | MAV_RESULT_IN_PROGRESS) {
                continue;
            }
            let why = v
                .last_text
                .as_ref()
                .filter(|(_, t)| (0.0..=REFUSAL_TEXT_BEFORE).contains(&(at - t)))
                .map_or("", |(t, _)| t.as_str());
            let name = short_command(cmd);
            let res = format!("{result:?}")
                .trim_start_matches("MAV_RESULT_")
                .to_string();
            tracing::warn!(command = ?cmd, result = %res, fcu_says = why, "the FCU refused the companion's request");
            let text = if why.is_empty() {
                format!("FCU refused {name}: {res}")
            } else {
                format!("FCU refused {name}: {why}")
            };
            out.say(MavSeverity::MAV_SEVERITY_WARNING, &text);
        }
    }

    /// The profile against the heartbeat's autopilot: PX4's numbers mean
    /// other modes on ArduPilot (OFFBOARD's is RTL), so a mismatch flies
    /// nothing, and says so (every MISMATCH_SAY_EVERY).
    fn check_autopilot(&mut self, now: f64, v: &FcuView, out: &mut Outbox) {
        let profile = self.cfg.daemon.profile;
        let Some(a) = v.autopilot else { return };
        let mismatch = (a != profile::autopilot(profile)).then(|| {
            let name = match a {
                MavAutopilot::MAV_AUTOPILOT_PX4 => "PX4".to_string(),
                MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA => "ArduPilot".to_string(),
                other => format!("{other:?}"),
            };
            let right = profile::of_autopilot(a).map_or("?", Profile::name);
            let p = profile.name();
            format!("FCU is {name}, profile {p}: set [daemon] profile = \"{right}\" (--profile {right})")
        });
        if let Some(text) = &mismatch {
            if self.mismatch.is_none() {
                tracing::error!(autopilot = ?a, ?profile, "{text}: no take-off (set [daemon] profile)");
            }
            // Again now and then: a ground station may connect later.
            if now - self.mismatch_said >= MISMATCH_SAY_EVERY {
                self.mismatch_said = now;
                out.say(MavSeverity::MAV_SEVERITY_CRITICAL, text);
            }
        }
        self.mismatch = mismatch;
    }

    /// Ask for the FCU's failsafe parameters and report them, once per
    /// connection (an FCU that comes back may have been reconfigured);
    /// set the ones the daemon needs where it may.
    fn check_fcu_params(&mut self, now: f64, v: &FcuView, link: bool, out: &mut Outbox) {
        if link && !self.fcu_link {
            self.param_check = Default::default();
        }
        if v.reboots != self.reboots_seen {
            self.reboots_seen = v.reboots;
            self.on_fcu_reboot(v, out);
        }
        self.fcu_link = link;
        if !link {
            return;
        }
        self.check_autopilot(now, v, out);
        self.report_fcu_refusal(v, out);
        let (ask, found) = self
            .param_check
            .step(now, self.cfg.daemon.profile, &v.params);
        for name in ask {
            out.to_fcu.push(to_fcu::param_read(self.fcu_system, name));
        }
        for f in found {
            let text = f.text();
            if f.is_warning() {
                tracing::warn!(%text, "FCU failsafe parameter");
                out.say(MavSeverity::MAV_SEVERITY_WARNING, &f.short_text());
            } else {
                tracing::info!(%text, "FCU failsafe parameter");
                out.say(MavSeverity::MAV_SEVERITY_INFO, &f.short_text());
            }
            if !self.cfg.daemon.set_fcu_params {
                continue;
            }
            if let Some((name, value)) = self.param_check.fix(now, self.cfg.daemon.profile, &f) {
                tracing::warn!(param = name, to = value, "setting the FCU parameter the daemon needs (set_fcu_params = false to refuse instead)");
                out.say(
                    MavSeverity::MAV_SEVERITY_WARNING,
                    &format!("setting FCU {name}={value}"),
                );
                out.to_fcu
                    .push(to_fcu::param_set_int(self.fcu_system, name, value));
            }
        }
    }

    /// The FCU came up again: at its default stream rates, with whatever
    /// parameters it booted with, disarmed.
    fn on_fcu_reboot(&mut self, v: &FcuView, out: &mut Outbox) {
        let was = f64::from(v.rebooted_at_ms.unwrap_or(0)) * 1e-3;
        let now = f64::from(v.boot_ms.unwrap_or(0)) * 1e-3;
        tracing::warn!(up_s = was, now_s = now, state = %self.sup.state(), "FCU rebooted (its time since boot went back): asking for its streams and parameters again");
        out.say(
            MavSeverity::MAV_SEVERITY_WARNING,
            &format!("FCU rebooted (was up {was:.0} s): streams, params again"),
        );
        self.param_check = Default::default();
        self.telemetry_changed = true;
    }

    /// A vehicle found in the air with nobody in control (this daemon
    /// restarted, or the FCU came back): if it is still in the offboard
    /// mode it flies a dead companion's last setpoint, so it is asked to
    /// hold, again every second until it leaves that mode (a request can be
    /// lost); either way the ground station is told that NAV_LAND lands it.
    fn adopt_airborne(&mut self, now: f64, v: &FcuView, st: &Status, out: &mut Outbox) {
        if !(st.fcu_link && v.armed && v.in_air) {
            self.adopted = None;
            return;
        }
        if self.sup.state() != State::Idle {
            return;
        }
        let first = self.adopted.is_none();
        if first {
            let mode = profile::mode_name(self.cfg.daemon.profile, v.custom_mode);
            if st.offboard {
                tracing::warn!(%mode, "FCU airborne in offboard with nobody in control: asking it to hold");
                out.say(
                    MavSeverity::MAV_SEVERITY_WARNING,
                    "FCU airborne, nobody in control: hold asked",
                );
            } else {
                tracing::info!(%mode, "FCU airborne under its own control: adopted; NAV_LAND lands it");
                out.say(
                    MavSeverity::MAV_SEVERITY_INFO,
                    &format!("FCU airborne in {mode}: NAV_LAND lands"),
                );
            }
        }
        let due = self
            .adopted
            .is_none_or(|a| st.offboard && now - a >= super::session::RETRY);
        if due {
            if st.offboard {
                let hold = FcuRequest::SetMode(profile::hold(self.cfg.daemon.profile));
                out.to_fcu.push(to_fcu::request(self.fcu_system, &hold));
            }
            self.adopted = Some(now);
        }
    }

    /// What the FCU must be asked before the companion stops (SIGTERM,
    /// SIGINT): while it is armed in the offboard mode it would fly our last
    /// setpoint until its offboard-loss timeout. On the ground (a take-off's
    /// ground phase, the thrust ramped) and while landing: the landing mode,
    /// which takes the thrust off and disarms; in the air the configured
    /// failsafe action's (FS_ACTION: hold or land). None once there is
    /// nothing to ask (disarmed, or the FCU in a mode of its own).
    pub fn leave_request(&self, v: &FcuView) -> Option<FcuRequest> {
        if !v.armed || !self.session.is_offboard(&FcuMode::of(v)) {
            return None;
        }
        let p = self.cfg.daemon.profile;
        let land =
            v.landed || self.sup.state() == State::Landing || self.cfg.daemon.failsafe_action == 1;
        Some(FcuRequest::SetMode(if land {
            profile::land(p)
        } else {
            profile::hold(p)
        }))
    }

    /// Servos at their own rate; the start pose until there is a reference.
    fn step_servos(&mut self, t: f64, v: &FcuView, out: &mut Outbox) {
        if t - self.last_servo < 1.0 / self.cfg.daemon.servo_rate_hz {
            return;
        }
        let dt = if self.last_servo.is_finite() {
            t - self.last_servo
        } else {
            0.02
        };
        self.last_servo = t;
        let q = self.measurement(v).q;
        self.sag_now = self.sag.deflection(&q, self.joints_ref, self.payload());
        let cmd = [
            self.joints_ref[0] + self.sag_now[0],
            self.joints_ref[1] + self.sag_now[1],
        ];
        out.servo = Some(self.servo.step(dt, cmd, self.gripper_closed));
    }

    /// One tick of the take-off's ground phase: level and a thrust ramp
    /// until lift-off, then the loops from where the vehicle is.
    fn lift_off(
        &mut self,
        k: &Tick,
        v: &FcuView,
        m: &Measurement,
        out: &mut Outbox,
    ) -> Option<(EeReference, LoopOutput)> {
        let Follow::Ground(l) = &mut self.follow else {
            return None;
        };
        let g = liftoff::Ground {
            z: m.q[2],
            az: m.accel.z,
        };
        match l.step(k.t, &g) {
            liftoff::Step::Ground { throttle } => {
                let sp = self.level(m, throttle);
                if let Some(msg) = to_fcu::setpoint(self.fcu_system, v.sample_ms, &sp) {
                    out.to_fcu.push(msg);
                    out.flew = true;
                }
                None
            }
            liftoff::Step::LiftedOff => {
                tracing::info!(
                    z = m.q[2],
                    vz = m.qd[2],
                    imu_climb = l.imu_climb(),
                    fcu_in_air = v.in_air,
                    "lift-off"
                );
                self.body_now = v.position;
                self.yaw_now = m.q[3];
                self.liftoff_z = Some(m.q[2]);
                self.follow = Follow::Takeoff {
                    path: self.takeoff_path(),
                    t0: None,
                };
                self.control = Some(ControlLoop::new(ControlLoopParams::for_fcu(
                    &self.cfg,
                    self.tick_rate(),
                )));
                self.fly(k, m, v.sample_ms, out)
            }
            liftoff::Step::GaveUp { throttle } => {
                let why = format!("no lift-off at throttle {throttle:.2}");
                tracing::warn!(throttle, "take-off abandoned: no lift-off");
                if let Some(tr) = self.sup.abort_takeoff(k.t, &why) {
                    self.on_transition(&tr, k.t, out);
                }
                None
            }
        }
    }

    /// (max tilt, least lift fraction) for this tick: gentle in the
    /// take-off climb (gentlest near the ground), the configured ones
    /// otherwise.
    fn thrust_limits(&self, z: f64) -> (f64, f64) {
        let own = (
            self.cfg.limits.max_tilt,
            crate::control::thrust_limit::MIN_LIFT_FRACTION,
        );
        match (&self.follow, self.liftoff_z) {
            (Follow::Takeoff { .. }, Some(z0)) => {
                let (tilt, lift) = liftoff::climb_limits(z - z0);
                (tilt.min(own.0), lift.unwrap_or(own.1))
            }
            _ => own,
        }
    }

    /// Level at the measured yaw with `throttle`, as the configured
    /// actuation flies it. Rate mode levels with a proportional attitude
    /// loop: zero body rates alone hold no attitude, and the arm's weight
    /// off the centre rolled the emulated vehicle over during a ramp.
    fn level(&self, m: &Measurement, throttle: f64) -> crate::control::Setpoint {
        use crate::control::Setpoint;
        let (psi, theta, phi) = (m.q[3], m.q[4], m.q[5]);
        match self.cfg.daemon.actuation {
            crate::config::ActuationMode::Rates => {
                let max = self.cfg.daemon.max_body_rate;
                let w = Vector3::new(-phi, -theta, 0.0) * liftoff::LEVEL_GAIN;
                // A non-finite attitude (never from a sane FCU) levels nothing.
                let w = if w.iter().all(|x| x.is_finite()) {
                    w.map(|x| x.clamp(-max, max))
                } else {
                    Vector3::zeros()
                };
                Setpoint::Rates {
                    body_rates: w,
                    throttle: if throttle.is_finite() { throttle } else { 0.0 },
                }
            }
            crate::config::ActuationMode::Attitude => Setpoint::Attitude {
                r: crate::rotation::euler_zyx_to_matrix(
                    if psi.is_finite() { psi } else { 0.0 },
                    0.0,
                    0.0,
                ),
                throttle: if throttle.is_finite() { throttle } else { 0.0 },
            },
        }
    }

    /// The throttle the nominal model hovers at, through the configured
    /// thrust curve.
    fn hover_throttle(&self) -> f64 {
        let d = &self.cfg.daemon;
        let curve = crate::control::ThrustCurve {
            max_thrust: d.thrust_max,
            model_factor: d.thrust_model_factor,
        };
        let nominal = crate::control::NominalModel::from_config(&self.cfg);
        curve.throttle(nominal.gravity * nominal.total_mass())
    }

    /// One tick in the air: the reference, the loop, the setpoint.
    fn fly(
        &mut self,
        k: &Tick,
        m: &Measurement,
        sample_ms: u32,
        out: &mut Outbox,
    ) -> Option<(EeReference, LoopOutput)> {
        let ee = self.follow.sample(k.t, &self.trajectory)?;
        self.last_ee = Some(ee);
        let limits = self.thrust_limits(m.q[2]);
        let lp = self.control.as_mut()?;
        lp.set_thrust_limits(limits.0, limits.1);
        lp.set_hold_bound(self.hold);
        let planned = match (&self.plan, self.follow.trajectory_time(k.t)) {
            (Some(p), Some(tt)) => Some(p.at(tt)),
            _ => None,
        };
        match lp.step_planned(k.dt, &ee, planned.as_ref(), m) {
            Ok(o) => {
                if o.ik_fallback && lp.fallbacks().is_power_of_two() {
                    tracing::warn!(
                        count = lp.fallbacks(),
                        "IK at σb,r outside the joint limits: using the plan"
                    );
                }
                self.joints_ref = o.joints();
                if let Some(msg) = to_fcu::setpoint(self.fcu_system, sample_ms, &o.setpoint) {
                    out.to_fcu.push(msg);
                    out.flew = true;
                }
                self.last_flown = Some(Flown {
                    ee,
                    dob: o.control.disturbance,
                });
                Some((ee, o))
            }
            Err(e) => {
                tracing::error!(error = %e, "the control loop cannot go on");
                let why = match e {
                    LoopError::Ik(_) => "IK failed",
                    LoopError::Reference { .. } => "reference not finite",
                    LoopError::Control(_) => "controller fault",
                };
                self.fault(k.t, why, out);
                None
            }
        }
    }

    /// A fault of ours (the loop cannot go on): FAILSAFE, and the FCU told
    /// to hold (or land, with FS_ACTION = 1) rather than fly our last
    /// setpoint until its offboard-loss timeout.
    pub(super) fn fault(&mut self, t: f64, why: &str, out: &mut Outbox) {
        if let Some(tr) = self.sup.fault(t, why) {
            self.on_transition(&tr, t, out);
            if self.cfg.daemon.failsafe_action == 0 {
                let hold = FcuRequest::SetMode(profile::hold(self.cfg.daemon.profile));
                out.to_fcu.push(to_fcu::request(self.fcu_system, &hold));
            }
        }
    }

    /// An impact in flight: land (the FCU's own landing), do not fight.
    fn check_impact(&mut self, k: &Tick, m: &Measurement, st: &Status, out: &mut Outbox) {
        // Leaving the ground jolts the accelerometer too (PX4 SIH: 3.7 g
        // 0.07 s after a lift-off): not in the climb's first CLEARANCE.
        let leaving = match (&self.follow, self.liftoff_z) {
            (Follow::Takeoff { .. }, Some(z0)) => m.q[2] - z0 < liftoff::CLEARANCE,
            _ => false,
        };
        // A grasp or a release jolts it as well (the SITL: 21 g in the
        // millisecond a 0.2 kg payload is taken at the helix's speed).
        let gripping = (0.0..GRIPPER_JOLT).contains(&(k.t - self.gripper_moved_at));
        let flying = self.sup.in_control()
            && !leaving
            && !gripping
            && !matches!(self.follow, Follow::Ground(_) | Follow::Nothing);
        if !flying {
            return;
        }
        let Some(f) = super::impact::impact(&m.accel, self.cfg.environment.gravity) else {
            return;
        };
        tracing::warn!(specific_force = f, "impact: landing");
        out.say(
            MavSeverity::MAV_SEVERITY_WARNING,
            &format!("impact, {f:.0} m/s2: landing"),
        );
        if let (_, Some(tr)) = self.sup.command(k.t, crate::supervisor::Command::Land, st) {
            self.on_transition(&tr, k.t, out);
        }
    }

    /// The effects of a supervisor transition: what to follow, the loops,
    /// what the FCU is asked.
    pub(super) fn on_transition(&mut self, tr: &Transition, t: f64, out: &mut Outbox) {
        tracing::info!(from = %tr.from, to = %tr.to, why = %tr.why, t, "supervisor");
        let sev = if tr.to == State::Failsafe {
            MavSeverity::MAV_SEVERITY_WARNING
        } else {
            MavSeverity::MAV_SEVERITY_INFO
        };
        out.say(sev, &format!("{} -> {}: {}", tr.from, tr.to, tr.why));
        match tr.to {
            State::TakingOff => {
                self.follow = Follow::Ground(Liftoff::new(self.hover_throttle()));
                self.control = None;
            }
            State::Hovering => {
                if let Some(ee) = self.last_ee {
                    self.follow = Follow::Hold { at: ee.at_rest() };
                }
            }
            State::Tracking => {
                let resumed = (tr.from == State::Holding)
                    .then(|| self.pause_offset.take())
                    .flatten();
                self.follow = match (&self.follow, resumed) {
                    (_, Some(p)) => Follow::Track { t0: t - p },
                    (Follow::Track { t0 }, None) => Follow::Track { t0: *t0 },
                    _ => Follow::Track {
                        t0: t + self.plan_lead_in(),
                    },
                };
            }
            State::Holding => {
                if let (Follow::Track { t0 }, Some(ee)) = (&self.follow, self.last_ee) {
                    self.pause_offset = Some(t - t0);
                    self.follow = Follow::Hold { at: ee.at_rest() };
                }
            }
            State::Landing | State::Failsafe | State::Idle => self.follow = Follow::Nothing,
        }
        let lands = self.cfg.daemon.failsafe_action == 1;
        if let Some(r) = self.session.entered(t, tr.from, tr.to, lands) {
            if tr.to == State::Failsafe {
                tracing::warn!("failsafe action: land");
            }
            out.to_fcu.push(to_fcu::request(self.fcu_system, &r));
        }
    }

    /// A planned flight starts the plan's lead-in early, the end-effector
    /// held at the start (`Plan::lead_in`).
    fn plan_lead_in(&self) -> f64 {
        self.plan.as_ref().map_or(0.0, |p| p.lead_in())
    }

    fn plan_run_out(&self) -> f64 {
        let d = self.trajectory.duration();
        self.plan.as_ref().map_or(0.0, |p| p.run_out(d))
    }

    /// From where the vehicle stands to the trajectory's start.
    fn takeoff_path(&self) -> Trajectory {
        let start = self.trajectory.sample(0.0);
        let tp = crate::tracker::TrackerParams::from_config(&self.cfg);
        let (body_start, yaw_start) = ControlLoop::plan_at_rest(&tp, &start)
            .map(|(_, q)| (Vector3::new(q[0], q[1], q[2]), q[3]))
            .unwrap_or((start.p, self.yaw_now));
        let turn = crate::rotation::wrap_pi(self.yaw_now - yaw_start);
        takeoff_path(
            &start,
            body_start,
            self.body_now,
            turn,
            self.cfg.daemon.takeoff_speed,
        )
    }

    /// A new parameter set: each parameter applies when its declaration
    /// says (crate::params); all of them once on the ground.
    pub fn apply_config(&mut self, new: Config) {
        let phase = match self.sup.state() {
            State::Tracking | State::Holding => FlightPhase::Tracking,
            _ => FlightPhase::Airborne,
        };
        let index = self.cfg.daemon.trajectory_index;
        let changed = self.params.apply(&mut self.cfg, &new, phase);
        if !changed.is_empty() {
            tracing::info!(?changed, "parameters applied");
        }
        if let Some(c) = self.control.as_mut() {
            c.retune(&self.cfg.control);
        }
        self.servo.set_gripper(&self.cfg.servos.gripper);
        let i = self.cfg.daemon.trajectory_index;
        if i != index {
            self.trajectory = self.trajectories[i].clone();
            self.plan = self.plans[i].clone();
            tracing::info!(index = i, trajectory = %self.trajectory.name, "trajectory selected");
        }
        self.pending_cfg = Some(new);
    }

    /// On the ground (supervisor idle, FCU landed and disarmed): the
    /// parameters that wait for it. Returns whether the config changed.
    pub fn on_ground_housekeeping(&mut self) -> bool {
        if !(self.sup.state() == State::Idle && self.on_ground) {
            return false;
        }
        let Some(new) = self.pending_cfg.take() else {
            return false;
        };
        if format!("{:?}", new.servos) != format!("{:?}", self.cfg.servos) {
            let manual = self.servo.manual_gripper_us;
            self.servo = ServoDriver::new(&new.servos);
            self.servo.manual_gripper_us = manual;
        }
        if new.daemon.telemetry_hz != self.cfg.daemon.telemetry_hz {
            self.telemetry_changed = true;
        }
        self.sag = SagCompensation::from_config(&new);
        let replan = planning_inputs(&new) != planning_inputs(&self.cfg);
        self.cfg = new;
        self.trajectory = self.trajectories[self.cfg.daemon.trajectory_index].clone();
        if replan {
            self.replan();
        }
        self.plan = self.plans[self.cfg.daemon.trajectory_index].clone();
        true
    }

    /// The plans again for a new model or limits (on the ground, so the
    /// tick this takes does no harm); if they fail, the tracker flies.
    fn replan(&mut self) {
        self.plans.iter_mut().for_each(|p| *p = None);
        if self.cfg.ik.references != crate::config::References::Planned {
            return;
        }
        if let Err((name, why)) = self.plan_trajectories() {
            tracing::error!(trajectory = %name, why = %why, "cannot plan with the new parameters: the quasi-static tracker flies every trajectory");
        }
    }

    /// What the telemetry reports now.
    pub fn telemetry_sample(
        &self,
        v: &FcuView,
        time_boot_ms: u32,
        timing: LoopTiming,
    ) -> telemetry::Sample {
        telemetry::Sample {
            time_boot_ms,
            m: self.measurement(v),
            reference: self.last_flown.map(|f| f.ee),
            dob: self.last_flown.map(|f| f.dob),
            joints_cmd: self.joints_ref,
            joints_est: self.joints_estimate(),
            gripper_closed: self.gripper_closed,
            state: self.sup.state(),
            timing,
            ik_fallbacks: self.ik_fallbacks(),
            servo_ok: self.servo_up == Some(true),
            servo_polls: Default::default(),
        }
    }

    /// When a trusted ground station was last heard (the daemon's clock);
    /// the shell tells before each tick.
    pub fn set_gcs_heard(&mut self, at: Option<f64>) {
        self.gcs_heard = at;
    }

    /// No ground station heard for GCS_LOSS_T while flying: the configured
    /// action, once per loss.
    fn watch_gcs(&mut self, k: &Tick, st: &Status, out: &mut Outbox) {
        use super::gcs_loss::Action;
        let d = &self.cfg.daemon;
        let (timeout, action) = (d.gcs_loss_timeout, Action::from_code(d.gcs_loss_action));
        let silent = self.gcs_heard.map(|h| self.stall.silence(k.now - h, k.now));
        let flying = self.sup.state().streams();
        let Some(act) = self.gcs_loss.judge(silent, timeout, flying, action) else {
            return;
        };
        let command = match act {
            Action::CarryOn => {
                tracing::warn!(
                    silent_s = silent,
                    "ground station lost: carrying on (GCS_LOSS_ACT 0)"
                );
                return;
            }
            Action::Hold if self.sup.state() == State::Tracking => {
                crate::supervisor::Command::Pause
            }
            Action::Hold => {
                tracing::warn!(silent_s = silent, state = %self.sup.state(), "ground station lost: holding where it is");
                return;
            }
            Action::Land => crate::supervisor::Command::Land,
        };
        tracing::warn!(silent_s = silent, action = ?act, "ground station lost");
        out.say(
            MavSeverity::MAV_SEVERITY_WARNING,
            &format!("ground station lost {timeout:.0} s: {act:?}"),
        );
        if let (_, Some(tr)) = self.sup.command(k.t, command, st) {
            self.on_transition(&tr, k.t, out);
        }
    }

    /// Say when the servo controller stops or starts answering (not in the
    /// first seconds, while its port opens and the first poll is answered).
    fn watch_servo(&mut self, k: &Tick, up: bool, out: &mut Outbox) {
        let now = k.now;
        let first = *self.servo_watch_from.get_or_insert(now);
        match (self.servo_up, up) {
            (Some(true), false) => {
                // A streamed target's path stops where it is.
                if let Follow::Live { path } = &self.follow {
                    self.follow = Follow::Hold {
                        at: path.sample(k.t).at_rest(),
                    };
                }
                tracing::warn!(state = %self.sup.state(), "servo controller silent: the arm's commands wait, the track is held");
                out.say(
                    MavSeverity::MAV_SEVERITY_CRITICAL,
                    "servo controller silent: arm degraded",
                );
            }
            (None, false) if now - first >= 3.0 => {
                tracing::warn!("servo controller not answering: no take-off until it does");
                out.say(
                    MavSeverity::MAV_SEVERITY_WARNING,
                    "servo controller not answering",
                );
            }
            (Some(false), true) => {
                tracing::info!("servo controller answering again");
                out.say(
                    MavSeverity::MAV_SEVERITY_NOTICE,
                    "servo controller answering again",
                );
            }
            (None, true) => tracing::info!("servo controller answering"),
            _ => return,
        }
        self.servo_up = Some(up);
    }
}

/// What the plans depend on: the model, the limits and the choice.
fn planning_inputs(c: &Config) -> String {
    format!(
        "{:?} {:?} {} {}",
        c.ik.references,
        crate::tracker::TrackerParams::from_config(c),
        c.limits.max_tilt,
        c.vehicle.max_rotor_thrust
    )
}

/// The exact plan of a trajectory, if there is one inside the tilt and
/// thrust limits (else why not).
pub fn plan_within_limits(cfg: &Config, t: &Trajectory) -> Result<crate::planner::Plan, String> {
    let p = crate::tracker::TrackerParams::from_config(cfg);
    let limits = crate::dry_run::FlightLimits {
        max_tilt: cfg.limits.max_tilt,
        max_thrust: 4.0 * cfg.vehicle.max_rotor_thrust,
    };
    let plan = crate::planner::plan(t, &p, &PlanOptions::default()).map_err(|e| e.to_string())?;
    if !crate::planner::within(&plan, &p, &limits) {
        return Err(format!(
            "its plan tilts {:.1}° (limit {:.1}°) and needs {:.1} N (limit {:.1} N)",
            crate::planner::max_tilt(&plan).to_degrees(),
            limits.max_tilt.to_degrees(),
            crate::planner::max_thrust(&plan, p.body_mass),
            limits.max_thrust
        ));
    }
    Ok(plan)
}

#[cfg(test)]
mod tests;
