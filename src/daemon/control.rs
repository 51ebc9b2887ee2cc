//! The control tick: supervisor, references, the DOb loops in rate (or
//! attitude) mode, setpoints to the FCU, joint targets to the servos.

use super::telemetry;
use super::{resolve, CommandRequest, Options, Shared, TargetUpdate};
use aeromanip::config::{ActuationMode, Config, GainsFile, Profile, TickSource};
use aeromanip::control::{
    Actuation, Controller, ControllerParams, Measurement, MixerParams, NominalModel, RateMode,
    ReferenceGenerator, SigmaForm, ThrustCurve,
};
use aeromanip::frames;
use aeromanip::kinematics::Q8;
use aeromanip::mav::retry::{CommandKey, RetryFilter};
use aeromanip::mav::{status_text, MavMessage, Px4Mode, AUTOPILOT_COMPONENT};
use aeromanip::rotation::{euler_zyx_to_matrix, matrix_to_euler_zyx, matrix_to_quaternion};
use aeromanip::servo::ServoDriver;
use aeromanip::supervisor::{
    Command as SupCmd, Decision, Progress, State, Status, Supervisor, Transition,
};
use aeromanip::tracker::TrackerParams;
use aeromanip::trajectory::live_target::{TargetLimits, TargetPath};
use aeromanip::trajectory::{
    load_trajectory, EeReference, OrientationPath, PositionPath, PositionWaypoints, Trajectory,
};
use anyhow::{Context, Result};
use mavlink::dialects::common::*;
use nalgebra::Vector3;
use std::io::Write;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};
use tokio::sync::{mpsc, watch};

/// What the control task publishes each tick.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Snapshot {
    pub state: State,
    /// Seconds into the trajectory while tracking.
    pub trajectory_time: f64,
    pub trajectory_duration: f64,
    /// The FCU's clock, s.
    pub time: f64,
    pub ticks: u64,
    pub overruns: u64,
    pub fcu_system: Option<u8>,
    pub servo_alive: bool,
    /// The FCU's view: armed, and landed.
    pub fcu_armed: bool,
    pub fcu_landed: bool,
}

impl Snapshot {
    /// On the ground for parameters and manual servo moves: the supervisor
    /// idle and the FCU landed and disarmed (a pilot may fly without us).
    pub fn on_ground(&self) -> bool {
        self.state == State::Idle && self.fcu_landed && !self.fcu_armed
    }
}

impl Default for Snapshot {
    fn default() -> Self {
        Snapshot {
            state: State::Idle,
            trajectory_time: 0.0,
            trajectory_duration: 0.0,
            time: 0.0,
            ticks: 0,
            overruns: 0,
            fcu_system: None,
            servo_alive: false,
            fcu_armed: false,
            fcu_landed: false,
        }
    }
}

/// Which reference the loops follow.
enum Phase {
    /// Nothing to fly (on the ground, landing, failsafe).
    None,
    /// The climb from where the vehicle stood to the trajectory's start.
    Takeoff {
        path: Trajectory,
        t0: Option<f64>,
    },
    /// Hold one pose (hover at the start or end, pause).
    Hold {
        at: EeReference,
    },
    Track {
        t0: f64,
    },
    /// Towards (then at) a streamed end-effector target.
    Live {
        path: Box<TargetPath>,
    },
}

/// A command answered IN_PROGRESS whose final result is still to come.
struct LongOp {
    command: MavCmd,
    key: CommandKey,
    from: (u8, u8),
    reply: Option<tokio::sync::oneshot::Sender<MavResult>>,
    /// When progress was last reported: wall clock and control clock.
    last_report: f64,
    last_report_t: f64,
}

/// Tick timing over the last telemetry period.
#[derive(Default)]
struct TickStats {
    ticks: u64,
    sum_s: f64,
    max_s: f64,
    latency_n: u64,
    latency_sum: f64,
    latency_max: f64,
}

/// Streamed targets older than this no longer count as a stream.
const TARGET_STREAM_TIMEOUT: f64 = 1.0;
/// Angular limits of paths to streamed targets.
const TARGET_RATE: f64 = 0.5;
const TARGET_ANGULAR_ACCEL: f64 = 1.0;
/// Streamed targets must keep the body this high, m.
const MIN_BODY_HEIGHT: f64 = 0.5;
/// A retry later than this after the original is a new command.
const RETRY_WINDOW: f64 = 5.0;

pub struct ControlTask {
    cfg: Config,
    shared: Arc<Shared>,
    to_fcu: mpsc::Sender<MavMessage>,
    to_gcs: mpsc::Sender<MavMessage>,
    servo_tx: std::sync::mpsc::Sender<aeromanip::ssc32::Command>,
    servo_alive: Arc<AtomicBool>,
    state_tx: watch::Sender<Snapshot>,
    cfg_rx: watch::Receiver<Config>,
    /// A parameter change that waits for the ground.
    pending_cfg: Option<Config>,
    params_tx: mpsc::Sender<super::ParamRequest>,
    trajectories: Vec<Trajectory>,
    trajectory: Trajectory,
    retries: RetryFilter<MavResult>,
    long_op: Option<LongOp>,
    /// When the last streamed target came (wall clock).
    last_target: Option<f64>,
    last_target_refused: Option<f64>,
    last_telemetry: f64,
    last_out: Option<(EeReference, [f64; 8])>,
    tick_stats: TickStats,
    telemetry_dirty: bool,
    /// Messages a command asked for, sent after its ACK.
    after_ack: Vec<MavMessage>,
    /// A USER_1 waiting for the parameter service.
    param_done: Option<tokio::sync::oneshot::Receiver<bool>>,
    param_op: Option<LongOp>,
    sup: Supervisor,
    phase: Phase,
    refgen: Option<ReferenceGenerator>,
    controller: Option<Controller>,
    sigma_r: Option<[f64; 2]>,
    last_ee: Option<EeReference>,
    joints_ref: [f64; 2],
    servo: ServoDriver,
    gripper_closed: bool,
    log: Option<std::io::BufWriter<std::fs::File>>,
    streaming_since: Option<f64>,
    last_request: f64,
    last_interval_request: f64,
    pause_offset: Option<f64>,
    started: Instant,
}

