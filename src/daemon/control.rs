//! The control task: the I/O shell around the core's [`Companion`]. It
//! waits for the tick (a timer, or each HIGHRES_IMU sample in lockstep),
//! hands the core the FCU view, the commands, the targets and the time,
//! and sends what the core's outbox holds: setpoints and requests to the
//! FCU, ACKs and telemetry to the ground stations, moves to the servos,
//! rows to daemon.csv. No control or kinematics arithmetic lives here.

use super::commands::Desk;
use super::{CommandRequest, ParamRequest, Shared, TargetUpdate};
use aeromanip::config::{Config, TickSource};
use aeromanip::flight::cmd::Now;
use aeromanip::flight::demo_flight::{self, DemoFlight};
use aeromanip::flight::session::FcuRequest;
use aeromanip::flight::telemetry::{self, LoopTiming};
use aeromanip::flight::tick_clock::TickClock;
use aeromanip::flight::{log, profile, to_fcu, Companion, FcuView, Outbox, Tick};
use aeromanip::mav::dialect::{MavCmd, MavResult};
use aeromanip::mav::MavMessage;
use aeromanip::mav::{AUTOPILOT_COMPONENT, COMPANION_COMPONENT};
use aeromanip::supervisor::{State, Status};
use aeromanip::trajectory::Trajectory;
use anyhow::{Context, Result};
use std::io::Write;
use std::path::Path;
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
    /// The control clock (the FCU's in lockstep), s.
    pub time: f64,
    pub ticks: u64,
    pub overruns: u64,
    pub fcu_system: Option<u8>,
    pub servo_alive: bool,
    /// The FCU's view: armed, and landed.
    pub fcu_armed: bool,
    pub fcu_landed: bool,
    /// The scripted flight: None while it runs (or without one), then
    /// whether it ended well.
    pub script_ended: Option<bool>,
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
            script_ended: None,
        }
    }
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

/// What one tick of the core leaves for the shell to send and publish.
struct Stepped {
    out: Outbox,
    tick: Tick,
    status: Status,
    /// When the newest HIGHRES_IMU arrived (the daemon's clock).
    sample_arrived: Option<f64>,
    fcu_system: Option<u8>,
    /// The core ran this tick (lockstep holds it until the servos answer).
    ran: bool,
}

/// Stream requests to a silent FCU are repeated this often, s.
const STREAM_REQUEST_EVERY: f64 = 5.0;
/// In lockstep, how long a move may take to reach the servo port.
const SERVO_WAIT: Duration = Duration::from_millis(20);
/// In lockstep, wake up this often without a sample to keep commands going.
const IDLE_WAKE: Duration = Duration::from_millis(50);

pub struct Links {
    pub to_fcu: mpsc::Sender<MavMessage>,
    pub to_gcs: mpsc::Sender<MavMessage>,
    pub servo_tx: std::sync::mpsc::Sender<aeromanip::ssc32::Command>,
    pub servo_alive: Arc<AtomicBool>,
    pub servo_handled: Arc<std::sync::atomic::AtomicU64>,
    pub servo_written: Arc<std::sync::atomic::AtomicU64>,
    pub servo_polls: Arc<std::sync::Mutex<aeromanip::ssc32::poll_monitor::PollCounts>>,
    pub state_tx: watch::Sender<Snapshot>,
    pub cfg_rx: watch::Receiver<Config>,
    pub params_tx: mpsc::Sender<ParamRequest>,
}

/// Asked to stop, the loop goes on until the FCU flies on its own: an FCU
/// armed in the offboard mode is asked for the mode `leave_request` names
/// (landing on the ground or while landing, else the failsafe action's)
/// every REQUEST_AGAIN, the ground stations told, and the loop keeps flying
/// until the FCU leaves the offboard mode (or disarms) or LEAVE_WAIT passes.
#[derive(Debug, Default)]
struct Leaving {
    since: Option<f64>,
    asked: Option<f64>,
}

