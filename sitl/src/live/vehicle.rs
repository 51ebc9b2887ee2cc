//! The emulated vehicle, without I/O: the plant on its landing gear, the
//! emulated FCU flying it, the SSC-32 and its servos, the gripper's payload,
//! the timed events and the sensor noise. The live SITL feeds it bytes and
//! messages from sockets and a pty; a test feeds it from memory.

use super::fcu_faults::FcuFault;
use super::servo_faults::ServoLineFaults;
use super::telemetry::{self, Sensed};
use super::{FcuSpec, ServoSpec, SitlConfig};
use crate::fcu::control::{FcuController, FcuState};
use crate::fcu::estimate::Drift;
use crate::fcu::{ardupilot, px4_services, Fcu, Injected, Personality};
use crate::plant::{Plant, PlantParams};
use crate::sim::noise::Noise;
use crate::sim::scenario::Event;
use crate::ssc32_board::{Board, ServoPhysics};
use aeromanip::config::{Config, Servos};
use aeromanip::kinematics::Q8;
use aeromanip::mav::MavMessage;
use nalgebra::Vector3;
use std::fmt::Write;

pub const TRUTH_HEADER: &str = "t,x,y,z,psi,theta,phi,th1,th2,xe,ye,ze,psie,thetae,phie,F1,F2,F3,F4,tau1,tau2,payload,actuator_factor,armed,mode,contacts";

pub struct Vehicle {
    pub plant: Plant,
    pub fcu: Fcu,
    /// A new FCU, as it is after power-on (`[[faults.fcu]]` reboots).
    power_on: Box<dyn Fn() -> Fcu>,
    reboots: Vec<FcuFault>,
    /// Simulated time of the FCU's boot: its clock (time since boot).
    boot_t: f64,
    /// Rebooting until then: silent, deaf, motors off.
    down_until: Option<f64>,
    /// Set at a reboot, for the link to restart its sequence.
    pub rebooted: bool,
    pub board: Board,
    /// The servo line carries nothing (MAV_CMD_INJECT_FAILURE, unit 102).
    pub servo_line_dead: bool,
    /// Scripted faults on the line (`[[faults.servo]]`).
    pub servo_faults: ServoLineFaults,
    /// The simulated time of the current tick.
    now: f64,
    /// What a dead line carried: read only to count its moves.
    lost_line: crate::ssc32_line::LineReader,
    lost_moves: u64,
    servo: [ServoPhysics; 2],
    servos: Servos,
    gripping: bool,
    payload_mass: f64,
    noise: Noise,
    drift: Option<Drift>,
    gravity: f64,
    events: Vec<Event>,
    next_event: usize,
    /// The sensed state of the current tick (what the FCU estimates).
    sensed: Sensed,
    /// Joint torques of the servos this tick.
    tau: [f64; 2],
}

/// The plant's weight on its feet: the gear's static compression, m.
fn static_sink(cfg: &SitlConfig, vehicle: &Config) -> f64 {
    let mass = vehicle.vehicle.mass + vehicle.arm.m0 + vehicle.arm.m1 + vehicle.arm.m2;
    vehicle.environment.gravity * mass / (4.0 * cfg.ground.stiffness)
}

/// The emulated FCU's attitude/rate loops and identical-rotor mixer.
pub fn fcu_controller(spec: &FcuSpec, vehicle: &Config) -> FcuController {
    let v = &vehicle.vehicle;
    let gamma = (0..4).map(|j| v.km[j] / v.kf[j]).sum::<f64>() / 4.0;
    FcuController::new(
        spec.gains.clone(),
        Vector3::from(spec.inertia),
        spec.thrust_curve,
        v.arm_length,
        gamma,
    )
}

/// The emulated FCU as it comes up.
fn fcu_at_power_on(cfg: &SitlConfig, vehicle: &Config, system_id: u8) -> Fcu {
    let fcu = Fcu::new(
        system_id,
        cfg.fcu.com_of_loss_t,
        cfg.fcu.loss_action,
        cfg.fcu.injected_loss,
        fcu_controller(&cfg.fcu, vehicle),
        vehicle.environment.gravity,
    );
    match cfg.autopilot {
        Personality::Px4 => fcu,
        Personality::Ardupilot => fcu.ardupilot(cfg.fcu.ardupilot.clone()),
    }
}