impl ControlTask {
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        cfg: Config,
        opts: &Options,
        shared: Arc<Shared>,
        to_fcu: mpsc::Sender<MavMessage>,
        to_gcs: mpsc::Sender<MavMessage>,
        servo_tx: std::sync::mpsc::Sender<aeromanip::ssc32::Command>,
        servo_alive: Arc<AtomicBool>,
        state_tx: watch::Sender<Snapshot>,
        cfg_rx: watch::Receiver<Config>,
        params_tx: mpsc::Sender<super::ParamRequest>,
    ) -> Result<Self> {
        let d = &cfg.daemon;
        let gains =
            GainsFile::from_file(&resolve(&opts.config_dir, &d.gains)).context("daemon.gains")?;
        let mut trajectories = vec![load_trajectory(&resolve(&opts.config_dir, &d.trajectory))
            .context("daemon.trajectory")?];
        for (i, t) in d.trajectories.iter().enumerate() {
            trajectories.push(
                load_trajectory(&resolve(&opts.config_dir, t))
                    .with_context(|| format!("daemon.trajectories[{i}]"))?,
            );
        }
        let trajectory = trajectories[d.trajectory_index.min(trajectories.len() - 1)].clone();
        std::fs::create_dir_all(&opts.log_dir)
            .with_context(|| format!("{}: cannot create", opts.log_dir.display()))?;
        let path = opts.log_dir.join("daemon.csv");
        let mut log = std::io::BufWriter::new(
            std::fs::File::create(&path)
                .with_context(|| format!("{}: cannot create", path.display()))?,
        );
        writeln!(
            log,
            "t,state,traj_t,xe_ref,ye_ref,ze_ref,psie_ref,thetae_ref,phie_ref,x,y,z,psi,theta,phi,th1,th2,x_r,y_r,z_r,psi_r,th1_r,th2_r,theta_r,phi_r,throttle,p_cmd,q_cmd,r_cmd,dob_x,dob_y,dob_z,dob_psi,dob_theta,dob_phi"
        )?;
        tracing::info!(trajectory = %trajectory.name, duration = trajectory.duration(), gains = %gains.name, log = %path.display(), "control task ready");
        let joints_ref = [cfg.ik.initial_theta1, 20f64.to_radians()];
        Ok(ControlTask {
            servo: ServoDriver::new(&cfg.servos),
            cfg,
            shared,
            to_fcu,
            to_gcs,
            servo_tx,
            servo_alive,
            state_tx,
            cfg_rx,
            pending_cfg: None,
            params_tx,
            trajectories,
            trajectory,
            retries: RetryFilter::new(RETRY_WINDOW),
            long_op: None,
            last_target: None,
            last_target_refused: None,
            last_telemetry: f64::NEG_INFINITY,
            last_out: None,
            tick_stats: TickStats::default(),
            telemetry_dirty: false,
            after_ack: Vec::new(),
            param_done: None,
            param_op: None,
            sup: Supervisor::default(),
            phase: Phase::None,
            refgen: None,
            controller: None,
            sigma_r: None,
            last_ee: None,
            joints_ref,
            gripper_closed: false,
            log: Some(log),
            streaming_since: None,
            last_request: f64::NEG_INFINITY,
            last_interval_request: f64::NEG_INFINITY,
            pause_offset: None,
            started: Instant::now(),
        })
    }

    fn fcu_target(&self) -> u8 {
        self.shared.view.lock().unwrap().system_id.unwrap_or(1)
    }

    async fn to_gcs(&self, m: MavMessage) {
        let _ = self.to_gcs.try_send(m);
    }

    async fn say(&self, severity: MavSeverity, text: &str) {
        self.to_gcs(status_text(severity, text)).await;
    }

    async fn fcu_command(&self, command: MavCmd, p: [f32; 7]) {
        let m = MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
            param1: p[0],
            param2: p[1],
            param3: p[2],
            param4: p[3],
            param5: p[4],
            param6: p[5],
            param7: p[6],
            command,
            target_system: self.fcu_target(),
            target_component: AUTOPILOT_COMPONENT,
            confirmation: 0,
        });
        let _ = self.to_fcu.send(m).await;
    }

    async fn send_land(&self) {
        let (main, sub) = match self.cfg.daemon.profile {
            Profile::Px4 => Px4Mode::AutoLand.main_sub(),
            Profile::Ardupilot => (9.0, 0.0), // LAND
        };
        self.fcu_command(
            MavCmd::MAV_CMD_DO_SET_MODE,
            [1.0, main, sub, 0.0, 0.0, 0.0, 0.0],
        )
        .await;
    }

    fn offboard_mode(&self) -> (f32, f32) {
        match self.cfg.daemon.profile {
            Profile::Px4 => Px4Mode::Offboard.main_sub(),
            Profile::Ardupilot => (20.0, 0.0), // GUIDED_NOGPS
        }
    }

    fn is_offboard(&self, custom_mode: u32, mode: Px4Mode) -> bool {
        match self.cfg.daemon.profile {
            Profile::Px4 => mode == Px4Mode::Offboard,
            Profile::Ardupilot => custom_mode == 20,
        }
    }

    fn new_loops(&mut self) {
        let c = &self.cfg;
        let d = &c.daemon;
        let mut tp = TrackerParams::from_config(c);
        tp.dt = 1.0 / self.tick_rate();
        self.refgen = Some(ReferenceGenerator::new(tp));
        let actuation = match d.actuation {
            ActuationMode::Rates | ActuationMode::Attitude => Actuation::Rates(RateMode {
                rate_bandwidth: d.rate_bandwidth,
                max_rate: d.max_body_rate,
                curve: ThrustCurve {
                    max_thrust: d.thrust_max,
                    model_factor: d.thrust_model_factor,
                },
            }),
        };
        self.controller = Some(Controller::new(ControllerParams {
            gains: c.control.clone(),
            sigma_form: SigmaForm::Exact,
            use_dob: true,
            nominal: NominalModel::from_config(c),
            mixer: MixerParams::from_config(c),
            actuation,
        }));
        self.sigma_r = None;
    }

    fn tick_rate(&self) -> f64 {
        match self.cfg.daemon.tick {
            TickSource::Timer => self.cfg.daemon.rate_hz,
            TickSource::Telemetry => self.cfg.daemon.telemetry_hz,
        }
    }

    async fn on_transition(&mut self, tr: &Transition, t: f64) {
        tracing::info!(from = %tr.from, to = %tr.to, why = %tr.why, t, "supervisor");
        let sev = if tr.to == State::Failsafe {
            MavSeverity::MAV_SEVERITY_WARNING
        } else {
            MavSeverity::MAV_SEVERITY_INFO
        };
        self.say(sev, &format!("{} -> {}: {}", tr.from, tr.to, tr.why))
            .await;
        match tr.to {
            State::TakingOff => {
                self.phase = Phase::Takeoff {
                    path: self.takeoff_path(),
                    t0: None,
                };
                self.streaming_since = None;
                self.new_loops();
            }
            State::Hovering => {
                if let Some(ee) = self.last_ee {
                    self.phase = Phase::Hold { at: still(&ee) };
                }
            }
            State::Tracking => {
                self.phase = match self.phase {
                    Phase::Track { t0 } => Phase::Track { t0 },
                    _ => Phase::Track { t0: t },
                };
                if tr.from == State::Holding {
                    if let Some(p) = self.pause_offset.take() {
                        self.phase = Phase::Track { t0: t - p };
                    }
                }
            }
            State::Holding => {
                if let (Phase::Track { t0 }, Some(ee)) = (&self.phase, self.last_ee) {
                    self.pause_offset = Some(t - t0);
                    self.phase = Phase::Hold { at: still(&ee) };
                }
            }
            State::Landing => {
                self.phase = Phase::None;
                let (main, sub) = Px4Mode::AutoLand.main_sub();
                self.fcu_command(
                    MavCmd::MAV_CMD_DO_SET_MODE,
                    [1.0, main, sub, 0.0, 0.0, 0.0, 0.0],
                )
                .await;
            }
            State::Failsafe => {
                self.phase = Phase::None;
                if self.cfg.daemon.failsafe_action == 1 {
                    tracing::warn!("failsafe action: land");
                    self.send_land().await;
                }
            }
            State::Idle => {
                self.phase = Phase::None;
            }
        }
    }
}

/// The same pose, at rest.
fn still(e: &EeReference) -> EeReference {
    EeReference {
        p: e.p,
        v: Vector3::zeros(),
        a: Vector3::zeros(),
        r: e.r,
        w: Vector3::zeros(),
        wd: Vector3::zeros(),
    }
}