impl Leaving {
    const LEAVE_WAIT: f64 = 3.0;
    const REQUEST_AGAIN: f64 = 0.5;

    /// Whether the loop may end now; adds the request to `out`.
    fn step(
        &mut self,
        core: &Companion,
        v: &FcuView,
        sys: Option<u8>,
        now: f64,
        out: &mut Outbox,
    ) -> bool {
        let Some(since) = self.since else {
            return false;
        };
        let Some(req) = core.leave_request(v) else {
            if self.asked.is_some() {
                tracing::info!(waited = now - since, "stopping: the FCU flies on its own");
            }
            return true;
        };
        if now - since > Self::LEAVE_WAIT {
            tracing::warn!(waited = now - since, "stopping: the FCU never left the offboard mode; its offboard-loss failsafe will act");
            return true;
        }
        if self.asked.is_none_or(|a| now - a >= Self::REQUEST_AGAIN) {
            if self.asked.is_none() {
                let p = core.config().daemon.profile;
                let lands = req == FcuRequest::SetMode(profile::land(p));
                let what = if lands { "land" } else { "hold" };
                tracing::warn!(request = ?req, "stopping: asking the FCU to {what}");
                out.say(
                    aeromanip::mav::dialect::MavSeverity::MAV_SEVERITY_WARNING,
                    &format!("companion stopping in flight: FCU asked to {what}"),
                );
            }
            self.asked = Some(now);
            out.to_fcu.push(to_fcu::request(sys.unwrap_or(1), &req));
        }
        false
    }
}

pub struct ControlTask {
    core: Companion,
    shared: Arc<Shared>,
    links: Links,
    desk: Desk,
    log: Option<std::io::BufWriter<std::fs::File>>,
    clock: TickClock,
    stats: TickStats,
    ticks: u64,
    overruns: u64,
    last_telemetry: f64,
    /// The last report with the slow part (and the timing's window start).
    last_full_telemetry: f64,
    last_stream_request: f64,
    streams_requested: bool,
    /// The sample the last lockstep answer was for.
    answered: Option<u32>,
    /// Moves were written with no answer to count them in yet.
    servo_count_due: bool,
    /// The demo's flight, run inside the ticks, and the replies it waits for.
    script: Option<DemoFlight>,
    script_replies: Vec<(MavCmd, tokio::sync::oneshot::Receiver<MavResult>)>,
    /// Whether it ended well, once it has ended.
    script_ended: Option<bool>,
}

impl ControlTask {
    pub fn new(
        cfg: Config,
        trajectories: Vec<Trajectory>,
        log_dir: &Path,
        shared: Arc<Shared>,
        links: Links,
        script: Option<DemoFlight>,
    ) -> Result<Self> {
        std::fs::create_dir_all(log_dir)
            .with_context(|| format!("{}: cannot create", log_dir.display()))?;
        let path = log_dir.join("daemon.csv");
        let mut log = std::io::BufWriter::new(
            std::fs::File::create(&path)
                .with_context(|| format!("{}: cannot create", path.display()))?,
        );
        writeln!(log, "{}", log::HEADER)?;
        let planned = cfg.ik.references == aeromanip::config::References::Planned;
        let mut core = Companion::new(cfg, trajectories);
        if planned {
            let started = std::time::Instant::now();
            core.plan_trajectories().map_err(|(name, why)| {
                anyhow::anyhow!("ik.references = \"planned\": trajectory {name}: {why}")
            })?;
            tracing::info!(
                plan_s = started.elapsed().as_secs_f64(),
                "every trajectory planned"
            );
        }
        let t = core.trajectory();
        tracing::info!(trajectory = %t.name, duration = t.duration(), log = %path.display(), "control task ready");
        Ok(ControlTask {
            core,
            desk: Desk::new(links.params_tx.clone()),
            shared,
            links,
            log: Some(log),
            clock: TickClock::default(),
            stats: TickStats::default(),
            ticks: 0,
            overruns: 0,
            last_telemetry: f64::NEG_INFINITY,
            last_full_telemetry: f64::NEG_INFINITY,
            last_stream_request: f64::NEG_INFINITY,
            streams_requested: false,
            answered: None,
            servo_count_due: false,
            script,
            script_replies: Vec::new(),
            script_ended: None,
        })
    }

