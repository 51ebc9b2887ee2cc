//! The daemon's flight logic ([`aeromanip::flight::Companion`]) flying the
//! live SITL's vehicle in memory, on a simulated clock: the same messages
//! the daemon and the SITL exchange over UDP and the pty, handed over
//! directly, in strict lockstep (each HIGHRES_IMU sample is answered before
//! the plant moves). The flight is the demo's: take off, the trajectory
//! with the paper's events (actuator loss at 15 s, pick at 20 s, release at
//! 40 s), land. Deterministic for a seed.

use crate::live::{SitlConfig, Vehicle};
use aeromanip::config::{Config, TickSource};
use aeromanip::flight::cmd::Now;
use aeromanip::flight::telemetry::LoopTiming;
use aeromanip::flight::tick_clock::TickClock;
use aeromanip::flight::{log, to_fcu, Companion, FcuView, Outbox};
use aeromanip::mav::dialect::*;
use aeromanip::mav::{MavHeader, MavMessage, COMPANION_COMPONENT};
use aeromanip::rotation::rotation_angle_between;
use aeromanip::supervisor::State;
use aeromanip::trajectory::Trajectory;
use anyhow::{bail, Result};
use std::fmt::Write;

/// How the flight goes.
#[derive(Debug, Clone)]
pub struct Script {
    pub seed: u64,
    /// Fly this much of the trajectory (None: all of it), s.
    pub track_for: Option<f64>,
    /// The paper's events on trajectory time.
    pub events: bool,
    /// Give up after this much simulated time, s.
    pub limit: f64,
}

/// What a flight leaves.
pub struct PathRun {
    /// daemon.csv, as the daemon writes it.
    pub daemon_csv: String,
    /// (trajectory time, position error m, orientation error rad) while
    /// tracking, on the plant's true end-effector.
    pub errors: Vec<(f64, f64, f64)>,
    /// The supervisor's states in order.
    pub states: Vec<State>,
    pub sim_seconds: f64,
}

/// Every IDLE_WAKE of simulated time the daemon ticks without a sample.
const IDLE_WAKE: f64 = 0.05;

struct Rig {
    core: Companion,
    view: FcuView,
    clock: TickClock,
    vehicle: Vehicle,
    csv: String,
    seq: u8,
    sys: u8,
}

impl Rig {
    /// The vehicle's messages into the companion's view.
    fn hear(&mut self, msgs: &[MavMessage], now: f64) {
        for m in msgs {
            let h = MavHeader {
                system_id: u32::from(self.sys),
                component_id: 1,
                sequence: self.seq,
            };
            self.seq = self.seq.wrapping_add(1);
            self.view.update(&h, m, now);
        }
    }

    /// What the companion sent, delivered.
    fn deliver(&mut self, out: Outbox, t: f64) {
        for m in &out.to_fcu {
            let replies = self.vehicle.receive(t, (self.sys, COMPANION_COMPONENT), m);
            self.hear(&replies, t);
        }
        if let Some(s) = out.servo {
            let _ = self.vehicle.servo_line(&aeromanip::ssc32::encode(&s));
        }
        if let Some(row) = out.log {
            let _ = writeln!(self.csv, "{row}");
        }
    }

    fn command(&mut self, t: f64, command: MavCmd, p: [f32; 7]) -> MavResult {
        let st = self.core.observe(&self.view, t, true);
        let c = COMMAND_LONG_DATA {
            param1: p[0],
            param2: p[1],
            command,
            target_system: self.sys,
            target_component: COMPANION_COMPONENT,
            ..Default::default()
        };
        let now = Now {
            t,
            status: st,
            view: &self.view,
            time_boot_ms: (t * 1e3) as u32,
            timing: LoopTiming::default(),
        };
        let mut out = Outbox::default();
        let r = self.core.command(&c, &now, &mut out).result;
        self.deliver(out, t);
        r
    }

    /// One daemon tick at t (fresh when a new sample came).
    fn tick(&mut self, t: f64, dt: f64) {
        let st = self.core.observe(&self.view, t, true);
        let tick = self.clock.next(self.view.sample_time, dt, t);
        let mut out = Outbox::default();
        self.core.tick(&tick, &self.view, &st, &mut out);
        self.deliver(out, t);
    }
}

/// The companion's configuration for lockstep at the SITL's rate.
fn daemon_config(vehicle: &Config, sitl: &SitlConfig) -> Config {
    let mut cfg = vehicle.clone();
    cfg.daemon.tick = TickSource::Telemetry;
    cfg.daemon.telemetry_hz = sitl.rate_hz;
    cfg
}