impl ControlTask {
    /// From where the vehicle stands to the trajectory's start: the
    /// end-effector climbs on a quintic with the start's orientation.
    fn takeoff_path(&self) -> Trajectory {
        let start = self.trajectory.sample(0.0);
        let mut rg = ReferenceGenerator::new(TrackerParams::from_config(&self.cfg));
        let body_start = rg
            .step(&start, None)
            .map(|(_, p)| Vector3::new(p.q[0], p.q[1], p.q[2]))
            .unwrap_or(start.p);
        let body_now = self.shared.view.lock().unwrap().position;
        let from = start.p + (body_now - body_start);
        let dist = (start.p - from).norm();
        let duration = (dist / self.cfg.daemon.takeoff_speed * 1.875).max(3.0);
        Trajectory {
            name: "takeoff".into(),
            base_duration: duration,
            position: PositionPath::Waypoints(PositionWaypoints::new(
                vec![from, start.p],
                vec![duration],
                0.0,
            )),
            orientation: OrientationPath::Fixed(start.r),
            speed: 1.0,
        }
    }

    fn measurement(&self) -> (Measurement, u32, f64) {
        let v = self.shared.view.lock().unwrap();
        let joints = self.servo.commanded_angles().unwrap_or(self.joints_ref);
        let [psi, theta, phi] = v.euler;
        let w = aeromanip::control::mixer::euler_to_body_rates(theta, phi);
        let eta_d = w.lu().solve(&v.body_rates).unwrap_or_else(Vector3::zeros);
        let q = Q8::from([
            v.position.x,
            v.position.y,
            v.position.z,
            psi,
            theta,
            phi,
            joints[0],
            joints[1],
        ]);
        let qd = Q8::from([
            v.velocity.x,
            v.velocity.y,
            v.velocity.z,
            eta_d.x,
            eta_d.y,
            eta_d.z,
            0.0,
            0.0,
        ]);
        (
            Measurement {
                q,
                qd,
                accel: v.accel,
            },
            v.sample_ms,
            v.sample_time,
        )
    }

    fn status(&self) -> (Status, u32, Px4Mode, Option<u8>) {
        let v = self.shared.view.lock().unwrap();
        let now = Instant::now();
        let timeout = self.cfg.daemon.link_timeout;
        let mut fcu_link = v.age(0, now) < 3.0 && v.age(30, now) < timeout.max(0.05);
        if self.cfg.daemon.tick == TickSource::Telemetry {
            // Ticks come from HIGHRES_IMU: without it nothing can fly.
            fcu_link &= v.age(105, now) < timeout.max(0.05);
        }
        let s = Status {
            fcu_link,
            servo_link: self.servo_alive.load(Ordering::Relaxed),
            armed: v.armed,
            offboard: self.is_offboard(v.custom_mode, v.mode),
            landed: v.landed,
        };
        (s, v.custom_mode, v.mode, v.system_id)
    }

    async fn request_telemetry(&self) {
        let us = (1e6 / self.cfg.daemon.telemetry_hz) as f32;
        for id in [30.0, 32.0, 105.0] {
            self.fcu_command(
                MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL,
                [id, us, 0.0, 0.0, 0.0, 0.0, 0.0],
            )
            .await;
        }
    }

    async fn ack(&self, command: MavCmd, result: MavResult, progress: u8, to: (u8, u8)) {
        let ack = MavMessage::COMMAND_ACK(COMMAND_ACK_DATA {
            command,
            result,
            progress,
            result_param2: 0,
            target_system: to.0,
            target_component: to.1,
        });
        self.to_gcs(ack).await;
    }

    async fn refuse(&self, command: MavCmd, result: MavResult, why: &str) -> MavResult {
        let word = match result {
            MavResult::MAV_RESULT_TEMPORARILY_REJECTED => "rejected",
            MavResult::MAV_RESULT_UNSUPPORTED => "unsupported",
            MavResult::MAV_RESULT_FAILED => "failed",
            _ => "denied",
        };
        tracing::warn!(command = ?command, %why, "command {word}");
        self.say(
            MavSeverity::MAV_SEVERITY_WARNING,
            &format!("{} {word}: {why}", short(command)),
        )
        .await;
        result
    }

    async fn handle_command(&mut self, req: CommandRequest, t: f64, st: &Status) {
        let c = req.cmd.clone();
        let params = [
            c.param1, c.param2, c.param3, c.param4, c.param5, c.param6, c.param7,
        ];
        let key = CommandKey::new(req.from, c.command as u32, params);
        let wall = self.started.elapsed().as_secs_f64();
        let confirmation = (!req.int).then_some(c.confirmation);
        // REQUEST_MESSAGE is idempotent: a retry means the message was lost too.
        let idempotent = c.command == MavCmd::MAV_CMD_REQUEST_MESSAGE;
        let retry = if idempotent {
            None
        } else {
            self.retries.retry_of(&key, confirmation, wall)
        };
        if let Some(r) = retry {
            tracing::info!(command = ?c.command, confirmation = c.confirmation, result = ?r, "retry of a command already handled: answered, not run again");
            self.ack(c.command, r, 0, req.from).await;
            if let Some(tx) = req.reply {
                let _ = tx.send(r);
            }
            return;
        }
        let result = self.execute(&c, t, st, req.from).await;
        // Busy or failed: a retry should run it again.
        if !matches!(
            result,
            MavResult::MAV_RESULT_TEMPORARILY_REJECTED | MavResult::MAV_RESULT_FAILED
        ) {
            self.retries.record(key, confirmation, wall, result);
        }
        self.ack(c.command, result, 0, req.from).await;
        for m in std::mem::take(&mut self.after_ack) {
            self.to_gcs(m).await;
        }
        if result == MavResult::MAV_RESULT_IN_PROGRESS && c.command == MavCmd::MAV_CMD_USER_1 {
            // Its own slot: a selection never cancels a take-off or a landing.
            self.param_op = Some(LongOp {
                command: c.command,
                key,
                from: req.from,
                reply: req.reply,
                last_report: wall,
                last_report_t: t,
            });
        } else if result == MavResult::MAV_RESULT_IN_PROGRESS {
            if let Some(old) = self.long_op.take() {
                // A new long operation supersedes the running one.
                self.finish(old, MavResult::MAV_RESULT_CANCELLED).await;
            }
            self.long_op = Some(LongOp {
                command: c.command,
                key,
                from: req.from,
                reply: req.reply,
                last_report: wall,
                last_report_t: t,
            });
        } else if let Some(r) = req.reply {
            let _ = r.send(result);
        }
    }

    async fn finish(&mut self, op: LongOp, result: MavResult) {
        tracing::info!(command = ?op.command, ?result, "command finished");
        self.retries.update(&op.key, result);
        self.ack(op.command, result, 100, op.from).await;
        if let Some(r) = op.reply {
            let _ = r.send(result);
        }
    }