    fn timer(&self) -> tokio::time::Interval {
        let period = Duration::from_secs_f64(1.0 / self.core.config().daemon.rate_hz);
        let mut timer = tokio::time::interval(period);
        timer.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
        timer
    }

    pub async fn run(
        mut self,
        mut cmds: mpsc::Receiver<CommandRequest>,
        mut targets: mpsc::Receiver<TargetUpdate>,
        mut stop: watch::Receiver<bool>,
    ) -> Result<()> {
        let mut timer = self.timer();
        let lockstep = self.core.config().daemon.tick == TickSource::Telemetry;
        let shared = self.shared.clone();
        let mut leaving = Leaving::default();
        loop {
            tokio::select! {
                _ = shared.sample.notified(), if lockstep => {}
                _ = timer.tick(), if !lockstep => {}
                _ = tokio::time::sleep(IDLE_WAKE), if lockstep => {}
                _ = stop.changed(), if leaving.since.is_none() => leaving.since = Some(shared.now()),
            }
            let started = Instant::now();
            let rate = self.core.config().daemon.rate_hz;
            // The view is held only while the core decides (no await): the
            // router waits at most one tick's computation.
            let (mut s, done) = {
                let view = shared.view.lock().unwrap();
                let mut s = self.step(&view, shared.now(), lockstep, &mut cmds, &mut targets);
                let done = leaving.step(&self.core, &view, s.fcu_system, shared.now(), &mut s.out);
                if lockstep && s.ran {
                    self.answer_sample(&view, &mut s.out);
                }
                (s, done)
            };
            if done {
                self.send(std::mem::take(&mut s.out), lockstep).await;
                break;
            }
            if self.core.config().daemon.rate_hz != rate {
                timer = self.timer();
                tracing::info!(
                    rate_hz = self.core.config().daemon.rate_hz,
                    "control rate changed"
                );
            }
            let flew = s.out.flew;
            let queued = self.send(s.out, lockstep).await;
            if let (true, Some(arrived)) = (flew, s.sample_arrived) {
                self.latency(queued - arrived);
            }
            self.publish(&s.tick, s.fcu_system, &s.status, started, lockstep);
        }
        // Then setpoints simply stop (never re-sent), the arm holds.
        if let Some(hold) = self.core.servo_hold() {
            let _ = self.links.servo_tx.send(hold);
        }
        if let Some(mut l) = self.log.take() {
            l.flush()?;
        }
        tracing::info!(
            ticks = self.ticks,
            overruns = self.overruns,
            "control task stopped"
        );
        Ok(())
    }