/// The arm's two hobby servos, each a position loop with finite stiffness.
pub fn servo_physics(spec: &ServoSpec, vehicle: &Config) -> [ServoPhysics; 2] {
    let s = &vehicle.servos;
    let lim = &vehicle.limits.joint_torque;
    let physics = |speed: f64, torque: f64, us_per_rad: f64| {
        ServoPhysics::new(
            spec.stiffness,
            spec.damping,
            torque,
            speed,
            spec.deadband_us / us_per_rad,
        )
    };
    [
        physics(s.joint1.speed, lim[0], s.joint1.us_per_rad),
        physics(s.joint2.speed, lim[1], s.joint2.us_per_rad),
    ]
}

/// The FCU's mixer assumes identical rotors: each produces KFj/KF̄ of its
/// command.
pub fn identical_rotor_gains(pp: &mut PlantParams) {
    let kf_mean = pp.rotors.kf.iter().sum::<f64>() / 4.0;
    pp.rotors.thrust_gain = pp.rotors.kf.map(|k| k / kf_mean);
}

impl Vehicle {
    pub fn new(cfg: &SitlConfig, vehicle: &Config, system_id: u8, seed: u64) -> Self {
        // The plant on the ground, the arm where the servos were left.
        let mut pp = PlantParams::from_config(vehicle);
        pp.substeps = cfg.substeps;
        pp.air_substeps = cfg.air_substeps;
        pp.rotors.time_constant = cfg.motor_time_constant;
        identical_rotor_gains(&mut pp);
        let foot = cfg.ground.feet.iter().map(|f| f[2]).fold(0.0, f64::min);
        pp.ground = Some(cfg.ground.clone());
        let mut q0 = Q8::zeros();
        q0[0] = cfg.start.position[0];
        q0[1] = cfg.start.position[1];
        q0[2] = -foot - static_sink(cfg, vehicle);
        q0[3] = cfg.start.yaw_deg.to_radians();
        q0[6] = cfg.start.joints_deg[0].to_radians();
        q0[7] = cfg.start.joints_deg[1].to_radians();
        let plant = Plant::new(pp, &q0, &Q8::zeros());
        let power_on = {
            let (cfg, vehicle) = (cfg.clone(), vehicle.clone());
            Box::new(move || fcu_at_power_on(&cfg, &vehicle, system_id))
        };
        let fcu = power_on();
        let s = &vehicle.servos;
        let servo = servo_physics(&cfg.servos, vehicle);
        Vehicle {
            plant,
            fcu,
            board: Board::default(),
            power_on,
            reboots: cfg.faults.fcu.clone(),
            boot_t: 0.0,
            down_until: None,
            rebooted: false,
            servo_line_dead: false,
            servo_faults: ServoLineFaults::new(cfg.faults.servo.clone(), seed),
            now: 0.0,
            lost_line: Default::default(),
            lost_moves: 0,
            servo,
            servos: s.clone(),
            gripping: false,
            payload_mass: cfg.payload.mass,
            noise: Noise::new(cfg.noise.mean, cfg.noise.std, seed),
            drift: cfg.fcu.estimate_drift.clone().map(|d| Drift::new(d, seed)),
            gravity: vehicle.environment.gravity,
            events: cfg.events.clone(),
            next_event: 0,
            // Read at the top of every tick (`sense`), the first included:
            // the seeded noise starts there.
            sensed: Sensed::default(),
            tau: [0.0; 2],
        }
    }

    /// Read the sensors (the paper's noise on every signal, and the
    /// estimate's drift where configured) for this tick of `dt`.
    pub fn sense(&mut self, dt: f64) {
        let p = &self.plant;
        let q = p.q();
        let truth = telemetry::Truth {
            p: Vector3::new(q[0], q[1], q[2]),
            v: Vector3::new(p.qd()[0], p.qd()[1], p.qd()[2]),
            r: p.attitude(),
            w: p.body_rates(),
            accel: p.accel(),
        };
        self.sensed = Sensed::from_truth(&truth, self.gravity, |x| self.noise.corrupt(x));
        if let Some(d) = self.drift.as_mut() {
            let (dp, dv) = d.step(dt);
            self.sensed.offset(dp, dv);
        }
    }

    /// The FCU's state estimate this tick.
    pub fn estimate(&self) -> FcuState {
        self.sensed.estimate()
    }