    /// IN_PROGRESS reports once a second, then the final result.
    async fn progress_long_op(&mut self, t: f64) {
        if self.param_op.is_some() {
            let outcome = match self.param_done.as_mut().map(|r| r.try_recv()) {
                Some(Ok(true)) => Some(MavResult::MAV_RESULT_ACCEPTED),
                Some(Ok(false)) => Some(MavResult::MAV_RESULT_DENIED),
                Some(Err(tokio::sync::oneshot::error::TryRecvError::Empty)) => None,
                _ => Some(MavResult::MAV_RESULT_FAILED),
            };
            if let Some(r) = outcome {
                if let Some(op) = self.param_op.take() {
                    self.param_done = None;
                    self.finish(op, r).await;
                }
            }
        }
        let Some(op) = &self.long_op else { return };
        let state = self.sup.state();
        let outcome = match op.command {
            MavCmd::MAV_CMD_NAV_TAKEOFF => match state {
                State::TakingOff => None,
                State::Hovering | State::Tracking | State::Holding => {
                    Some(MavResult::MAV_RESULT_ACCEPTED)
                }
                _ => Some(MavResult::MAV_RESULT_FAILED),
            },
            _ => match state {
                State::Landing => None,
                State::Idle => Some(MavResult::MAV_RESULT_ACCEPTED),
                _ => Some(MavResult::MAV_RESULT_FAILED),
            },
        };
        let wall = self.started.elapsed().as_secs_f64();
        match outcome {
            Some(r) => {
                let op = self.long_op.take().unwrap();
                self.finish(op, r).await;
            }
            // Every second of wall time, so a ground station knows the
            // command lives, and every second of flight, so a lockstep run
            // reports as a real-time one does however fast it goes.
            None if wall - op.last_report >= 1.0 || t - op.last_report_t >= 1.0 => {
                let progress = match &self.phase {
                    Phase::Takeoff { path, t0: Some(t0) } => {
                        (100.0 * (t - t0) / path.duration()).clamp(0.0, 99.0) as u8
                    }
                    Phase::Takeoff { .. } => 0,
                    // Landing is the FCU's: how far is not known here.
                    _ => u8::MAX,
                };
                let (command, from) = (op.command, op.from);
                if let Some(op) = self.long_op.as_mut() {
                    op.last_report = wall;
                    op.last_report_t = t;
                }
                self.ack(command, MavResult::MAV_RESULT_IN_PROGRESS, progress, from)
                    .await;
            }
            None => {}
        }
    }

    async fn execute(
        &mut self,
        c: &COMMAND_LONG_DATA,
        t: f64,
        st: &Status,
        from: (u8, u8),
    ) -> MavResult {
        use MavCmd::*;
        let sup_cmd = match c.command {
            MAV_CMD_NAV_TAKEOFF => SupCmd::Takeoff,
            MAV_CMD_MISSION_START => {
                if let Some(why) = self.away_from_start() {
                    return self
                        .refuse(c.command, MavResult::MAV_RESULT_DENIED, &why)
                        .await;
                }
                SupCmd::Start
            }
            MAV_CMD_DO_PAUSE_CONTINUE => {
                if c.param1 < 0.5 {
                    SupCmd::Pause
                } else {
                    SupCmd::Resume
                }
            }
            MAV_CMD_NAV_LAND => SupCmd::Land,
            MAV_CMD_DO_GRIPPER => SupCmd::Gripper(c.param2 >= 0.5),
            MAV_CMD_DO_SET_SERVO => return self.set_servo(c).await,
            MAV_CMD_USER_1 => return self.select_trajectory(c, from).await,
            MAV_CMD_REQUEST_MESSAGE => return self.request_message(c).await,
            _ => {
                self.say(
                    MavSeverity::MAV_SEVERITY_INFO,
                    &format!("{} unsupported by companion", short(c.command)),
                )
                .await;
                return MavResult::MAV_RESULT_UNSUPPORTED;
            }
        };
        let (decision, tr) = self.sup.command(t, sup_cmd, st);
        if let (Decision::Accepted, SupCmd::Gripper(closed)) = (&decision, sup_cmd) {
            self.gripper_closed = closed;
            self.servo.manual_gripper_us = None;
            tracing::info!(closed, "gripper");
        }
        if let Some(tr) = tr {
            self.on_transition(&tr, t).await;
        }
        match decision {
            Decision::Accepted => match sup_cmd {
                SupCmd::Takeoff | SupCmd::Land => MavResult::MAV_RESULT_IN_PROGRESS,
                _ => MavResult::MAV_RESULT_ACCEPTED,
            },
            Decision::Denied(why) => {
                self.refuse(c.command, MavResult::MAV_RESULT_DENIED, &why)
                    .await
            }
            Decision::TemporarilyRejected(why) => {
                self.refuse(c.command, MavResult::MAV_RESULT_TEMPORARILY_REJECTED, &why)
                    .await
            }
        }
    }

    /// Why MISSION_START would jump: the vehicle was moved off the
    /// trajectory's start by streamed targets (or it ended elsewhere).
    fn away_from_start(&self) -> Option<String> {
        if self.sup.state() != State::Hovering {
            return None;
        }
        let at = self.last_ee?;
        let start = self.trajectory.sample(0.0);
        let d = (at.p - start.p).norm();
        let a = aeromanip::rotation::rotation_angle_between(&at.r, &start.r);
        (d > 0.02 || a > 1f64.to_radians()).then(|| {
            format!(
                "{d:.2} m, {:.0} deg from the start: stream a target there",
                a.to_degrees()
            )
        })
    }

    /// MAV_CMD_DO_SET_SERVO: param1 the SSC-32 channel, param2 the pulse, µs.
    async fn set_servo(&mut self, c: &COMMAND_LONG_DATA) -> MavResult {
        let cmd = c.command;
        let channel = c.param1;
        let us = f64::from(c.param2);
        let s = &self.cfg.servos;
        let state = self.sup.state();
        if channel.fract() != 0.0 || !(0.0..=31.0).contains(&channel) {
            return self
                .refuse(
                    cmd,
                    MavResult::MAV_RESULT_DENIED,
                    &format!("no servo channel {channel}"),
                )
                .await;
        }
        let ch = channel as u8;
        if ch == s.gripper.channel {
            let (lo, hi) = (
                s.gripper.open_us.min(s.gripper.closed_us),
                s.gripper.open_us.max(s.gripper.closed_us),
            );
            if !(lo..=hi).contains(&us) {
                return self
                    .refuse(
                        cmd,
                        MavResult::MAV_RESULT_DENIED,
                        &format!("gripper {us} us outside [{lo}, {hi}]"),
                    )
                    .await;
            }
            if matches!(state, State::Tracking | State::Holding) {
                return self
                    .refuse(cmd, MavResult::MAV_RESULT_DENIED, "not while tracking")
                    .await;
            }
            self.servo.manual_gripper_us = Some(us);
            tracing::info!(channel = ch, pulse_us = us, "manual gripper pulse");
            return MavResult::MAV_RESULT_ACCEPTED;
        }
        let joint = if ch == s.joint1.channel {
            0
        } else if ch == s.joint2.channel {
            1
        } else {
            return self
                .refuse(
                    cmd,
                    MavResult::MAV_RESULT_DENIED,
                    &format!("channel {ch} is no arm servo"),
                )
                .await;
        };
        let cal = if joint == 0 { &s.joint1 } else { &s.joint2 };
        let [lo, hi] = cal.travel_us;
        if !(lo..=hi).contains(&us) {
            return self
                .refuse(
                    cmd,
                    MavResult::MAV_RESULT_DENIED,
                    &format!("{us} us outside travel [{lo}, {hi}]"),
                )
                .await;
        }
        if !(state == State::Idle && self.fcu_on_ground()) {
            // In the air the σ loop (or a pilot) owns the joints.
            return self
                .refuse(
                    cmd,
                    MavResult::MAV_RESULT_DENIED,
                    &format!("joints by hand only on the ground ({state})"),
                )
                .await;
        }
        // Through the driver, so the move keeps the servo's speed.
        self.joints_ref[joint] = cal.angle_for(us);
        tracing::info!(
            channel = ch,
            pulse_us = us,
            angle = self.joints_ref[joint],
            "manual joint pulse"
        );
        MavResult::MAV_RESULT_ACCEPTED
    }