pub fn fly(
    sitl: &SitlConfig,
    vehicle: &Config,
    trajectories: Vec<Trajectory>,
    script: &Script,
) -> Result<PathRun> {
    let cfg = daemon_config(vehicle, sitl);
    let dt = 1.0 / sitl.rate_hz;
    let mut rig = Rig {
        core: Companion::new(cfg.clone(), trajectories),
        view: FcuView::new(cfg.environment.gravity),
        clock: TickClock::default(),
        vehicle: Vehicle::new(sitl, vehicle, sitl.system_id, script.seed),
        csv: format!("{}\n", log::HEADER),
        seq: 0,
        sys: sitl.system_id,
    };
    let mut errors = Vec::new();
    let mut states = vec![State::Idle];
    let (mut asked_streams, mut took_off, mut started, mut landing) = (false, false, false, false);
    let mut fired = [!script.events; 3];
    let mut last_wake = f64::NEG_INFINITY;
    let n = (script.limit / dt) as u64;
    for k in 0..n {
        let t = k as f64 * dt;
        let v = &mut rig.vehicle;
        v.sense(dt);
        v.events(t, dt);
        v.step_servos(t, dt);
        let mut rotors = v.control(t, dt);
        let (msgs, imu) = v.telemetry(t);
        rig.hear(&msgs, t);
        if !asked_streams && rig.view.system_id.is_some() {
            asked_streams = true;
            let reqs = to_fcu::stream_requests(rig.sys, cfg.daemon.telemetry_hz);
            rig.deliver(
                Outbox {
                    to_fcu: reqs,
                    ..Default::default()
                },
                t,
            );
        }
        let state = rig.core.state();
        let tt = rig.core.trajectory_time(t);
        if !took_off && rig.view.system_id.is_some() && rig.view.landed && t > 1.0 {
            took_off = true;
            if rig.command(t, MavCmd::MAV_CMD_NAV_TAKEOFF, [0.0; 7])
                != MavResult::MAV_RESULT_IN_PROGRESS
            {
                bail!("t = {t:.3}: take-off refused");
            }
        } else if took_off && !started && state == State::Hovering {
            started = true;
            rig.command(t, MavCmd::MAV_CMD_MISSION_START, [0.0; 7]);
        } else if started
            && !landing
            && (state == State::Hovering || script.track_for.is_some_and(|d| tt >= d))
        {
            landing = true;
            rig.command(t, MavCmd::MAV_CMD_NAV_LAND, [0.0; 7]);
        }
        if state == State::Tracking {
            paper_events(&mut rig, &mut fired, t, tt);
        }
        if imu {
            rig.tick(t, dt);
            // Strict lockstep: the answer flies this tick.
            rotors = rig.vehicle.control(t, 0.0);
        } else if t - last_wake >= IDLE_WAKE {
            last_wake = t;
            rig.tick(t, dt);
        }
        if rig.core.state() == State::Tracking {
            if let Some(r) = rig.core.reference() {
                let (pe, re) = rig.vehicle.plant.end_effector();
                let tt = rig.core.trajectory_time(t);
                errors.push((tt, (pe - r.p).norm(), rotation_angle_between(&re, &r.r)));
            }
        }
        if states.last() != Some(&rig.core.state()) {
            states.push(rig.core.state());
        }
        rig.vehicle.step_plant(dt, rotors);
        if landing && rig.core.state() == State::Idle {
            return Ok(PathRun {
                daemon_csv: rig.csv,
                errors,
                states,
                sim_seconds: t,
            });
        }
    }
    bail!(
        "the flight did not end within {} s (states {states:?}; the FCU: {:?})",
        script.limit,
        rig.vehicle.fcu.journal
    )
}

/// The demo's events: the actuator loss, the pick and the release.
fn paper_events(rig: &mut Rig, fired: &mut [bool; 3], t: f64, tt: f64) {
    if tt >= 15.0 && !fired[0] {
        fired[0] = true;
        let m = MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
            param1: 101.0, // FAILURE_UNIT_SYSTEM_MOTOR
            param2: 3.0,   // FAILURE_TYPE_SLOW
            command: MavCmd::MAV_CMD_INJECT_FAILURE,
            target_system: rig.sys,
            target_component: 1,
            ..Default::default()
        });
        let replies = rig.vehicle.receive(t, (255, 190), &m);
        rig.hear(&replies, t);
    }
    for (i, at, close) in [(1, 20.0, 1.0), (2, 40.0, 0.0)] {
        if tt >= at && !fired[i] {
            fired[i] = true;
            rig.command(
                t,
                MavCmd::MAV_CMD_DO_GRIPPER,
                [1.0, close, 0.0, 0.0, 0.0, 0.0, 0.0],
            );
        }
    }
}

/// RMS of the position and orientation errors from trajectory time `from`.
pub fn rms_after(errors: &[(f64, f64, f64)], from: f64) -> (f64, f64) {
    let after: Vec<_> = errors.iter().filter(|e| e.0 >= from).collect();
    let n = after.len().max(1) as f64;
    let p = (after.iter().map(|e| e.1 * e.1).sum::<f64>() / n).sqrt();
    let o = (after.iter().map(|e| e.2 * e.2).sum::<f64>() / n).sqrt();
    (p, o)
}
