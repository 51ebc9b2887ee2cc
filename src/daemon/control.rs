//! The control tick: supervisor, references, the DOb loops in rate (or
//! attitude) mode, setpoints to the FCU, joint targets to the servos.

use super::{CommandRequest, Options, Shared};
use aeromanip::config::{ActuationMode, Config, GainsFile, Profile, TickSource};
use aeromanip::control::{
    Actuation, Controller, ControllerParams, Measurement, MixerParams, NominalModel, RateMode,
    ReferenceGenerator, SigmaForm, ThrustCurve,
};
use aeromanip::frames;
use aeromanip::kinematics::Q8;
use aeromanip::mav::{status_text, MavHeader, MavMessage, Px4Mode, AUTOPILOT_COMPONENT};
use aeromanip::rotation::{euler_zyx_to_matrix, matrix_to_euler_zyx, matrix_to_quaternion};
use aeromanip::servo::ServoDriver;
use aeromanip::supervisor::{
    Command as SupCmd, Decision, Progress, State, Status, Supervisor, Transition,
};
use aeromanip::tracker::TrackerParams;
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
}

pub struct ControlTask {
    cfg: Config,
    shared: Arc<Shared>,
    to_fcu: mpsc::Sender<MavMessage>,
    to_gcs: mpsc::Sender<(MavHeader, MavMessage)>,
    servo_tx: std::sync::mpsc::Sender<aeromanip::ssc32::Command>,
    servo_alive: Arc<AtomicBool>,
    state_tx: watch::Sender<Snapshot>,
    trajectory: Trajectory,
    gains: GainsFile,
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

fn resolve(dir: &std::path::Path, p: &str) -> std::path::PathBuf {
    let p = std::path::Path::new(p);
    if p.is_absolute() {
        p.to_path_buf()
    } else {
        dir.join(p)
    }
}

impl ControlTask {
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        cfg: Config,
        opts: &Options,
        shared: Arc<Shared>,
        to_fcu: mpsc::Sender<MavMessage>,
        to_gcs: mpsc::Sender<(MavHeader, MavMessage)>,
        servo_tx: std::sync::mpsc::Sender<aeromanip::ssc32::Command>,
        servo_alive: Arc<AtomicBool>,
        state_tx: watch::Sender<Snapshot>,
    ) -> Result<Self> {
        let d = &cfg.daemon;
        let gains =
            GainsFile::from_file(&resolve(&opts.config_dir, &d.gains)).context("daemon.gains")?;
        let trajectory = load_trajectory(&resolve(&opts.config_dir, &d.trajectory))
            .context("daemon.trajectory")?;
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
            trajectory,
            gains,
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
        let _ = self.to_gcs.try_send((
            MavHeader {
                system_id: 0,
                component_id: 0,
                sequence: 0,
            },
            m,
        ));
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
            gains: self.gains.control.clone(),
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
            State::Idle | State::Failsafe => {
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

    async fn handle_command(&mut self, req: CommandRequest, t: f64, st: &Status) {
        use MavCmd::*;
        let c = &req.cmd;
        let sup_cmd = match c.command {
            MAV_CMD_NAV_TAKEOFF => Some(SupCmd::Takeoff),
            MAV_CMD_MISSION_START => Some(SupCmd::Start),
            MAV_CMD_DO_PAUSE_CONTINUE => Some(if c.param1 < 0.5 {
                SupCmd::Pause
            } else {
                SupCmd::Resume
            }),
            MAV_CMD_NAV_LAND => Some(SupCmd::Land),
            MAV_CMD_DO_GRIPPER => Some(SupCmd::Gripper(c.param2 >= 0.5)),
            _ => None,
        };
        let result = match sup_cmd {
            None => {
                self.say(
                    MavSeverity::MAV_SEVERITY_INFO,
                    &format!("{} unsupported by companion", short(c.command)),
                )
                .await;
                MavResult::MAV_RESULT_UNSUPPORTED
            }
            Some(sc) => {
                let (decision, tr) = self.sup.command(t, sc, st);
                if let (Decision::Accepted, SupCmd::Gripper(closed)) = (&decision, sc) {
                    self.gripper_closed = closed;
                    tracing::info!(closed, "gripper");
                }
                if let Some(tr) = tr {
                    self.on_transition(&tr, t).await;
                }
                let (result, refusal) = match decision {
                    Decision::Accepted => (MavResult::MAV_RESULT_ACCEPTED, None),
                    Decision::Denied(why) => (MavResult::MAV_RESULT_DENIED, Some(("denied", why))),
                    Decision::TemporarilyRejected(why) => (
                        MavResult::MAV_RESULT_TEMPORARILY_REJECTED,
                        Some(("rejected", why)),
                    ),
                };
                if let Some((word, why)) = refusal {
                    tracing::warn!(command = ?c.command, %why, "command {word}");
                    let text = format!("{} {word}: {why}", short(c.command));
                    self.say(MavSeverity::MAV_SEVERITY_WARNING, &text).await;
                }
                result
            }
        };
        let ack = MavMessage::COMMAND_ACK(COMMAND_ACK_DATA {
            command: c.command,
            result,
            progress: 0,
            result_param2: 0,
            target_system: req.from.0,
            target_component: req.from.1,
        });
        self.to_gcs(ack).await;
        if let Some(r) = req.reply {
            let _ = r.send(result);
        }
    }

    pub async fn run(
        mut self,
        mut cmds: mpsc::Receiver<CommandRequest>,
        mut stop: watch::Receiver<bool>,
    ) -> Result<()> {
        let period = Duration::from_secs_f64(1.0 / self.cfg.daemon.rate_hz);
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
            let progress = Progress {
                takeoff_done: matches!(&self.phase, Phase::Takeoff { path, t0: Some(t0) } if t - t0 >= path.duration()),
                trajectory_done: matches!(self.phase, Phase::Track { t0 } if t - t0 >= self.trajectory.duration()),
            };
            if let Some(tr) = self.sup.update(t, &st, progress) {
                self.on_transition(&tr, t).await;
            }

            let state = self.sup.state();
            let mut out = None;
            if !fresh {
                let mut snap = *self.state_tx.borrow();
                snap.state = state;
                snap.fcu_system = sys;
                snap.servo_alive = st.servo_link;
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
            if tick_start.elapsed() > period && !telemetry {
                overruns += 1;
            }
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

/// A command's name without the MAV_CMD_ prefix (STATUSTEXT holds 50 characters).
fn short(c: MavCmd) -> String {
    let s = format!("{c:?}");
    s.strip_prefix("MAV_CMD_").unwrap_or(&s).to_string()
}