    /// MAV_CMD_USER_1: param1 = index selects a loaded trajectory (it is
    /// the TRAJ_INDEX parameter); param1 = -1 lists them as STATUSTEXT.
    async fn select_trajectory(&mut self, c: &COMMAND_LONG_DATA, from: (u8, u8)) -> MavResult {
        if c.param1 < 0.0 {
            for (i, tr) in self.trajectories.iter().enumerate() {
                let mark = if i == self.cfg.daemon.trajectory_index {
                    "*"
                } else {
                    " "
                };
                self.say(
                    MavSeverity::MAV_SEVERITY_INFO,
                    &format!("{mark}traj {i}: {} ({:.0} s)", tr.name, tr.duration()),
                )
                .await;
            }
            return MavResult::MAV_RESULT_ACCEPTED;
        }
        let n = self.trajectories.len();
        if c.param1.fract() != 0.0 || c.param1 as usize >= n {
            return self
                .refuse(
                    c.command,
                    MavResult::MAV_RESULT_DENIED,
                    &format!("no trajectory {} (0..{})", c.param1, n - 1),
                )
                .await;
        }
        if matches!(self.sup.state(), State::Tracking | State::Holding) {
            return self
                .refuse(
                    c.command,
                    MavResult::MAV_RESULT_DENIED,
                    "not while tracking",
                )
                .await;
        }
        if self.param_op.is_some() {
            return self
                .refuse(
                    c.command,
                    MavResult::MAV_RESULT_TEMPORARILY_REJECTED,
                    "a selection is being saved",
                )
                .await;
        }
        // Through the parameter service, so the choice is persisted like any other.
        let set = MavMessage::PARAM_SET(PARAM_SET_DATA {
            param_value: c.param1,
            target_system: 0,
            target_component: aeromanip::mav::COMPANION_COMPONENT,
            param_id: "TRAJ_INDEX".into(),
            param_type: MavParamType::MAV_PARAM_TYPE_INT32,
        });
        let (tx, rx) = tokio::sync::oneshot::channel();
        let req = super::ParamRequest {
            msg: set,
            from,
            done: Some(tx),
        };
        if self.params_tx.try_send(req).is_err() {
            return self
                .refuse(
                    c.command,
                    MavResult::MAV_RESULT_TEMPORARILY_REJECTED,
                    "parameter service busy",
                )
                .await;
        }
        // Answered once the choice is saved (the parameter service says).
        self.param_done = Some(rx);
        let i = c.param1 as usize;
        self.say(
            MavSeverity::MAV_SEVERITY_INFO,
            &format!("selecting trajectory {i}: {}", self.trajectories[i].name),
        )
        .await;
        MavResult::MAV_RESULT_IN_PROGRESS
    }

    /// MAV_CMD_REQUEST_MESSAGE for the companion's own messages.
    async fn request_message(&mut self, c: &COMMAND_LONG_DATA) -> MavResult {
        let id = c.param1;
        let msgs: Vec<MavMessage> = match id as u32 {
            148 if id.fract() == 0.0 => vec![autopilot_version()],
            0 => vec![MavMessage::HEARTBEAT(HEARTBEAT_DATA {
                custom_mode: telemetry::state_number(self.sup.state()) as u32,
                mavtype: MavType::MAV_TYPE_ONBOARD_CONTROLLER,
                autopilot: MavAutopilot::MAV_AUTOPILOT_INVALID,
                base_mode: MavModeFlag::empty(),
                system_status: MavState::MAV_STATE_ACTIVE,
                mavlink_version: 3,
            })],
            331 | 85 | 250 | 252 => {
                let all = telemetry::report(&self.cfg, &self.telemetry_sample());
                all.into_iter()
                    .filter(|m| mavlink::Message::message_id(m) == id as u32)
                    .collect()
            }
            _ => Vec::new(),
        };
        if msgs.is_empty() {
            return self
                .refuse(
                    c.command,
                    MavResult::MAV_RESULT_DENIED,
                    &format!("message {id} not available"),
                )
                .await;
        }
        // Sent after the ACK, as the protocol says.
        self.after_ack = msgs;
        MavResult::MAV_RESULT_ACCEPTED
    }

    /// A streamed end-effector target (NED at the boundary, NWU inside).
    async fn on_target(&mut self, u: TargetUpdate, t: f64) {
        let state = self.sup.state();
        // The new path starts from the reference now, not the last tick's.
        let base = match &self.phase {
            Phase::Live { path } => Some((path.target_p, path.target_r, path.sample(t))),
            Phase::Hold { at } => Some((at.p, at.r, *at)),
            _ => None,
        };
        let Some((mut p, mut r, from)) = base.filter(|_| state == State::Hovering) else {
            self.last_target = None;
            // One line per refused stream, not per message.
            if self.last_target_refused.is_none_or(|l| t - l > 5.0) {
                self.last_target_refused = Some(t);
                self.say(
                    MavSeverity::MAV_SEVERITY_WARNING,
                    &format!("target ignored: only while HOVERING ({state})"),
                )
                .await;
            }
            return;
        };
        match &u.msg {
            MavMessage::SET_POSITION_TARGET_LOCAL_NED(m) => {
                let ignore = PositionTargetTypemask::POSITION_TARGET_TYPEMASK_X_IGNORE
                    | PositionTargetTypemask::POSITION_TARGET_TYPEMASK_Y_IGNORE
                    | PositionTargetTypemask::POSITION_TARGET_TYPEMASK_Z_IGNORE;
                if m.type_mask.intersects(ignore)
                    || m.coordinate_frame != MavFrame::MAV_FRAME_LOCAL_NED
                {
                    self.say(
                        MavSeverity::MAV_SEVERITY_WARNING,
                        "target ignored: needs a LOCAL_NED position",
                    )
                    .await;
                    return;
                }
                p = frames::world_ned_to_nwu(&Vector3::new(m.x.into(), m.y.into(), m.z.into()));
            }
            MavMessage::SET_ATTITUDE_TARGET(m) => {
                if m.type_mask
                    .contains(AttitudeTargetTypemask::ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE)
                {
                    return;
                }
                let q = frames::quaternion_ned_frd_to_nwu_flu(m.q.map(f64::from));
                let n = q.iter().map(|x| x * x).sum::<f64>().sqrt();
                if !(n > 0.5 && n < 1.5) {
                    self.say(
                        MavSeverity::MAV_SEVERITY_WARNING,
                        "target ignored: quaternion not unit",
                    )
                    .await;
                    return;
                }
                r = aeromanip::rotation::quaternion_to_matrix(q.map(|x| x / n));
            }
            _ => return,
        }
        if !p.iter().all(|x| x.is_finite()) {
            return;
        }
        // Unchanged targets (a steady stream) keep the path already planned.
        if let Phase::Live { path } = &self.phase {
            if (path.target_p - p).norm() < 1e-4
                && aeromanip::rotation::rotation_angle_between(&path.target_r, &r) < 1e-4
            {
                self.last_target = Some(self.wall());
                return;
            }
        }
        if let Some(why) = self.unreachable(&p, &r) {
            tracing::warn!(target = ?p, %why, "target refused");
            self.say(
                MavSeverity::MAV_SEVERITY_WARNING,
                &format!("target refused: {why}"),
            )
            .await;
            return;
        }
        let lim = TargetLimits {
            speed: self.cfg.daemon.target_speed,
            accel: self.cfg.daemon.target_accel,
            rate: TARGET_RATE,
            angular_accel: TARGET_ANGULAR_ACCEL,
        };
        let path = TargetPath::plan(t, &from, p, r, &lim);
        if self.last_target.is_none() {
            tracing::info!(from = ?u.from, target = ?p, duration = path.duration(), "streamed target: path planned");
        }
        self.last_target = Some(self.wall());
        self.phase = Phase::Live {
            path: Box::new(path),
        };
    }