    /// A message to the FCU; returns its replies.
    pub fn receive(&mut self, t: f64, from: (u8, u8), msg: &MavMessage) -> Vec<MavMessage> {
        if self.down(t) {
            return Vec::new();
        }
        let est = self.estimate();
        self.on_fcu_clock(t, |fcu, tf| fcu.handle(tf, from, msg, &est))
    }

    /// `f` on the FCU at its own clock; what it journals is stamped with
    /// simulated time, as the vehicle's own entries are.
    fn on_fcu_clock<R>(&mut self, t: f64, f: impl FnOnce(&mut Fcu, f64) -> R) -> R {
        let n = self.fcu.journal.len();
        let tf = self.fcu_clock(t);
        let r = f(&mut self.fcu, tf);
        for e in &mut self.fcu.journal[n..] {
            e.0 += t - tf;
        }
        r
    }

    /// The FCU's own clock at simulated time `t`: time since its boot.
    fn fcu_clock(&self, t: f64) -> f64 {
        (t - self.boot_t).max(0.0)
    }

    fn down(&self, t: f64) -> bool {
        self.down_until.is_some_and(|u| t < u)
    }

    /// A scripted reboot due at `t`: power off now, up after `boot_s`.
    fn reboot_if_due(&mut self, t: f64, dt: f64) {
        while let Some(&FcuFault::Reboot { at, boot_s }) = self.reboots.first() {
            if at > t + 0.5 * dt {
                break;
            }
            self.reboots.remove(0);
            let journal = std::mem::take(&mut self.fcu.journal);
            self.fcu = (self.power_on)();
            self.fcu.journal = journal;
            self.fcu
                .journal
                .push((t, format!("event: FCU reboot, up in {boot_s} s")));
            self.boot_t = t + boot_s;
            self.down_until = Some(t + boot_s);
            self.rebooted = true;
        }
    }

    /// Bytes on the servo line; returns the board's reply. A dead line
    /// (injected) carries nothing either way: the board keeps its last pulses.
    pub fn servo_line(&mut self, bytes: &[u8]) -> Vec<u8> {
        if self.servo_line_dead || self.servo_faults.silent(self.now) {
            // Lost, but counted: lockstep waits for every move written.
            let moves = self.lost_line.read(bytes).into_iter();
            self.lost_moves += moves
                .filter(|c| matches!(c, crate::ssc32_line::Command::GroupMove { .. }))
                .count() as u64;
            return Vec::new();
        }
        let reply = self.board.input(bytes);
        self.servo_faults.reply(self.now, reply)
    }

    /// Line noise toward the daemon this tick (`[[faults.servo]]` garbage).
    pub fn servo_noise(&mut self, dt: f64) -> Vec<u8> {
        self.servo_faults.noise(self.now, dt)
    }

    /// Timed and injected events due at t.
    pub fn events(&mut self, t: f64, dt: f64) {
        self.now = t;
        self.reboot_if_due(t, dt);
        while self.next_event < self.events.len()
            && self.events[self.next_event].at() <= t + 0.5 * dt
        {
            let e = self.events[self.next_event];
            match e {
                Event::ActuatorLoss { factor, .. } => self.plant.set_actuator_loss(factor),
                Event::Pick { mass, .. } => self.plant.pick(mass),
                Event::Release { .. } => self.plant.release(),
            }
            self.fcu.journal.push((t, format!("event: {}", e.label())));
            self.next_event += 1;
        }
        for inj in self.fcu.injected.drain(..).collect::<Vec<_>>() {
            match inj {
                Injected::ActuatorLoss(f) => self.plant.set_actuator_loss(f),
                Injected::ServoLineDead(dead) => self.servo_line_dead = dead,
            }
        }
    }