    /// One tick of the core: parameters, stream requests, commands, targets,
    /// the tick itself, long commands' progress, telemetry.
    fn step(
        &mut self,
        view: &FcuView,
        now: f64,
        lockstep: bool,
        cmds: &mut mpsc::Receiver<CommandRequest>,
        targets: &mut mpsc::Receiver<TargetUpdate>,
    ) -> Stepped {
        let alive = self.links.servo_alive.load(Ordering::Relaxed);
        let status = self.core.observe(view, now, alive);
        self.core
            .set_gcs_heard(*self.shared.gcs_heard.lock().unwrap());
        self.parameters();
        let mut out = Outbox::default();
        self.request_streams(view, &status, now, &mut out);
        if lockstep && self.answered.is_none() && !(alive && view.seen.contains_key(&105)) {
            // Lockstep holds the SITL at t = 0 until the first answer: the
            // core starts on the first sample once the servo controller
            // answers (judged on the wall clock), so that every run starts
            // from the same state.
            return Stepped {
                out,
                tick: Tick {
                    t: 0.0,
                    dt: 0.0,
                    fresh: false,
                    now,
                },
                status,
                sample_arrived: None,
                fcu_system: view.system_id,
                ran: false,
            };
        }
        let t = if lockstep { view.sample_time } else { now };
        let tick = self.clock.next(t, 1.0 / self.core.tick_rate(), now);
        while let Ok(req) = cmds.try_recv() {
            let n = self.now(&tick, &status, view);
            self.desk.handle(req, &mut self.core, &n, now, &mut out);
        }
        while let Ok(u) = targets.try_recv() {
            self.core.target(&u.msg, u.from, tick.t, now, &mut out);
        }
        // Before the tick, so that its commands to the FCU reach it before
        // the tick's answer does.
        if tick.fresh && self.script.is_some() {
            let n = self.now(&tick, &status, view);
            self.run_script(&n, now, &mut out);
        }
        self.core.tick(&tick, view, &status, &mut out);
        self.desk.progress(&self.core, tick.t, now, &mut out);
        self.telemetry(view, now, &mut out);
        Stepped {
            out,
            tick,
            status,
            sample_arrived: view.seen.get(&105).map(|s| s.last),
            fcu_system: view.system_id,
            ran: true,
        }
    }

    /// The scripted flight's step: the results of its commands, then what
    /// it asks for now, issued as a ground station's commands would be.
    fn run_script(&mut self, n: &Now, wall: f64, out: &mut Outbox) {
        let Some(script) = self.script.as_mut() else {
            return;
        };
        self.script_replies
            .retain_mut(|(cmd, rx)| match rx.try_recv() {
                Ok(r) => {
                    script.result(*cmd, r);
                    false
                }
                Err(tokio::sync::oneshot::error::TryRecvError::Empty) => true,
                Err(_) => false,
            });
        let state = self.core.state();
        let tt = self.core.trajectory_time(n.t);
        for action in script.step(n.t, state, tt) {
            tracing::info!(t = n.t, ?action, "scripted flight");
            match action {
                demo_flight::Action::Companion(command, p) => {
                    let (tx, rx) = tokio::sync::oneshot::channel();
                    self.script_replies.push((command, rx));
                    let req = CommandRequest {
                        cmd: to_fcu::command_long(command, p, 0, COMPANION_COMPONENT),
                        from: (255, 0),
                        reply: Some(tx),
                        int: false,
                    };
                    self.desk.handle(req, &mut self.core, n, wall, out);
                }
                demo_flight::Action::Fcu(command, p) => {
                    let sys = n.view.system_id.unwrap_or(1);
                    out.to_fcu
                        .push(MavMessage::COMMAND_LONG(to_fcu::command_long(
                            command,
                            p,
                            sys,
                            AUTOPILOT_COMPONENT,
                        )));
                }
            }
        }
        if script.finished() && self.script_ended.is_none() {
            let ok = script.phase == demo_flight::Phase::Done;
            match &script.phase {
                demo_flight::Phase::Failed(why) => {
                    tracing::error!(t = n.t, why = %why, "scripted flight failed")
                }
                _ => tracing::info!(t = n.t, "scripted flight done"),
            }
            self.script_ended = Some(ok);
        }
    }

    /// Lockstep: the tick's answer to a new sample goes last, after
    /// everything else the tick sends the FCU (which the SITL then takes at
    /// this tick, every run): its setpoint, or the LOCKSTEP marker when it
    /// sent none, so that the SITL's plant waits for every tick.
    fn answer_sample(&mut self, v: &FcuView, out: &mut Outbox) {
        if !v.seen.contains_key(&105) || self.answered == Some(v.sample_ms) {
            return;
        }
        self.answered = Some(v.sample_ms);
        let setpoint = out.to_fcu.iter().position(
            |m| matches!(m, MavMessage::SET_ATTITUDE_TARGET(d) if d.time_boot_ms == v.sample_ms),
        );
        let answer = match setpoint {
            Some(i) => out.to_fcu.remove(i),
            None => to_fcu::lockstep_answer(
                v.sample_ms,
                self.links.servo_written.load(Ordering::Acquire),
            ),
        };
        out.to_fcu.push(answer);
    }