    /// Whether the end-effector can be held at (p, r): the IK at rest
    /// within the joint and tilt limits, the body clear of the ground.
    fn unreachable(&self, p: &Vector3<f64>, r: &nalgebra::Matrix3<f64>) -> Option<String> {
        let at = EeReference {
            p: *p,
            v: Vector3::zeros(),
            a: Vector3::zeros(),
            r: *r,
            w: Vector3::zeros(),
            wd: Vector3::zeros(),
        };
        let mut rg = ReferenceGenerator::new(TrackerParams::from_config(&self.cfg));
        match rg.step(&at, None) {
            Err(e) => Some(format!("no IK solution ({e})")),
            Ok((reference, tp)) => {
                let l = &self.cfg.limits;
                let [t1, t2] = [reference.zeta[4], reference.zeta[5]];
                if !(l.theta1[0]..=l.theta1[1]).contains(&t1)
                    || !(l.theta2[0]..=l.theta2[1]).contains(&t2)
                {
                    return Some("outside the joint limits".into());
                }
                if tp.q[2] < MIN_BODY_HEIGHT {
                    return Some(format!("body would be {:.2} m above ground", tp.q[2]));
                }
                None
            }
        }
    }

    /// Seconds since the start on our clock (ground stations stream in wall time).
    fn wall(&self) -> f64 {
        self.started.elapsed().as_secs_f64()
    }

    /// Landed and disarmed, as the FCU says.
    fn fcu_on_ground(&self) -> bool {
        let v = self.shared.view.lock().unwrap();
        v.landed && !v.armed
    }

    /// A new parameter set from the parameter service.
    fn apply_config(&mut self, new: Config) {
        let live = &mut self.cfg;
        live.control.kp_zeta = new.control.kp_zeta;
        live.control.kd_zeta = new.control.kd_zeta;
        live.control.kp_sigma = new.control.kp_sigma;
        live.control.kd_sigma = new.control.kd_sigma;
        live.daemon.link_timeout = new.daemon.link_timeout;
        live.daemon.failsafe_action = new.daemon.failsafe_action;
        live.daemon.takeoff_speed = new.daemon.takeoff_speed;
        live.daemon.target_speed = new.daemon.target_speed;
        live.daemon.target_accel = new.daemon.target_accel;
        live.daemon.gcs_telemetry_hz = new.daemon.gcs_telemetry_hz;
        live.servos.gripper = new.servos.gripper.clone();
        if let Some(c) = self.controller.as_mut() {
            c.retune(&self.cfg.control);
        }
        self.servo.set_gripper(&self.cfg.servos.gripper);
        if new.daemon.trajectory_index != self.cfg.daemon.trajectory_index
            && !matches!(self.sup.state(), State::Tracking | State::Holding)
        {
            self.cfg.daemon.trajectory_index = new.daemon.trajectory_index;
            self.trajectory = self.trajectories[new.daemon.trajectory_index].clone();
            tracing::info!(index = new.daemon.trajectory_index, trajectory = %self.trajectory.name, "trajectory selected");
        }
        // The rest waits for the ground.
        self.pending_cfg = Some(new);
    }

    fn apply_on_ground(&mut self) {
        let Some(new) = self.pending_cfg.take() else {
            return;
        };
        if format!("{:?}", new.servos) != format!("{:?}", self.cfg.servos) {
            let manual = self.servo.manual_gripper_us;
            self.servo = ServoDriver::new(&new.servos);
            self.servo.manual_gripper_us = manual;
        }
        if new.daemon.telemetry_hz != self.cfg.daemon.telemetry_hz {
            self.telemetry_dirty = true;
        }
        self.cfg = new;
        self.trajectory = self.trajectories[self.cfg.daemon.trajectory_index].clone();
    }

    fn telemetry_sample(&self) -> telemetry::Sample {
        let (m, _, _) = self.measurement();
        let st = &self.tick_stats;
        let wall = self.started.elapsed().as_secs_f64();
        let period = (wall - self.last_telemetry).max(1e-3);
        telemetry::Sample {
            time_boot_ms: (wall * 1e3) as u32,
            m,
            reference: self.last_out.map(|o| o.0),
            dob: self.last_out.map(|o| o.1),
            joints_cmd: self.joints_ref,
            joints_est: self.servo.commanded_angles().unwrap_or(self.joints_ref),
            gripper_closed: self.gripper_closed,
            state: self.sup.state(),
            loop_rate_hz: if period.is_finite() {
                st.ticks as f64 / period
            } else {
                0.0
            },
            tick_mean_ms: if st.ticks > 0 {
                st.sum_s / st.ticks as f64 * 1e3
            } else {
                0.0
            },
            tick_max_ms: st.max_s * 1e3,
            latency_mean_ms: if st.latency_n > 0 {
                st.latency_sum / st.latency_n as f64 * 1e3
            } else {
                0.0
            },
            latency_max_ms: st.latency_max * 1e3,
            overruns: self.state_tx.borrow().overruns,
            ik_fallbacks: self.refgen.as_ref().map(|r| r.fallbacks).unwrap_or(0),
        }
    }

    async fn send_telemetry(&mut self) {
        let hz = self.cfg.daemon.gcs_telemetry_hz;
        let wall = self.started.elapsed().as_secs_f64();
        if hz <= 0.0 || wall - self.last_telemetry < 1.0 / hz {
            return;
        }
        let sample = self.telemetry_sample();
        self.last_telemetry = wall;
        self.tick_stats = TickStats::default();
        for m in telemetry::report(&self.cfg, &sample) {
            self.to_gcs(m).await;
        }
    }

