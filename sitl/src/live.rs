//! `aeromanip-sitl run`: the plant behind a real MAVLink/UDP FCU and a real
//! pseudo-terminal SSC-32, in real time or in lockstep with the daemon.

use crate::fcu::control::{FcuController, FcuGains, FcuState};
use crate::fcu::{Fcu, Injected, LossAction};
use crate::plant::contact::Ground;
use crate::plant::{Plant, PlantParams};
use crate::pty::Pty;
use crate::sim::noise::Noise;
use crate::sim::scenario::{Event, NoiseSpec};
use crate::ssc32_board::{Board, ServoPhysics};
use aeromanip::config::Config;
use aeromanip::control::ThrustCurve;
use aeromanip::frames;
use aeromanip::kinematics::Q8;
use aeromanip::mav::{encode, Decoder, MavHeader, MavMessage, AUTOPILOT_COMPONENT};
use aeromanip::rotation::{euler_zyx_to_matrix, matrix_to_euler_zyx};
use anyhow::{Context, Result};
use mavlink::dialects::common::*;
use nalgebra::Vector3;
use serde::Deserialize;
use std::collections::VecDeque;
use std::io::Write;
use std::net::{SocketAddr, UdpSocket};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SitlConfig {
    pub name: String,
    /// Vehicle file (relative to this file); the embedded one if absent.
    pub vehicle: Option<String>,
    pub system_id: u8,
    /// Where telemetry goes: the daemon's FCU port.
    pub fcu_address: String,
    /// Our own socket.
    pub bind: String,
    /// Where the SSC-32's pty is linked.
    pub servo_link: String,
    pub rate_hz: f64,
    pub substeps: usize,
    pub motor_time_constant: f64,
    pub truth_rate_hz: f64,
    pub start: Start,
    pub noise: NoiseSpec,
    pub ground: Ground,
    pub fcu: FcuSpec,
    pub servos: ServoSpec,
    pub payload: PayloadSpec,
    /// Timed events, at simulated time (the gripper and
    /// MAV_CMD_INJECT_FAILURE cause them too).
    #[serde(default)]
    pub events: Vec<Event>,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Start {
    pub position: [f64; 2],
    pub yaw_deg: f64,
    pub joints_deg: [f64; 2],
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FcuSpec {
    /// COM_OF_LOSS_T, s.
    pub com_of_loss_t: f64,
    pub loss_action: LossAction,
    /// The actuator factor MAV_CMD_INJECT_FAILURE applies.
    pub injected_loss: f64,
    /// The bare quadrotor's inertia, as the FCU's rate loop assumes it.
    pub inertia: [f64; 3],
    /// The true thrust curve (the daemon is configured with a guess).
    pub thrust_curve: ThrustCurve,
    pub gains: FcuGains,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ServoSpec {
    /// N·m/rad and N·m·s/rad of each servo's internal loop.
    pub stiffness: f64,
    pub damping: f64,
    pub deadband_us: f64,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PayloadSpec {
    /// kg, grasped when the gripper closes and let go when it opens.
    pub mass: f64,
}

impl SitlConfig {
    pub fn load(path: &Path) -> Result<(SitlConfig, Config)> {
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("{}: cannot read", path.display()))?;
        let mut c: SitlConfig = toml::from_str(&text)
            .with_context(|| format!("{}: not a valid SITL configuration", path.display()))?;
        c.fcu.gains.max_tilt = c.fcu.gains.max_tilt.to_radians();
        let vehicle = match &c.vehicle {
            Some(v) => crate::files::config(&path.parent().unwrap_or(Path::new(".")).join(v))?,
            None => Config::embedded(),
        };
        anyhow::ensure!(
            c.rate_hz >= 100.0 && c.rate_hz <= 20_000.0,
            "{}: rate_hz = {} must lie in [100, 20000]",
            path.display(),
            c.rate_hz
        );
        anyhow::ensure!(
            (1..=100).contains(&c.substeps),
            "{}: substeps = {} must lie in [1, 100]",
            path.display(),
            c.substeps
        );
        for (i, e) in c.events.iter().enumerate() {
            let ok = match *e {
                Event::ActuatorLoss { at, factor } => at >= 0.0 && factor > 0.0 && factor <= 1.0,
                Event::Pick { at, mass } => at >= 0.0 && mass > 0.0 && mass.is_finite(),
                Event::Release { at } => at >= 0.0,
            };
            anyhow::ensure!(
                ok,
                "{}: events[{i}] = {e:?}: times must be ≥ 0, factors in (0, 1], masses > 0",
                path.display()
            );
        }
        c.events.sort_by(|a, b| a.at().total_cmp(&b.at()));
        Ok((c, vehicle))
    }
}

#[derive(Debug, Clone)]
pub struct RunArgs {
    pub lockstep: bool,
    pub speed: f64,
    /// Stop after this much simulated time, s.
    pub duration: Option<f64>,
    pub out: Option<PathBuf>,
    pub fcu_address: Option<String>,
    pub servo_link: Option<String>,
    pub system_id: Option<u8>,
    pub seed: Option<u64>,
}

static STOP: AtomicBool = AtomicBool::new(false);

extern "C" fn on_signal(_: libc::c_int) {
    STOP.store(true, Ordering::SeqCst);
}

fn install_signals() {
    // SAFETY: the handler only stores to an atomic.
    unsafe {
        libc::signal(libc::SIGINT, on_signal as *const () as libc::sighandler_t);
        libc::signal(libc::SIGTERM, on_signal as *const () as libc::sighandler_t);
    }
}

struct Link {
    sock: UdpSocket,
    target: SocketAddr,
    /// Peers that sent us something (replies go to them too).
    peers: Vec<SocketAddr>,
    seq: u8,
    sys: u8,
    decoder: Decoder,
}

impl Link {
    fn send_to(&mut self, msg: &MavMessage, to: SocketAddr) {
        let h = MavHeader {
            system_id: u32::from(self.sys),
            component_id: AUTOPILOT_COMPONENT,
            sequence: self.seq,
        };
        self.seq = self.seq.wrapping_add(1);
        let _ = self.sock.send_to(&encode(h, msg), to);
    }
    fn broadcast(&mut self, msg: &MavMessage) {
        let target = self.target;
        self.send_to(msg, target);
        for p in self.peers.clone() {
            if p != target {
                self.send_to(msg, p);
            }
        }
    }
}

/// The summary printed and written at the end of a run.
#[derive(Debug, Clone, serde::Serialize)]
pub struct Summary {
    pub sim_seconds: f64,
    pub wall_seconds: f64,
    pub ticks: u64,
    pub lockstep: bool,
    pub setpoints: u64,
    pub latency_samples: usize,
    pub latency_median_ms: f64,
    pub latency_p99_ms: f64,
    pub lockstep_timeouts: u64,
    pub mavlink_bad_datagrams: u64,
    pub ssc32_commands: u64,
    pub ssc32_malformed: u64,
    pub journal: Vec<(f64, String)>,
}

fn percentile(v: &mut [f64], p: f64) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(f64::total_cmp);
    v[((v.len() - 1) as f64 * p).round() as usize]
}

pub fn run(cfg: &SitlConfig, vehicle: &Config, a: &RunArgs) -> Result<Summary> {
    install_signals();
    let dt = 1.0 / cfg.rate_hz;
    let sys = a.system_id.unwrap_or(cfg.system_id);
    let target: SocketAddr = a
        .fcu_address
        .as_deref()
        .unwrap_or(&cfg.fcu_address)
        .parse()
        .with_context(|| format!("fcu_address {:?} is not host:port", cfg.fcu_address))?;
    let sock = UdpSocket::bind(&cfg.bind).with_context(|| format!("bind {}", cfg.bind))?;
    sock.set_nonblocking(true)?;
    let local = sock.local_addr()?;
    let mut link = Link {
        sock,
        target,
        peers: Vec::new(),
        seq: 0,
        sys,
        decoder: Decoder::default(),
    };
    let servo_link = PathBuf::from(a.servo_link.as_deref().unwrap_or(&cfg.servo_link));
    let pty = Pty::open(&servo_link)?;
    eprintln!(
        "sitl: FCU system {sys} on udp {local}, telemetry to {target}; SSC-32 on {} -> {}; {}",
        servo_link.display(),
        pty.slave_path.display(),
        if a.lockstep {
            "lockstep".to_string()
        } else {
            format!("real time x{}", a.speed)
        }
    );

    // The plant on the ground, the arm where the servos were left.
    let mut pp = PlantParams::from_config(vehicle);
    pp.substeps = cfg.substeps;
    pp.rotors.time_constant = cfg.motor_time_constant;
    let kf_mean = pp.rotors.kf.iter().sum::<f64>() / 4.0;
    // The FCU's mixer assumes identical rotors: each produces KFj/KF̄ of its command.
    pp.rotors.thrust_gain = pp.rotors.kf.map(|k| k / kf_mean);
    let foot = cfg.ground.feet.iter().map(|f| f[2]).fold(0.0, f64::min);
    pp.ground = Some(cfg.ground.clone());
    let mut q0 = Q8::zeros();
    q0[0] = cfg.start.position[0];
    q0[1] = cfg.start.position[1];
    q0[2] = -foot - 9.81 * 1.2 / (4.0 * cfg.ground.stiffness);
    q0[3] = cfg.start.yaw_deg.to_radians();
    q0[6] = cfg.start.joints_deg[0].to_radians();
    q0[7] = cfg.start.joints_deg[1].to_radians();
    let mut plant = Plant::new(pp, &q0, &Q8::zeros());
    let gamma = (0..4)
        .map(|j| vehicle.vehicle.km[j] / vehicle.vehicle.kf[j])
        .sum::<f64>()
        / 4.0;
    let ctl = FcuController::new(
        cfg.fcu.gains.clone(),
        Vector3::from(cfg.fcu.inertia),
        cfg.fcu.thrust_curve,
        vehicle.vehicle.arm_length,
        gamma,
    );
    let mut fcu = Fcu::new(
        sys,
        cfg.fcu.com_of_loss_t,
        cfg.fcu.loss_action,
        cfg.fcu.injected_loss,
        ctl,
        vehicle.environment.gravity,
    );
    let mut board = Board::default();
    let s = &vehicle.servos;
    let mk = |speed: f64, tau: f64, cal_us_per_rad: f64| {
        ServoPhysics::new(
            cfg.servos.stiffness,
            cfg.servos.damping,
            tau,
            speed,
            cfg.servos.deadband_us / cal_us_per_rad,
        )
    };
    let mut servo = [
        mk(
            s.joint1.speed,
            vehicle.limits.joint_torque[0],
            s.joint1.us_per_rad,
        ),
        mk(
            s.joint2.speed,
            vehicle.limits.joint_torque[1],
            s.joint2.us_per_rad,
        ),
    ];
    let grip_mid = 0.5 * (s.gripper.open_us + s.gripper.closed_us);
    let closes_up = s.gripper.closed_us > s.gripper.open_us;
    let mut gripping = false;
    let mut noise = Noise::new(
        cfg.noise.mean,
        cfg.noise.std,
        a.seed.unwrap_or(cfg.noise.seed),
    );

    let mut truth = match &a.out {
        Some(d) => {
            std::fs::create_dir_all(d)
                .with_context(|| format!("{}: cannot create", d.display()))?;
            let f = std::fs::File::create(d.join("truth.csv")).context("truth.csv")?;
            let mut w = std::io::BufWriter::new(f);
            writeln!(w, "t,x,y,z,psi,theta,phi,th1,th2,xe,ye,ze,psie,thetae,phie,F1,F2,F3,F4,tau1,tau2,payload,actuator_factor,armed,mode,contacts")?;
            Some(w)
        }
        None => None,
    };
    let truth_every = ((cfg.rate_hz / cfg.truth_rate_hz).round() as u64).max(1);

    let started = Instant::now();
    let mut buf = vec![0u8; 4096];
    let mut pending_imu: VecDeque<(u32, Instant)> = VecDeque::new();
    let mut latencies: Vec<f64> = Vec::new();
    let mut setpoints = 0u64;
    let mut timeouts = 0u64;
    let mut loss = 1.0;
    let mut k: u64 = 0;
    // Wall-clock pacing restarts from here whenever lockstep hands over.
    let mut anchor = (Instant::now(), 0.0f64);
    let mut stream_live = true;
    let mut next_event = 0;
    let mut seen_setpoints = 0u64;

    loop {
        if STOP.load(Ordering::SeqCst) {
            break;
        }
        let t = k as f64 * dt;
        if let Some(d) = a.duration {
            if t > d {
                break;
            }
        }
        // The state as the sensors see it (the paper's noise on every signal).
        let qv = plant.q();
        let r = plant.attitude();
        let w = plant.body_rates();
        let v = Vector3::new(plant.qd()[0], plant.qd()[1], plant.qd()[2]);
        let p = Vector3::new(qv[0], qv[1], qv[2]);
        let mut n3 = |x: Vector3<f64>| x.map(|c| noise.corrupt(c));
        let p_m = n3(p);
        let v_m = n3(v);
        let w_m = n3(w);
        let e = matrix_to_euler_zyx(&r);
        let e_m = n3(Vector3::from(e));
        let e_m = [e_m.x, e_m.y, e_m.z];
        let r_m = euler_zyx_to_matrix(e_m[0], e_m[1], e_m[2]);
        let acc = plant.accel();
        let f_body = r.transpose() * (acc + Vector3::new(0.0, 0.0, vehicle.environment.gravity));
        let f_m = n3(f_body);
        let est = FcuState {
            p: p_m,
            v: v_m,
            r: r_m,
            w: w_m,
        };

        // Everything that arrived.
        let handle = |bytes: &[u8],
                      from: SocketAddr,
                      link: &mut Link,
                      fcu: &mut Fcu,
                      setpoints: &mut u64|
         -> Option<u32> {
            if !link.peers.contains(&from) {
                link.peers.push(from);
            }
            let mut answered = None;
            for (h, msg) in link.decoder.decode(bytes) {
                if let MavMessage::SET_ATTITUDE_TARGET(d) = &msg {
                    *setpoints += 1;
                    answered = Some(d.time_boot_ms);
                }
                for reply in fcu.handle(t, (h.system_id as u8, h.component_id), &msg, &est) {
                    link.send_to(&reply, from);
                }
            }
            answered
        };
        while let Ok((n, from)) = link.sock.recv_from(&mut buf) {
            let bytes = buf[..n].to_vec();
            if let Some(ms) = handle(&bytes, from, &mut link, &mut fcu, &mut setpoints) {
                while let Some(&(sent_ms, at)) = pending_imu.front() {
                    if sent_ms < ms {
                        pending_imu.pop_front();
                    } else {
                        if sent_ms == ms {
                            latencies.push(at.elapsed().as_secs_f64() * 1e3);
                            pending_imu.pop_front();
                        }
                        break;
                    }
                }
            }
        }
        if setpoints > seen_setpoints {
            seen_setpoints = setpoints;
            stream_live = true;
        }
        while next_event < cfg.events.len() && cfg.events[next_event].at() <= t + 0.5 * dt {
            let e = cfg.events[next_event];
            match e {
                Event::ActuatorLoss { factor, .. } => {
                    loss = factor;
                    plant.set_actuator_loss(factor);
                }
                Event::Pick { mass, .. } => plant.pick(mass),
                Event::Release { .. } => plant.release(),
            }
            fcu.journal.push((t, format!("event: {}", e.label())));
            next_event += 1;
        }
        for inj in fcu.injected.drain(..) {
            let Injected::ActuatorLoss(f) = inj;
            loss = f;
            plant.set_actuator_loss(f);
        }
        // The servo line.
        let n = pty.read_available(&mut buf);
        if n > 0 {
            let reply = board.input(&buf[..n]);
            if !reply.is_empty() {
                pty.write_all(&reply);
            }
        }
        board.advance(dt);
        let qd = plant.qd();
        let mut tau = [0.0; 2];
        for (j, (sv, cal)) in servo.iter_mut().zip([&s.joint1, &s.joint2]).enumerate() {
            let cmd = board.output(cal.channel).map(|pw| cal.angle_for(pw));
            tau[j] = sv.torque(cmd, qv[6 + j], qd[6 + j], dt);
        }
        if let Some(pw) = board.output(s.gripper.channel) {
            let closed = if closes_up {
                pw > grip_mid
            } else {
                pw < grip_mid
            };
            if closed && !gripping && cfg.payload.mass > 0.0 {
                plant.pick(cfg.payload.mass);
                fcu.journal.push((
                    t,
                    format!("gripper closed: payload {} kg picked", cfg.payload.mass),
                ));
            } else if !closed && gripping && plant.payload() > 0.0 {
                plant.release();
                fcu.journal
                    .push((t, "gripper opened: payload released".into()));
            }
            gripping = closed;
        }

        // Flight control and the plant.
        let mut u_rotor = fcu.control(t, dt, &est, plant.contacts());
        for m in fcu.outbox.drain(..).collect::<Vec<_>>() {
            link.broadcast(&m);
        }
        // The same ms the daemon derives from HIGHRES_IMU.time_usec (truncated).
        let time_usec = (t * 1e6).round() as u64;
        let time_boot_ms = (time_usec / 1000) as u32;
        let mut sent_imu = false;
        for id in fcu.due(t) {
            let msg = match id {
                0 => fcu.heartbeat(),
                1 => MavMessage::SYS_STATUS(SYS_STATUS_DATA {
                    voltage_battery: 16_000,
                    current_battery: -1,
                    battery_remaining: -1,
                    ..Default::default()
                }),
                245 => fcu.extended_sys_state(),
                30 => {
                    let [yaw, pitch, roll] = frames::euler_nwu_flu_to_ned_frd(e_m);
                    let wf = frames::body_flu_to_frd(&w_m);
                    MavMessage::ATTITUDE(ATTITUDE_DATA {
                        time_boot_ms,
                        roll: roll as f32,
                        pitch: pitch as f32,
                        yaw: yaw as f32,
                        rollspeed: wf.x as f32,
                        pitchspeed: wf.y as f32,
                        yawspeed: wf.z as f32,
                    })
                }
                31 => {
                    let qn = frames::quaternion_nwu_flu_to_ned_frd(
                        aeromanip::rotation::matrix_to_quaternion(&r_m),
                    );
                    let wf = frames::body_flu_to_frd(&w_m);
                    MavMessage::ATTITUDE_QUATERNION(ATTITUDE_QUATERNION_DATA {
                        time_boot_ms,
                        q1: qn[0] as f32,
                        q2: qn[1] as f32,
                        q3: qn[2] as f32,
                        q4: qn[3] as f32,
                        rollspeed: wf.x as f32,
                        pitchspeed: wf.y as f32,
                        yawspeed: wf.z as f32,
                        repr_offset_q: [0.0; 4],
                    })
                }
                32 => {
                    let pn = frames::world_nwu_to_ned(&p_m);
                    let vn = frames::world_nwu_to_ned(&v_m);
                    MavMessage::LOCAL_POSITION_NED(LOCAL_POSITION_NED_DATA {
                        time_boot_ms,
                        x: pn.x as f32,
                        y: pn.y as f32,
                        z: pn.z as f32,
                        vx: vn.x as f32,
                        vy: vn.y as f32,
                        vz: vn.z as f32,
                    })
                }
                105 => {
                    sent_imu = true;
                    continue;
                }
                _ => continue,
            };
            link.broadcast(&msg);
        }
        if sent_imu {
            // Last of the sample, so that a daemon ticking on it has the rest.
            let af = frames::body_flu_to_frd(&f_m);
            let wf = frames::body_flu_to_frd(&w_m);
            link.broadcast(&MavMessage::HIGHRES_IMU(HIGHRES_IMU_DATA {
                time_usec,
                xacc: af.x as f32,
                yacc: af.y as f32,
                zacc: af.z as f32,
                xgyro: wf.x as f32,
                ygyro: wf.y as f32,
                zgyro: wf.z as f32,
                fields_updated: HighresImuUpdatedFlags::all(),
                ..Default::default()
            }));
            pending_imu.push_back((time_boot_ms, Instant::now()));
            if pending_imu.len() > 64 {
                pending_imu.pop_front();
            }
        }

        // Lockstep: with a setpoint stream running, the plant waits for the
        // setpoint that answers this sample.
        if a.lockstep && sent_imu && stream_live && fcu.setpoint_age(t) < 0.1 {
            let deadline = Instant::now() + Duration::from_millis(50);
            link.sock.set_nonblocking(false)?;
            let mut answered = false;
            while !answered && !STOP.load(Ordering::SeqCst) {
                let left = deadline.saturating_duration_since(Instant::now());
                if left.is_zero() {
                    // The stream stopped (landing, a dead daemon): stop waiting
                    // until a setpoint arrives again.
                    timeouts += 1;
                    stream_live = false;
                    break;
                }
                link.sock.set_read_timeout(Some(left))?;
                match link.sock.recv_from(&mut buf) {
                    Ok((n, from)) => {
                        let bytes = buf[..n].to_vec();
                        if let Some(ms) = handle(&bytes, from, &mut link, &mut fcu, &mut setpoints)
                        {
                            if ms >= time_boot_ms {
                                if let Some(&(_, at)) = pending_imu.iter().find(|x| x.0 == ms) {
                                    latencies.push(at.elapsed().as_secs_f64() * 1e3);
                                }
                                pending_imu.retain(|x| x.0 > ms);
                                answered = true;
                            }
                        }
                    }
                    Err(_) => {
                        timeouts += 1;
                        stream_live = false;
                        break;
                    }
                }
            }
            link.sock.set_nonblocking(true)?;
            // The answer arrived after the controller ran: use it this tick.
            u_rotor = fcu.control(t, 0.0, &est, plant.contacts());
            anchor = (Instant::now(), t);
        } else if !a.lockstep || !stream_live || fcu.setpoint_age(t) >= 0.1 {
            // Real time, or lockstep without a stream: pace by the wall clock
            // at --speed.
            let due = anchor.0 + Duration::from_secs_f64((t - anchor.1) / a.speed.max(1e-3));
            let now = Instant::now();
            if due > now {
                std::thread::sleep(due - now);
            }
        }
        let u = [
            u_rotor[0], u_rotor[1], u_rotor[2], u_rotor[3], tau[0], tau[1],
        ];
        plant.step(dt, &u);

        if let Some(w) = truth.as_mut() {
            if k % truth_every == 0 {
                let qv = plant.q();
                let (pe, re) = plant.end_effector();
                let ee = matrix_to_euler_zyx(&re);
                let f = plant.rotor_thrust();
                let jt = plant.joint_torque();
                write!(w, "{t:.4}")?;
                for x in qv
                    .iter()
                    .chain(pe.iter())
                    .chain(ee.iter())
                    .chain(f.iter())
                    .chain(jt.iter())
                {
                    write!(w, ",{x:.6}")?;
                }
                writeln!(
                    w,
                    ",{},{},{},{},{}",
                    plant.payload(),
                    loss,
                    fcu.armed as u8,
                    fcu.mode.name(),
                    plant.contacts()
                )?;
            }
        }
        k += 1;
    }
    if let Some(mut w) = truth {
        w.flush()?;
    }
    let wall = started.elapsed().as_secs_f64();
    let mut lat = latencies.clone();
    let summary = Summary {
        sim_seconds: k as f64 * dt,
        wall_seconds: wall,
        ticks: k,
        lockstep: a.lockstep,
        setpoints,
        latency_samples: lat.len(),
        latency_median_ms: percentile(&mut lat, 0.5),
        latency_p99_ms: percentile(&mut lat, 0.99),
        lockstep_timeouts: timeouts,
        mavlink_bad_datagrams: link.decoder.bad_datagrams,
        ssc32_commands: board.commands,
        ssc32_malformed: board.malformed(),
        journal: fcu.journal.clone(),
    };
    if let Some(d) = &a.out {
        std::fs::write(
            d.join("summary.json"),
            serde_json::to_string_pretty(&summary)? + "\n",
        )?;
    }
    Ok(summary)
}