    /// A new parameter set (live ones now), and what waited for the ground.
    fn parameters(&mut self) {
        if self.links.cfg_rx.has_changed().unwrap_or(false) {
            let new = self.links.cfg_rx.borrow_and_update().clone();
            self.core.apply_config(new);
        }
        self.core.on_ground_housekeeping();
        if std::mem::take(&mut self.core.telemetry_changed) {
            self.streams_requested = false;
        }
    }

    /// The control streams, once the FCU is known, and again while it is
    /// silent (on the companion's clock: the FCU's may have stopped).
    fn request_streams(&mut self, v: &FcuView, st: &Status, now: f64, out: &mut Outbox) {
        let Some(sys) = v.system_id else { return };
        // Again while the link is down, or while a stream the loops need
        // arrives below the minimum: an FCU that rebooted (PX4 SITL
        // restarted) is back at its default rates (30 Hz position).
        let short = to_fcu::starved(v, now);
        let again = now - self.last_stream_request > STREAM_REQUEST_EVERY
            && (!st.fcu_link || !st.fcu_stream || short.is_some());
        if self.streams_requested && again && st.fcu_link {
            tracing::warn!(
                starved = short.as_deref().unwrap_or(""),
                "a stream the loops need fell below its minimum: asking for the streams again"
            );
        }
        if !self.streams_requested || again {
            let hz = self.core.config().daemon.telemetry_hz;
            if !self.streams_requested {
                tracing::info!(hz, "asking the FCU for the streams the loops need");
            }
            self.streams_requested = true;
            self.last_stream_request = now;
            out.to_fcu.extend(to_fcu::stream_requests(sys, hz));
        }
    }