    pub async fn run(
        mut self,
        mut cmds: mpsc::Receiver<CommandRequest>,
        mut targets: mpsc::Receiver<TargetUpdate>,
        mut stop: watch::Receiver<bool>,
    ) -> Result<()> {
        let mut rate = self.cfg.daemon.rate_hz;
        let mut period = Duration::from_secs_f64(1.0 / rate);
        let mut timer = tokio::time::interval(period);
        timer.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
        let telemetry = self.cfg.daemon.tick == TickSource::Telemetry;
        let mut last_t: Option<f64> = None;
        let mut ticks: u64 = 0;
        let mut overruns: u64 = 0;
        let mut last_servo = f64::NEG_INFINITY;
        let mut last_log = f64::NEG_INFINITY;
        let mut heard = false;
        let shared = self.shared.clone();
        loop {
            // Wait for the trigger: a fresh sample, or the timer.
            tokio::select! {
                _ = shared.sample.notified(), if telemetry => {}
                _ = timer.tick(), if !telemetry => {}
                _ = tokio::time::sleep(Duration::from_millis(50)), if telemetry => {}
                _ = stop.changed() => break,
            }
            let tick_start = Instant::now();
            // Parameters: live ones now, the rest once on the ground.
            if self.cfg_rx.has_changed().unwrap_or(false) {
                let new = self.cfg_rx.borrow_and_update().clone();
                self.apply_config(new);
            }
            if self.sup.state() == State::Idle && self.fcu_on_ground() {
                self.apply_on_ground();
                if self.cfg.daemon.rate_hz != rate {
                    rate = self.cfg.daemon.rate_hz;
                    period = Duration::from_secs_f64(1.0 / rate);
                    timer = tokio::time::interval(period);
                    timer.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
                    tracing::info!(rate_hz = rate, "control rate changed");
                }
                if self.telemetry_dirty {
                    self.telemetry_dirty = false;
                    heard = false;
                }
            }
            let (m, sample_ms, sample_time) = self.measurement();
            let t = if telemetry {
                sample_time
            } else {
                self.started.elapsed().as_secs_f64()
            };
            // In telemetry mode the 50 ms wake-up sees no new sample: it only
            // keeps commands and the supervisor going.
            if matches!(last_t, Some(l) if t + 1.0 < l) {
                tracing::warn!(
                    was = last_t.unwrap_or(0.0),
                    now = t,
                    "FCU clock went back (reboot?): restarting the tick clock"
                );
                last_t = None;
            }
            let fresh = !matches!(last_t, Some(l) if t <= l);
            let dt = match last_t {
                Some(l) if t > l => t - l,
                _ => 1.0 / self.tick_rate(),
            };
            if fresh {
                last_t = Some(t);
            }
            let (st, custom, mode, sys) = self.status();
            // Telemetry requests run on the wall clock: the FCU's may be stopped.
            let wall = self.started.elapsed().as_secs_f64();
            if sys.is_some()
                && (!heard || (wall - self.last_interval_request > 5.0 && !st.fcu_link))
            {
                heard = true;
                self.last_interval_request = wall;
                self.request_telemetry().await;
            }
            while let Ok(req) = cmds.try_recv() {
                self.handle_command(req, t, &st).await;
            }
            while let Ok(u) = targets.try_recv() {
                self.on_target(u, t).await;
            }
            if let (Phase::Live { .. }, Some(l)) = (&self.phase, self.last_target) {
                if self.wall() - l > TARGET_STREAM_TIMEOUT {
                    self.last_target = None;
                    tracing::info!("target stream stopped: holding the last target");
                    self.say(
                        MavSeverity::MAV_SEVERITY_INFO,
                        "target stream stopped: holding",
                    )
                    .await;
                }
            }
            let progress = Progress {
                takeoff_done: matches!(&self.phase, Phase::Takeoff { path, t0: Some(t0) } if t - t0 >= path.duration()),
                trajectory_done: matches!(self.phase, Phase::Track { t0 } if t - t0 >= self.trajectory.duration()),
            };
            if let Some(tr) = self.sup.update(t, &st, progress) {
                self.on_transition(&tr, t).await;
            }
            self.progress_long_op(t).await;
            self.send_telemetry().await;

            let state = self.sup.state();
            let mut out = None;
            if !fresh {
                let mut snap = *self.state_tx.borrow();
                snap.state = state;
                snap.fcu_system = sys;
                snap.servo_alive = st.servo_link;
                snap.fcu_armed = st.armed;
                snap.fcu_landed = st.landed;
                let _ = self.state_tx.send(snap);
                continue;
            }
            if state == State::Landing && st.armed && t - self.last_request > 1.0 {
                // Until the FCU is in its landing mode, ask again.
                let landing = match self.cfg.daemon.profile {
                    Profile::Px4 => mode == Px4Mode::AutoLand,
                    Profile::Ardupilot => custom == 9,
                };
                if !landing {
                    self.last_request = t;
                    self.send_land().await;
                }
            }
            if state.streams() {
                self.streaming_since.get_or_insert(t);
                if !self.sup.in_control() {
                    // Stream first (PX4 wants ≥ 2 Hz for 1 s), then arm, then OFFBOARD.
                    self.send_idle(sample_ms).await;
                    let streamed = t - self.streaming_since.unwrap_or(t);
                    if streamed > 1.2 && t - self.last_request > 1.0 {
                        self.last_request = t;
                        if !st.armed {
                            tracing::info!("asking the FCU to arm");
                            self.fcu_command(
                                MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
                                [1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
                            )
                            .await;
                        } else if !st.offboard {
                            tracing::info!("asking the FCU for OFFBOARD");
                            let (main, sub) = self.offboard_mode();
                            self.fcu_command(
                                MavCmd::MAV_CMD_DO_SET_MODE,
                                [1.0, main, sub, 0.0, 0.0, 0.0, 0.0],
                            )
                            .await;
                        }
                    }
                } else {
                    out = self.fly(t, dt, &m, sample_ms).await;
                    if let Some(o) = &out {
                        self.last_out = Some((o.ee, o.dob));
                        // From the sample's arrival to its setpoint queued for the FCU.
                        let arrived = self
                            .shared
                            .view
                            .lock()
                            .unwrap()
                            .seen
                            .get(&105)
                            .map(|s| s.last);
                        if let Some(a) = arrived {
                            let l = a.elapsed().as_secs_f64();
                            let ts = &mut self.tick_stats;
                            ts.latency_n += 1;
                            ts.latency_sum += l;
                            ts.latency_max = ts.latency_max.max(l);
                        }
                    }
                }
            } else {
                self.streaming_since = None;
            }

            // Servos at their own rate; hold the start pose until there is a reference.
            if t - last_servo >= 1.0 / self.cfg.daemon.servo_rate_hz {
                let sdt = if last_servo.is_finite() {
                    t - last_servo
                } else {
                    0.02
                };
                last_servo = t;
                let cmd = self.servo.step(sdt, self.joints_ref, self.gripper_closed);
                let _ = self.servo_tx.send(cmd);
            }
            if t - last_log >= 0.01 {
                last_log = t;
                self.write_log(t, state, &m, out.as_ref());
            }
            ticks += 1;
            let took = tick_start.elapsed();
            if took > period && !telemetry {
                overruns += 1;
            }
            let ts = &mut self.tick_stats;
            ts.ticks += 1;
            ts.sum_s += took.as_secs_f64();
            ts.max_s = ts.max_s.max(took.as_secs_f64());
            let traj_t = match self.phase {
                Phase::Track { t0 } => t - t0,
                _ => 0.0,
            };
            let _ = self.state_tx.send(Snapshot {
                state,
                trajectory_time: traj_t,
                trajectory_duration: self.trajectory.duration(),
                time: t,
                ticks,
                overruns,
                fcu_system: sys,
                servo_alive: st.servo_link,
                fcu_armed: st.armed,
                fcu_landed: st.landed,
            });
        }
        // Shutdown: setpoints simply stop (never re-sent), the arm holds.
        if let Some(hold) = self.servo.hold() {
            let _ = self.servo_tx.send(hold);
        }
        if let Some(mut l) = self.log.take() {
            l.flush()?;
        }
        tracing::info!(ticks, overruns, "control task stopped");
        Ok(())
    }

    async fn send_idle(&self, sample_ms: u32) {
        self.send_rates(sample_ms, Vector3::zeros(), 0.0).await;
    }

    async fn send_rates(&self, sample_ms: u32, w_flu: Vector3<f64>, throttle: f64) {
        let frd = frames::body_flu_to_frd(&w_flu);
        let m = MavMessage::SET_ATTITUDE_TARGET(SET_ATTITUDE_TARGET_DATA {
            time_boot_ms: sample_ms,
            q: [1.0, 0.0, 0.0, 0.0],
            body_roll_rate: frd.x as f32,
            body_pitch_rate: frd.y as f32,
            body_yaw_rate: frd.z as f32,
            thrust: throttle as f32,
            target_system: self.fcu_target(),
            target_component: AUTOPILOT_COMPONENT,
            type_mask: AttitudeTargetTypemask::ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE,
            thrust_body: [0.0; 3],
        });
        let _ = self.to_fcu.send(m).await;
    }

    /// One tick in the air: reference, loops, setpoint.
    async fn fly(&mut self, t: f64, dt: f64, m: &Measurement, sample_ms: u32) -> Option<TickOut> {
        let ee = match &mut self.phase {
            Phase::Takeoff { path, t0 } => {
                let t0 = *t0.get_or_insert(t);
                path.sample(t - t0)
            }
            Phase::Hold { at } => *at,
            Phase::Track { t0 } => self.trajectory.sample(t - *t0),
            Phase::Live { path } => path.sample(t),
            Phase::None => return None,
        };
        self.last_ee = Some(ee);
        let (Some(rg), Some(ctl)) = (self.refgen.as_mut(), self.controller.as_mut()) else {
            return None;
        };
        let before = rg.fallbacks;
        let reference = match rg.step(&ee, self.sigma_r) {
            Ok((r, _)) if rg.fallbacks > before => {
                if rg.fallbacks.is_power_of_two() {
                    tracing::warn!(
                        count = rg.fallbacks,
                        "IK at σb,r outside the joint limits: using the plan"
                    );
                }
                r
            }
            Ok((r, _)) => r,
            Err(e) => {
                tracing::error!(error = %e, "IK failed");
                self.fail(t, "IK failed").await;
                return None;
            }
        };
        self.joints_ref = [reference.zeta[4], reference.zeta[5]];
        let out = match ctl.step(dt, m, &reference) {
            Ok(o) => o,
            Err(e) => {
                tracing::error!(error = %e, "controller refused the measurement");
                self.fail(t, "controller fault").await;
                return None;
            }
        };
        self.sigma_r = Some(out.sigma_r);
        let sp = out.rates?;
        match self.cfg.daemon.actuation {
            ActuationMode::Rates => self.send_rates(sample_ms, sp.body_rates, sp.throttle).await,
            ActuationMode::Attitude => {
                let r = euler_zyx_to_matrix(reference.zeta[3], out.sigma_r[0], out.sigma_r[1]);
                let q = frames::quaternion_nwu_flu_to_ned_frd(matrix_to_quaternion(&r));
                let msg = MavMessage::SET_ATTITUDE_TARGET(SET_ATTITUDE_TARGET_DATA {
                    time_boot_ms: sample_ms,
                    q: q.map(|x| x as f32),
                    thrust: sp.throttle as f32,
                    target_system: self.fcu_target(),
                    target_component: AUTOPILOT_COMPONENT,
                    type_mask: AttitudeTargetTypemask::ATTITUDE_TARGET_TYPEMASK_BODY_ROLL_RATE_IGNORE
                        | AttitudeTargetTypemask::ATTITUDE_TARGET_TYPEMASK_BODY_PITCH_RATE_IGNORE
                        | AttitudeTargetTypemask::ATTITUDE_TARGET_TYPEMASK_BODY_YAW_RATE_IGNORE,
                    ..Default::default()
                });
                let _ = self.to_fcu.send(msg).await;
            }
        }
        Some(TickOut {
            ee,
            zeta: reference.zeta,
            sigma_r: out.sigma_r,
            throttle: sp.throttle,
            rates: sp.body_rates,
            dob: out.disturbance,
        })
    }

    async fn fail(&mut self, t: f64, why: &str) {
        if let Some(tr) = self.sup.fault(t, why) {
            self.on_transition(&tr, t).await;
        }
    }

    fn write_log(&mut self, t: f64, state: State, m: &Measurement, out: Option<&TickOut>) {
        let Some(log) = self.log.as_mut() else { return };
        let traj_t = match self.phase {
            Phase::Track { t0 } => t - t0,
            _ => -1.0,
        };
        let _ = write!(log, "{t:.4},{},{traj_t:.4}", state.name());
        match out {
            Some(o) => {
                let e = matrix_to_euler_zyx(&o.ee.r);
                let _ = write!(
                    log,
                    ",{:.6},{:.6},{:.6},{:.6},{:.6},{:.6}",
                    o.ee.p.x, o.ee.p.y, o.ee.p.z, e[0], e[1], e[2]
                );
            }
            None => {
                let _ = write!(log, ",,,,,,");
            }
        }
        for v in m.q.iter() {
            let _ = write!(log, ",{v:.6}");
        }
        match out {
            Some(o) => {
                for v in o.zeta.iter().chain(&o.sigma_r) {
                    let _ = write!(log, ",{v:.6}");
                }
                let _ = write!(
                    log,
                    ",{:.4},{:.4},{:.4},{:.4}",
                    o.throttle, o.rates.x, o.rates.y, o.rates.z
                );
                for v in &o.dob[..6] {
                    let _ = write!(log, ",{v:.4}");
                }
                let _ = writeln!(log);
            }
            None => {
                let _ = writeln!(log, "{}", ",".repeat(18));
            }
        }
    }
}

struct TickOut {
    ee: EeReference,
    zeta: [f64; 6],
    sigma_r: [f64; 2],
    throttle: f64,
    rates: Vector3<f64>,
    dob: [f64; 8],
}

/// AUTOPILOT_VERSION of the companion: what it speaks, and its version.
pub fn autopilot_version() -> MavMessage {
    let v: Vec<u32> = env!("CARGO_PKG_VERSION")
        .split('.')
        .map(|x| x.parse().unwrap_or(0))
        .collect();
    // Major, minor, patch in the top three bytes; 0xFF: a release.
    let sw = (v.first().copied().unwrap_or(0) << 24)
        | (v.get(1).copied().unwrap_or(0) << 16)
        | (v.get(2).copied().unwrap_or(0) << 8)
        | 0xff;
    MavMessage::AUTOPILOT_VERSION(AUTOPILOT_VERSION_DATA {
        capabilities: MavProtocolCapability::MAV_PROTOCOL_CAPABILITY_COMMAND_INT
            | MavProtocolCapability::MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
            | MavProtocolCapability::MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
            | MavProtocolCapability::MAV_PROTOCOL_CAPABILITY_MAVLINK2
            | MavProtocolCapability::MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST,
        uid: 0,
        flight_sw_version: sw,
        middleware_sw_version: sw,
        os_sw_version: 0,
        board_version: 0,
        vendor_id: 0,
        product_id: 0,
        flight_custom_version: [0; 8],
        middleware_custom_version: [0; 8],
        os_custom_version: [0; 8],
        uid2: [0; 18],
    })
}

/// A command's name without the MAV_CMD_ prefix (STATUSTEXT holds 50 characters).
fn short(c: MavCmd) -> String {
    let s = format!("{c:?}");
    s.strip_prefix("MAV_CMD_").unwrap_or(&s).to_string()
}