    /// The board's pulses through the servos' own loops, and the gripper.
    pub fn step_servos(&mut self, t: f64, dt: f64) {
        self.board.advance(dt);
        let (q, qd) = (self.plant.q(), self.plant.qd());
        let s = &self.servos;
        for (j, cal) in [&s.joint1, &s.joint2].into_iter().enumerate() {
            let cmd = self.board.output(cal.channel).map(|pw| cal.angle_for(pw));
            self.tau[j] = self.servo[j].torque(cmd, q[6 + j], qd[6 + j], dt);
        }
        let g = &s.gripper;
        let Some(pw) = self.board.output(g.channel) else {
            return;
        };
        let mid = 0.5 * (g.open_us + g.closed_us);
        let closed = if g.closed_us > g.open_us {
            pw > mid
        } else {
            pw < mid
        };
        if closed && !self.gripping && self.payload_mass > 0.0 {
            self.plant.pick(self.payload_mass);
            let line = format!("gripper closed: payload {} kg picked", self.payload_mass);
            self.fcu.journal.push((t, line));
        } else if !closed && self.gripping && self.plant.payload() > 0.0 {
            self.plant.release();
            self.fcu
                .journal
                .push((t, "gripper opened: payload released".into()));
        }
        self.gripping = closed;
    }

    /// The FCU's control on this tick's estimate; `dt` 0 re-runs it with a
    /// setpoint that arrived after it ran. Returns the rotor commands.
    pub fn control(&mut self, t: f64, dt: f64) -> [f64; 4] {
        if self.down(t) {
            return [0.0; 4];
        }
        let est = self.estimate();
        let contacts = self.plant.contacts();
        self.on_fcu_clock(t, |fcu, tf| fcu.control(tf, dt, &est, contacts))
    }

    /// The telemetry due at t; HIGHRES_IMU (if due) last, so that a daemon
    /// ticking on it has the rest of the sample.
    pub fn telemetry(&mut self, t: f64) -> (Vec<MavMessage>, bool) {
        if self.down(t) {
            return (Vec::new(), false);
        }
        let t = self.fcu_clock(t);
        let mut out: Vec<MavMessage> = self.fcu.outbox.drain(..).collect();
        let mut imu = false;
        for id in self.fcu.due(t) {
            match id {
                0 => out.push(self.fcu.heartbeat()),
                1 => out.push(self.fcu.sys_status(t)),
                245 => out.push(self.fcu.extended_sys_state()),
                24 | 33 if !self.fcu.has_position(t) => {}
                24 => {
                    let e = self.sensed.estimate();
                    out.push(px4_services::gps_raw(t, &e.p, &e.v));
                }
                33 => {
                    let e = self.sensed.estimate();
                    let yaw = crate::fcu::control::yaw_of(&e.r);
                    out.push(px4_services::global_position(t, &e.p, &e.v, yaw));
                }
                242 => out.push(px4_services::home_position(t)),
                32 if !self.fcu.has_position(t) => {}
                ardupilot::AHRS2 => out.push(self.sensed.ahrs2()),
                ardupilot::EKF_STATUS_REPORT => {
                    out.push(ardupilot::ekf_status(self.fcu.has_position(t)))
                }
                105 => imu = true,
                id => out.extend(self.sensed.message(id, t)),
            }
        }
        if imu {
            out.push(self.sensed.highres_imu(t));
        }
        (out, imu)
    }

    /// Group moves the SSC-32 has taken (all of them, for lockstep's
    /// count, with the line cut).
    pub fn servo_moves_taken(&self) -> u64 {
        self.board.moves + self.lost_moves
    }

    /// The HIGHRES_IMU sample of the last sensing, stamped `t`.
    pub fn imu_sample(&self, t: f64) -> MavMessage {
        self.sensed.highres_imu(t)
    }

    /// The plant over one tick under the rotor commands and the servos.
    pub fn step_plant(&mut self, dt: f64, rotors: [f64; 4]) {
        let u = [
            rotors[0],
            rotors[1],
            rotors[2],
            rotors[3],
            self.tau[0],
            self.tau[1],
        ];
        self.plant.step(dt, &u);
    }

    /// A row of truth.csv at t (without the newline).
    pub fn truth_row(&self, t: f64) -> String {
        let p = &self.plant;
        let (pe, re) = p.end_effector();
        let ee = aeromanip::rotation::matrix_to_euler_zyx(&re);
        let mut s = format!("{t:.4}");
        for x in p
            .q()
            .iter()
            .chain(pe.iter())
            .chain(ee.iter())
            .chain(p.rotor_thrust().iter())
            .chain(p.joint_torque().iter())
        {
            let _ = write!(s, ",{x:.6}");
        }
        let _ = write!(
            s,
            ",{},{},{},{},{}",
            p.payload(),
            p.actuator_loss(),
            self.fcu.armed as u8,
            self.fcu.mode_name(self.fcu.mode),
            p.contacts()
        );
        s
    }
}