    fn now<'a>(&self, tick: &Tick, st: &Status, view: &'a FcuView) -> Now<'a> {
        Now {
            t: tick.t,
            status: *st,
            view,
            time_boot_ms: (tick.now * 1e3) as u32,
            timing: self.timing(tick.now),
        }
    }

    fn timing(&self, now: f64) -> LoopTiming {
        let s = &self.stats;
        let period = (now - self.last_full_telemetry).max(1e-3);
        let mean = |sum: f64, n: u64| if n > 0 { sum / n as f64 * 1e3 } else { 0.0 };
        LoopTiming {
            loop_rate_hz: if period.is_finite() {
                s.ticks as f64 / period
            } else {
                0.0
            },
            tick_mean_ms: mean(s.sum_s, s.ticks),
            tick_max_ms: s.max_s * 1e3,
            latency_mean_ms: mean(s.latency_sum, s.latency_n),
            latency_max_ms: s.latency_max * 1e3,
            overruns: self.overruns,
        }
    }

    /// The companion's telemetry at daemon.gcs_telemetry_hz; its slow part
    /// (internals, timing) once a second.
    fn telemetry(&mut self, v: &FcuView, now: f64, out: &mut Outbox) {
        let hz = self.core.config().daemon.gcs_telemetry_hz;
        if hz <= 0.0 || now - self.last_telemetry < 1.0 / hz {
            return;
        }
        let full = now - self.last_full_telemetry >= telemetry::SLOW_EVERY - 0.5 / hz;
        let mut sample = self
            .core
            .telemetry_sample(v, (now * 1e3) as u32, self.timing(now));
        sample.servo_polls = *self.links.servo_polls.lock().unwrap();
        self.last_telemetry = now;
        if full {
            self.last_full_telemetry = now;
            self.stats = TickStats::default();
        }
        out.to_gcs
            .extend(telemetry::report(self.core.config(), &sample, full));
    }

    /// Everything the core asked for, in order; returns when the FCU's
    /// messages were queued (the daemon's clock).
    async fn send(&mut self, mut out: Outbox, lockstep: bool) -> f64 {
        // The move first: in lockstep it is on the port before the tick's
        // answer, and the count of moves written goes just before the
        // answer, so that the SITL takes it at the same tick every run.
        let moved = out.servo.is_some();
        if let Some(s) = out.servo.take() {
            let before = self.links.servo_handled.load(Ordering::Acquire);
            let _ = self.links.servo_tx.send(s);
            if lockstep {
                let start = Instant::now();
                while self.links.servo_handled.load(Ordering::Acquire) == before
                    && start.elapsed() < SERVO_WAIT
                {
                    std::thread::yield_now();
                }
            }
        }
        if lockstep && (moved || self.servo_count_due) {
            self.count_moves(&mut out);
        }
        for m in out.to_fcu {
            let _ = self.links.to_fcu.send(m).await;
        }
        let queued = self.shared.now();
        for m in out.to_gcs {
            // Ground stations never hold up the loop: a full queue drops.
            let _ = self.links.to_gcs.try_send(m);
        }
        if let (Some(row), Some(log)) = (out.log, self.log.as_mut()) {
            let _ = writeln!(log, "{row}");
        }
        queued
    }

    /// Lockstep: the moves written so far, in a SERVOMOVES count just
    /// before the tick's setpoint (or in the LOCKSTEP marker that answers).
    fn count_moves(&mut self, out: &mut Outbox) {
        let written = self.links.servo_written.load(Ordering::Acquire);
        let Some(last) = out.to_fcu.last_mut() else {
            // No answer this tick (an idle wake-up): say it with the next.
            self.servo_count_due = true;
            return;
        };
        self.servo_count_due = false;
        let ms = match last {
            MavMessage::NAMED_VALUE_INT(d) if to_fcu::is_lockstep_answer(d) => {
                d.value = written as i32;
                return;
            }
            MavMessage::SET_ATTITUDE_TARGET(d) => d.time_boot_ms,
            _ => {
                self.servo_count_due = true;
                return;
            }
        };
        let at = out.to_fcu.len() - 1;
        out.to_fcu.insert(at, to_fcu::servo_moves(ms, written));
    }

    /// From the sample's arrival to its setpoint queued for the FCU, s.
    fn latency(&mut self, l: f64) {
        let ts = &mut self.stats;
        ts.latency_n += 1;
        ts.latency_sum += l;
        ts.latency_max = ts.latency_max.max(l);
    }

    fn publish(
        &mut self,
        tick: &Tick,
        fcu_system: Option<u8>,
        st: &Status,
        started: Instant,
        lockstep: bool,
    ) {
        let mut snap = *self.links.state_tx.borrow();
        snap.state = self.core.state();
        snap.fcu_system = fcu_system;
        snap.servo_alive = st.servo_link;
        snap.fcu_armed = st.armed;
        snap.fcu_landed = st.landed;
        snap.script_ended = self.script_ended;
        if tick.fresh {
            let took = started.elapsed().as_secs_f64();
            self.ticks += 1;
            if !lockstep && took > 1.0 / self.core.config().daemon.rate_hz {
                self.overruns += 1;
            }
            let ts = &mut self.stats;
            ts.ticks += 1;
            ts.sum_s += took;
            ts.max_s = ts.max_s.max(took);
            snap.trajectory_time = self.core.trajectory_time(tick.t);
            snap.trajectory_duration = self.core.trajectory().duration();
            snap.time = tick.t;
            snap.ticks = self.ticks;
            snap.overruns = self.overruns;
        }
        let _ = self.links.state_tx.send(snap);
    }
}
