//! The emulated PX4 flight controller: modes, arming rules, the offboard
//! stream rules, commands and their acknowledgements, the telemetry schedule.
//! The MAVLink sockets are in [`crate::live`]; this is the logic.

pub mod ardupilot;
pub mod control;
pub mod estimate;
pub mod px4_mode;
pub mod px4_services;
pub mod setpoint;

use aeromanip::mav::dialect::*;
use aeromanip::mav::{status_text, AUTOPILOT_COMPONENT};
use control::{FcuController, FcuState};
use nalgebra::Vector3;
use serde::Deserialize;
use std::collections::BTreeMap;

pub use px4_mode::Px4Mode;
use setpoint::setpoint_of;
pub use setpoint::Setpoint;

/// Which autopilot the FCU behaves as.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum Personality {
    #[default]
    Px4,
    Ardupilot,
}

/// What PX4 does when the offboard stream stops (COM_OBL_RC_ACT).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum LossAction {
    /// Hold (COM_OBL_RC_ACT 5, AUTO.LOITER): hold where it is.
    Hold,
    Land,
}

/// Telemetry the FCU can stream, with PX4-like default intervals (s; None off).
pub const STREAMS: [(u32, Option<f64>); 10] = [
    (0, Some(1.0)),    // HEARTBEAT
    (1, Some(1.0)),    // SYS_STATUS
    (24, Some(1.0)),   // GPS_RAW_INT
    (33, Some(0.2)),   // GLOBAL_POSITION_INT
    (242, Some(2.0)),  // HOME_POSITION
    (245, Some(1.0)),  // EXTENDED_SYS_STATE
    (30, Some(0.02)),  // ATTITUDE
    (31, None),        // ATTITUDE_QUATERNION
    (32, Some(0.033)), // LOCAL_POSITION_NED
    (105, None),       // HIGHRES_IMU
];

/// The shortest interval PX4 SITL delivered when asked for 250 Hz (s):
/// LOCAL_POSITION_NED comes from the EKF at about 110-120 Hz, however much
/// faster it is asked for (ATTITUDE reached 175-220 Hz, HIGHRES_IMU 230).
fn fastest(id: u32) -> f64 {
    match id {
        32 => 1.0 / 120.0,
        _ => 1e-3,
    }
}

/// Something the plant must do because of a command.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Injected {
    /// MAV_CMD_INJECT_FAILURE on the motors: the actuator factor.
    ActuatorLoss(f64),
    /// MAV_CMD_INJECT_FAILURE on the servos: the SSC-32's line goes dead
    /// (true: FAILURE_TYPE_OFF) or comes back (false: FAILURE_TYPE_OK).
    ServoLineDead(bool),
}

pub struct Fcu {
    pub system_id: u8,
    pub loss_timeout: f64,
    pub loss_action: LossAction,
    pub injected_loss: f64,
    pub ctl: FcuController,
    pub gravity: f64,
    pub mode: Px4Mode,
    pub armed: bool,
    pub landed: bool,
    hold: Vector3<f64>,
    hold_yaw: f64,
    setpoint: Option<(f64, Setpoint)>,
    stream_start: Option<f64>,
    last_stream: f64,
    air_time: f64,
    ground_time: f64,
    /// When armed, and whether it has flown since.
    armed_at: f64,
    flew: bool,
    /// The mode AUTO.LAND was entered from: PX4 goes back to it after the
    /// landing's disarm (OFFBOARD included).
    before_land: Option<Px4Mode>,
    intervals: BTreeMap<u32, (Option<f64>, f64)>,
    /// STATUSTEXTs to send, oldest first.
    pub outbox: Vec<MavMessage>,
    /// Mode and arming changes, for the log.
    pub journal: Vec<(f64, String)>,
    pub injected: Vec<Injected>,
    /// ArduCopter's own state, when the FCU behaves as ArduCopter.
    pub ap: Option<ardupilot::ArduState>,
    /// The message being handled came on the link telemetry streams to
    /// (the daemon's); a REQUEST_DATA_STREAM from elsewhere sets the rates
    /// of that other link, which is not streamed.
    pub on_streamed_link: bool,
    /// PX4's parameters (ArduCopter has its own, in `ap`).
    pub params: px4_services::Params,
}

/// On the ground and still this long is landed, s.
pub const LAND_DETECT: f64 = 0.5;
/// PX4's COM_DISARM_LAND (after the landing is detected) and
/// COM_DISARM_PRFLT defaults, s.
pub const DISARM_LAND: f64 = 2.0;
pub const DISARM_PREFLIGHT: f64 = 10.0;
/// ArduCopter's LAND disarms this long after its land detector, s.
pub const AP_LAND_DISARM: f64 = 0.5;

fn ack(command: MavCmd, result: MavResult, to: (u8, u8)) -> MavMessage {
    MavMessage::COMMAND_ACK(COMMAND_ACK_DATA {
        command,
        result,
        progress: 0,
        result_param2: 0,
        target_system: to.0,
        target_component: to.1,
    })
}

impl Fcu {
    pub fn new(
        system_id: u8,
        loss_timeout: f64,
        loss_action: LossAction,
        injected_loss: f64,
        ctl: FcuController,
        gravity: f64,
    ) -> Self {
        Fcu {
            system_id,
            loss_timeout,
            loss_action,
            injected_loss,
            ctl,
            gravity,
            mode: Px4Mode::AutoLoiter,
            armed: false,
            landed: true,
            hold: Vector3::zeros(),
            hold_yaw: 0.0,
            setpoint: None,
            stream_start: None,
            last_stream: f64::NEG_INFINITY,
            air_time: 0.0,
            ground_time: 0.0,
            armed_at: 0.0,
            flew: false,
            before_land: None,
            intervals: STREAMS.iter().map(|&(id, iv)| (id, (iv, 0.0))).collect(),
            outbox: Vec::new(),
            journal: Vec::new(),
            injected: Vec::new(),
            ap: None,
            on_streamed_link: true,
            params: px4_services::Params::new(
                system_id,
                loss_timeout,
                loss_action == LossAction::Hold,
            ),
        }
    }

    /// The same FCU behaving as ArduCopter: booted in STABILIZE, nothing
    /// streamed but the heartbeat until asked.
    pub fn ardupilot(mut self, spec: ardupilot::ArduSpec) -> Self {
        self.mode = Px4Mode::Manual;
        self.intervals = ardupilot::initial_intervals();
        self.ap = Some(ardupilot::ArduState::new(spec));
        self
    }

    /// The mode's name in the autopilot's own words.
    pub fn mode_name(&self, m: Px4Mode) -> &'static str {
        if self.ap.is_some() {
            ardupilot::name(m)
        } else {
            m.name()
        }
    }

    /// LOCAL_POSITION_NED can be sent (ArduCopter: once the EKF has an origin).
    pub fn has_position(&self, t: f64) -> bool {
        self.ap.as_ref().is_none_or(|a| a.has_origin(t))
    }

    fn say(&mut self, t: f64, severity: MavSeverity, text: String) {
        self.journal.push((t, text.clone()));
        self.outbox.push(status_text(severity, &text));
    }

    fn set_mode(&mut self, t: f64, m: Px4Mode, s: &FcuState) {
        if m != self.mode {
            self.say(
                t,
                MavSeverity::MAV_SEVERITY_INFO,
                format!(
                    "mode {} -> {}",
                    self.mode_name(self.mode),
                    self.mode_name(m)
                ),
            );
        }
        if m.holds() || m == Px4Mode::AutoLand {
            self.hold = s.p;
            self.hold_yaw = control::yaw_of(&s.r);
        }
        if m == Px4Mode::AutoLand && self.mode != Px4Mode::AutoLand {
            self.before_land = Some(self.mode);
        }
        let changed = m != self.mode;
        self.mode = m;
        if changed {
            self.announce();
        }
    }

    /// PX4 sends a HEARTBEAT at once when its mode or arming changes (a
    /// hand-over to Hold was seen by the companion 55 ms after it asked),
    /// not only at its 1 Hz.
    fn announce(&mut self) {
        let hb = self.heartbeat();
        self.outbox.push(hb);
    }

    /// PX4's automatic disarms: COM_DISARM_LAND (2 s on the ground after a
    /// flight, in any mode) and COM_DISARM_PRFLT (10 s armed without taking
    /// off). After a landing PX4 goes back to the mode it landed from.
    fn auto_disarm(&mut self, t: f64) {
        if !(self.armed && self.landed) {
            return;
        }
        // ArduCopter disarms as soon as LAND has landed, and stays in LAND.
        let ap_landed = self.ap.is_some() && self.mode == Px4Mode::AutoLand && self.flew;
        let why = if ap_landed && self.ground_time >= LAND_DETECT + AP_LAND_DISARM {
            "Disarming: landed"
        } else if ap_landed {
            return;
        } else if self.flew && self.ground_time >= LAND_DETECT + DISARM_LAND {
            "Landing detected, disarmed"
        } else if !self.flew && t - self.armed_at >= DISARM_PREFLIGHT {
            "Disarmed: no takeoff"
        } else {
            return;
        };
        self.armed = false;
        self.journal.push((t, "disarmed".into()));
        self.say(t, MavSeverity::MAV_SEVERITY_INFO, why.into());
        if let (Px4Mode::AutoLand, Some(m), None) = (self.mode, self.before_land.take(), &self.ap) {
            self.journal.push((
                t,
                format!(
                    "mode {} -> {}",
                    self.mode_name(self.mode),
                    self.mode_name(m)
                ),
            ));
            self.mode = m;
        }
        self.announce();
    }

    /// A setpoint stream of at least 2 Hz has run for a second.
    pub fn stream_ok(&self, t: f64) -> bool {
        matches!(self.stream_start, Some(s) if t - s >= 1.0) && t - self.last_stream <= 0.5
    }

    /// Time since the last setpoint, s.
    pub fn setpoint_age(&self, t: f64) -> f64 {
        t - self.last_stream
    }

    /// A message from the link; returns the replies.
    pub fn handle(
        &mut self,
        t: f64,
        from: (u8, u8),
        msg: &MavMessage,
        s: &FcuState,
    ) -> Vec<MavMessage> {
        let ours = |sys: u8, comp: u8| {
            (sys == self.system_id || sys == 0) && (comp == AUTOPILOT_COMPONENT || comp == 0)
        };
        match msg {
            MavMessage::SET_ATTITUDE_TARGET(d) if ours(d.target_system, d.target_component) => {
                // A message PX4 takes as no setpoint does not feed the stream.
                let Some(sp) = setpoint_of(d) else {
                    return vec![];
                };
                if t - self.last_stream > 0.5 {
                    self.stream_start = Some(t);
                }
                self.last_stream = t;
                self.setpoint = Some((t, sp));
                vec![]
            }
            MavMessage::COMMAND_LONG(c) if ours(c.target_system, c.target_component) => {
                self.reply(t, from, c, s)
            }
            // PX4 takes these commands as COMMAND_INT too.
            MavMessage::COMMAND_INT(c) if ours(c.target_system, c.target_component) => {
                let c = aeromanip::mav::command_int_as_long(c);
                self.reply(t, from, &c, s)
            }
            _ if self.ap.is_some() => self.handle_ardupilot(t, from, msg),
            _ if !mavlink::Message::target_system_id(msg)
                .is_none_or(|s| s == self.system_id || s == 0) =>
            {
                vec![]
            }
            MavMessage::PARAM_REQUEST_LIST(_)
            | MavMessage::PARAM_REQUEST_READ(_)
            | MavMessage::PARAM_SET(_) => {
                let (out, changed) = self.params.handle(msg);
                if let Some(name) = changed {
                    self.param_changed(t, name);
                }
                out
            }
            _ => px4_services::mission(msg, from)
                .or_else(|| px4_services::timesync(msg, t, from))
                .into_iter()
                .collect(),
        }
    }

    /// A parameter set that changes behaviour: the offboard-loss pair.
    fn param_changed(&mut self, t: f64, name: &str) {
        let v = self.params.get(name).map_or(0.0, |v| v.as_f64());
        match name {
            "COM_OF_LOSS_T" => self.loss_timeout = v,
            "COM_OBL_RC_ACT" => {
                self.loss_action = if v == 4.0 {
                    LossAction::Land
                } else {
                    LossAction::Hold
                }
            }
            _ => {}
        }
        self.journal.push((t, format!("param {name} = {v}")));
    }

    /// What only ArduCopter takes: the companion's heartbeat (for the
    /// watch script), its parameters, REQUEST_DATA_STREAM (deprecated, and
    /// ArduPilot's stream mechanism still).
    #[allow(deprecated)]
    fn handle_ardupilot(&mut self, t: f64, from: (u8, u8), msg: &MavMessage) -> Vec<MavMessage> {
        let sys = self.system_id;
        let Some(ap) = self.ap.as_mut() else {
            return vec![];
        };
        match msg {
            MavMessage::HEARTBEAT(_) if from == (sys, aeromanip::mav::COMPANION_COMPONENT) => {
                ap.companion_seen = Some(t);
                vec![]
            }
            MavMessage::REQUEST_DATA_STREAM(r)
                if r.target_system == sys && self.on_streamed_link =>
            {
                let hz = if r.start_stop == 0 {
                    0.0
                } else {
                    f64::from(r.req_message_rate)
                };
                ap.note_rate(r.req_stream_id as u8, hz);
                let ids = ardupilot::group(r.req_stream_id as u8);
                self.set_rates(t, &ids, hz);
                vec![]
            }
            MavMessage::PARAM_REQUEST_READ(_)
            | MavMessage::PARAM_REQUEST_LIST(_)
            | MavMessage::PARAM_SET(_) => {
                let (out, streams) = ap.parameters(msg);
                if let Some((ids, hz)) = streams {
                    let ids = ids.to_vec();
                    self.set_rates(t, &ids, hz);
                }
                out
            }
            _ => vec![],
        }
    }

    /// A stream group's rate, as REQUEST_DATA_STREAM or an SRx_ parameter
    /// sets it (over any SET_MESSAGE_INTERVAL: what cut ArduCopter's
    /// ATTITUDE to 4 Hz when MAVProxy asked for its streams).
    fn set_rates(&mut self, t: f64, ids: &[u32], hz: f64) {
        for id in ids {
            let iv = (hz > 0.0).then(|| (1.0 / hz).max(fastest(*id)));
            self.intervals.insert(*id, (iv, t));
        }
    }

    fn reply(
        &mut self,
        t: f64,
        from: (u8, u8),
        c: &COMMAND_LONG_DATA,
        s: &FcuState,
    ) -> Vec<MavMessage> {
        let (result, extra) = self.command(t, c, s);
        let mut out = vec![ack(c.command, result, from)];
        if let Some(text) = extra {
            let sev = if result == MavResult::MAV_RESULT_ACCEPTED {
                MavSeverity::MAV_SEVERITY_INFO
            } else {
                MavSeverity::MAV_SEVERITY_WARNING
            };
            self.journal.push((t, text.clone()));
            out.push(status_text(sev, &text));
        }
        out
    }

    #[allow(deprecated)] // REQUEST_AUTOPILOT_CAPABILITIES: older ground stations send it.
    fn command(
        &mut self,
        t: f64,
        c: &COMMAND_LONG_DATA,
        s: &FcuState,
    ) -> (MavResult, Option<String>) {
        use MavResult::*;
        match c.command {
            MavCmd::MAV_CMD_COMPONENT_ARM_DISARM => {
                if c.param1 >= 0.5 {
                    if self.armed {
                        (MAV_RESULT_ACCEPTED, None)
                    } else if !self.landed {
                        (MAV_RESULT_DENIED, Some("Arming denied: not landed".into()))
                    } else if let Some(why) = self.not_armable(t) {
                        if self.ap.is_some() {
                            // ArduCopter says why in a STATUSTEXT.
                            (MAV_RESULT_FAILED, Some(why))
                        } else {
                            // PX4 says why in an event, not a STATUSTEXT.
                            self.journal.push((t, why));
                            (MAV_RESULT_TEMPORARILY_REJECTED, None)
                        }
                    } else {
                        self.armed = true;
                        self.announce();
                        self.armed_at = t;
                        self.flew = false;
                        self.ctl.reset();
                        self.journal.push((t, "armed".into()));
                        (
                            MAV_RESULT_ACCEPTED,
                            Some("Armed by external command".into()),
                        )
                    }
                } else if self.landed || (c.param2 - 21196.0).abs() < 0.5 {
                    self.armed = false;
                    self.announce();
                    self.journal.push((t, "disarmed".into()));
                    (
                        MAV_RESULT_ACCEPTED,
                        Some("Disarmed by external command".into()),
                    )
                } else {
                    (
                        MAV_RESULT_DENIED,
                        Some("Disarming denied: not landed".into()),
                    )
                }
            }
            MavCmd::MAV_CMD_DO_SET_MODE => self.set_mode_command(t, c, s),
            MavCmd::MAV_CMD_REQUEST_MESSAGE if self.ap.is_none() => {
                let m = match c.param1 {
                    148.0 => px4_services::autopilot_version(self.system_id),
                    242.0 => px4_services::home_position(t),
                    _ => return (MAV_RESULT_DENIED, None),
                };
                // After the ACK, as the protocol says.
                self.outbox.push(m);
                (MAV_RESULT_ACCEPTED, None)
            }
            MavCmd::MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES if self.ap.is_none() => {
                self.outbox
                    .push(px4_services::autopilot_version(self.system_id));
                (MAV_RESULT_ACCEPTED, None)
            }
            MavCmd::MAV_CMD_NAV_TAKEOFF if self.ap.is_none() => self.takeoff_command(t, c, s),
            MavCmd::MAV_CMD_NAV_LAND => {
                self.set_mode(t, Px4Mode::AutoLand, s);
                (MAV_RESULT_ACCEPTED, None)
            }
            MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL => {
                let id = c.param1 as u32;
                let Some(entry) = self.intervals.get_mut(&id) else {
                    return (
                        MAV_RESULT_DENIED,
                        Some(format!("Message {id} not streamed")),
                    );
                };
                let default = STREAMS.iter().find(|x| x.0 == id).and_then(|x| x.1);
                entry.0 = match c.param2 {
                    v if v < 0.0 => None,
                    0.0 => default,
                    v => Some((f64::from(v) * 1e-6).max(fastest(id))),
                };
                entry.1 = t;
                (MAV_RESULT_ACCEPTED, None)
            }
            MavCmd::MAV_CMD_INJECT_FAILURE => {
                // Unit 102 = servos (FAILURE_UNIT_SYSTEM_SERVO): type 0 OK
                // restores the servo line, any other type kills it.
                if c.param1 == 102.0 {
                    let dead = c.param2 != 0.0;
                    self.injected.push(Injected::ServoLineDead(dead));
                    let what = if dead {
                        "servo line dead"
                    } else {
                        "servo line restored"
                    };
                    self.journal.push((t, format!("injected: {what}")));
                    return (
                        MAV_RESULT_ACCEPTED,
                        Some(format!("Failure injected: {what}")),
                    );
                }
                // Unit 101 = motors; any failure type scales N by the configured factor.
                if (c.param1 - 101.0).abs() < 0.5 {
                    self.injected
                        .push(Injected::ActuatorLoss(self.injected_loss));
                    (
                        MAV_RESULT_ACCEPTED,
                        Some(format!(
                            "Failure injected: actuators x{}",
                            self.injected_loss
                        )),
                    )
                } else {
                    (MAV_RESULT_UNSUPPORTED, None)
                }
            }
            _ => (MAV_RESULT_UNSUPPORTED, None),
        }
    }

    /// Why PX4 (no RC, no manual control) refuses to arm in the current
    /// mode, if it does: measured with PX4 SITL, which arms in AUTO.LOITER
    /// and in OFFBOARD with a setpoint stream, and answers
    /// TEMPORARILY_REJECTED in AUTO.LAND, POSCTL and OFFBOARD without one.
    fn not_armable(&self, t: f64) -> Option<String> {
        if let Some(ap) = &self.ap {
            return ardupilot_not_armable(ap, self.mode, t);
        }
        match self.mode {
            Px4Mode::AutoLoiter | Px4Mode::AutoTakeoff | Px4Mode::AutoMission => None,
            Px4Mode::Offboard if self.stream_ok(t) => None,
            Px4Mode::Offboard => Some("Arming denied: no offboard setpoints".into()),
            m => Some(format!("Arming denied: {} not armable", m.name())),
        }
    }

    /// MAV_CMD_DO_SET_MODE as PX4's commander takes it: the custom mode only
    /// with MAV_MODE_FLAG_CUSTOM_MODE_ENABLED in param1 (without it, and
    /// for a NaN mode, ACCEPTED and nothing changes); OFFBOARD on the ground
    /// even before a stream (arming then waits for one), in the air only
    /// with one.
    fn set_mode_command(
        &mut self,
        t: f64,
        c: &COMMAND_LONG_DATA,
        s: &FcuState,
    ) -> (MavResult, Option<String>) {
        use MavResult::*;
        let custom = MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED.bits();
        if !c.param1.is_finite() || (c.param1 as u8) & custom == 0 || !c.param2.is_finite() {
            // PX4: ACCEPTED, nothing changes; ArduCopter: DENIED.
            let r = if self.ap.is_some() {
                MAV_RESULT_DENIED
            } else {
                MAV_RESULT_ACCEPTED
            };
            return (r, None);
        }
        if self.ap.is_some() {
            return self.ardupilot_set_mode(t, c.param2, s);
        }
        let m = Px4Mode::from_main_sub(c.param2, c.param3);
        match m {
            Px4Mode::Offboard if self.armed && !self.stream_ok(t) => (
                MAV_RESULT_DENIED,
                Some("Offboard rejected: no setpoint stream".into()),
            ),
            Px4Mode::Offboard | Px4Mode::Position | Px4Mode::AutoLand | Px4Mode::AutoLoiter => {
                self.set_mode(t, m, s);
                (MAV_RESULT_ACCEPTED, None)
            }
            _ => (
                MAV_RESULT_UNSUPPORTED,
                Some(format!("Mode {} not emulated", m.name())),
            ),
        }
    }

    /// MAV_CMD_NAV_TAKEOFF as PX4 takes it: AUTO.TAKEOFF to MIS_TAKEOFF_ALT
    /// above where it stands (param7, an AMSL altitude, when given), then
    /// AUTO.LOITER there. Disarmed it only changes the mode; arming starts
    /// the climb. In the air it is refused.
    fn takeoff_command(
        &mut self,
        t: f64,
        c: &COMMAND_LONG_DATA,
        s: &FcuState,
    ) -> (MavResult, Option<String>) {
        if !self.landed {
            return (
                MavResult::MAV_RESULT_DENIED,
                Some("Takeoff denied: already in air".into()),
            );
        }
        let default = self
            .params
            .get("MIS_TAKEOFF_ALT")
            .map_or(2.5, |v| v.as_f64());
        let climb = if c.param7.is_finite() {
            f64::from(c.param7) - px4_services::HOME.2 - s.p.z
        } else {
            default
        };
        if !(0.5..=100.0).contains(&climb) {
            return (
                MavResult::MAV_RESULT_DENIED,
                Some(format!("Takeoff denied: {climb:.1} m climb")),
            );
        }
        self.set_mode(t, Px4Mode::AutoTakeoff, s);
        self.hold = s.p + Vector3::new(0.0, 0.0, climb);
        self.hold_yaw = control::yaw_of(&s.r);
        (
            MavResult::MAV_RESULT_ACCEPTED,
            Some("Takeoff detected".into()),
        )
    }

    /// ArduCopter's DO_SET_MODE: the custom mode in param2; GUIDED needs a
    /// position; an unknown or unemulated mode FAILED.
    fn ardupilot_set_mode(
        &mut self,
        t: f64,
        custom: f32,
        s: &FcuState,
    ) -> (MavResult, Option<String>) {
        use MavResult::*;
        let whole = custom.fract() == 0.0 && (0.0..=255.0).contains(&custom);
        let Some(m) = whole.then(|| ardupilot::behaviour(custom as u32)).flatten() else {
            return (
                MAV_RESULT_FAILED,
                Some(format!("Mode {custom} not emulated")),
            );
        };
        if m == Px4Mode::AutoLoiter && !self.has_position(t) {
            return (
                MAV_RESULT_FAILED,
                Some("Mode change to GUIDED failed: requires position".into()),
            );
        }
        self.set_mode(t, m, s);
        (MAV_RESULT_ACCEPTED, None)
    }

    /// Message ids due at `t`.
    pub fn due(&mut self, t: f64) -> Vec<u32> {
        let mut out = Vec::new();
        for (id, (iv, next)) in self.intervals.iter_mut() {
            if let Some(iv) = iv {
                if t + 1e-9 >= *next {
                    out.push(*id);
                    *next = if t - *next > *iv {
                        t + *iv
                    } else {
                        *next + *iv
                    };
                }
            }
        }
        out
    }

    /// Streaming interval of a message, s.
    pub fn interval(&self, id: u32) -> Option<f64> {
        self.intervals.get(&id).and_then(|x| x.0)
    }

    /// One control step: rotor force commands (identical-rotor mixer).
    pub fn control(&mut self, t: f64, dt: f64, s: &FcuState, contacts: usize) -> [f64; 4] {
        // Land detector: the feet on the ground, still, for a while.
        if contacts >= 3 && s.v.norm() < 0.2 {
            self.ground_time += dt;
            self.air_time = 0.0;
        } else if contacts == 0 {
            self.air_time += dt;
            self.ground_time = 0.0;
        }
        if self.landed && self.air_time > 0.2 {
            self.landed = false;
            self.journal.push((t, "in air".into()));
        }
        if !self.landed && self.ground_time > LAND_DETECT {
            self.landed = true;
            self.journal.push((t, "landed".into()));
        }
        if self.armed && !self.landed {
            self.flew = true;
        }
        self.auto_disarm(t);
        if !self.armed {
            return [0.0; 4];
        }
        if self.ap.is_some() {
            self.companion_watch(t, s);
        }
        // Offboard loss (ArduCopter has none: GUID_TIMEOUT only levels it).
        if self.ap.is_none()
            && self.mode == Px4Mode::Offboard
            && self.setpoint_age(t) > self.loss_timeout
        {
            let to = match self.loss_action {
                LossAction::Hold => Px4Mode::AutoLoiter,
                LossAction::Land => Px4Mode::AutoLand,
            };
            self.say(
                t,
                MavSeverity::MAV_SEVERITY_WARNING,
                format!("Offboard lost, {}", to.name()),
            );
            self.set_mode(t, to, s);
        }
        let idle = 0.05;
        let (w_sp, throttle) = match self.mode {
            Px4Mode::Offboard if self.ap.is_some() => self.guided_nogps(t, dt, s, idle),
            Px4Mode::Offboard => match self.setpoint.clone() {
                Some((_, Setpoint::Rates { w, throttle })) => (w, throttle),
                Some((_, Setpoint::Attitude { r, throttle })) => {
                    (self.ctl.attitude_rates(s, &r), throttle)
                }
                None => (Vector3::zeros(), idle),
            },
            // As PX4's land detector: on ground contact the horizontal
            // control stops and the thrust goes to its minimum, so a
            // drifting estimate cannot tip the vehicle over a leg.
            Px4Mode::AutoLand if !self.landed && contacts > 0 => {
                let level =
                    nalgebra::Rotation3::from_axis_angle(&Vector3::z_axis(), control::yaw_of(&s.r))
                        .into_inner();
                (self.ctl.attitude_rates(s, &level), idle)
            }
            Px4Mode::AutoLand if !self.landed => {
                let (r, thr) = self.ctl.position(
                    s,
                    &self.hold,
                    Some(-self.ctl.gains.land_speed),
                    self.hold_yaw,
                    self.gravity,
                    dt,
                );
                (self.ctl.attitude_rates(s, &r), thr)
            }
            Px4Mode::AutoTakeoff => {
                if (self.hold - s.p).norm() < 0.15 {
                    let hold = self.hold;
                    self.set_mode(t, Px4Mode::AutoLoiter, s);
                    self.hold = hold;
                }
                let (r, thr) =
                    self.ctl
                        .position(s, &self.hold, None, self.hold_yaw, self.gravity, dt);
                (self.ctl.attitude_rates(s, &r), thr)
            }
            _ if self.landed => (Vector3::zeros(), idle),
            _ => {
                let (r, thr) =
                    self.ctl
                        .position(s, &self.hold, None, self.hold_yaw, self.gravity, dt);
                (self.ctl.attitude_rates(s, &r), thr)
            }
        };
        self.ctl.rates(s, w_sp, throttle.max(idle), dt)
    }

    /// The companion watch script: LAND when the companion's heartbeat
    /// stops while it flies the vehicle.
    fn companion_watch(&mut self, t: f64, s: &FcuState) {
        let lost = self.ap.as_ref().is_some_and(|a| a.companion_lost(t));
        if lost && self.armed && !self.landed && self.mode == Px4Mode::Offboard {
            self.say(
                t,
                MavSeverity::MAV_SEVERITY_CRITICAL,
                "AMW: companion lost, LAND".into(),
            );
            self.set_mode(t, Px4Mode::AutoLand, s);
        }
    }

    /// ArduCopter's GUIDED_NOGPS: the setpoint's attitude or rates, its
    /// thrust as a climb rate unless GUID_OPTIONS bit 3; after GUID_TIMEOUT
    /// without one, level at the current yaw holding the height.
    fn guided_nogps(&mut self, t: f64, dt: f64, s: &FcuState, idle: f64) -> (Vector3<f64>, f64) {
        let Some(ap) = self.ap.as_ref() else {
            return (Vector3::zeros(), idle);
        };
        let (thrust_is_thrust, timeout) = (ap.thrust_is_thrust(), ap.guid_timeout());
        let yaw = control::yaw_of(&s.r);
        let level = nalgebra::Rotation3::from_axis_angle(&Vector3::z_axis(), yaw).into_inner();
        let (w, throttle, climb) = match self.setpoint.clone() {
            Some((at, _)) if t - at > timeout => (self.ctl.attitude_rates(s, &level), 0.5, true),
            // No setpoint yet: idle on the ground, the height held in the air.
            None if self.landed => (self.ctl.attitude_rates(s, &level), 0.0, false),
            None => (self.ctl.attitude_rates(s, &level), 0.5, true),
            Some((_, Setpoint::Rates { w, throttle })) => (w, throttle, !thrust_is_thrust),
            Some((_, Setpoint::Attitude { r, throttle })) => {
                (self.ctl.attitude_rates(s, &r), throttle, !thrust_is_thrust)
            }
        };
        if !climb {
            return (w, throttle);
        }
        let vz = ardupilot::ArduState::climb_rate(throttle);
        let (_, thr) = self.ctl.position(s, &s.p, Some(vz), yaw, self.gravity, dt);
        (w, thr)
    }

    pub fn heartbeat(&self) -> MavMessage {
        let mut base = MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED;
        if self.ap.is_none() {
            base |= self.mode.base_mode_flags();
        }
        if self.armed {
            base |= MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED;
        }
        let (custom_mode, autopilot) = match self.ap {
            Some(_) => (
                ardupilot::custom_mode(self.mode),
                MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA,
            ),
            None => (self.mode.custom_mode(), MavAutopilot::MAV_AUTOPILOT_PX4),
        };
        MavMessage::HEARTBEAT(HEARTBEAT_DATA {
            custom_mode,
            mavtype: MavType::MAV_TYPE_QUADROTOR,
            autopilot,
            base_mode: base,
            system_status: if self.armed {
                MavState::MAV_STATE_ACTIVE
            } else {
                MavState::MAV_STATE_STANDBY
            },
            mavlink_version: 3,
        })
    }

    /// SYS_STATUS: everything healthy, pre-arm passed when it would arm now.
    pub fn sys_status(&self, t: f64) -> MavMessage {
        px4_services::sys_status(self.armed || (self.landed && self.not_armable(t).is_none()))
    }

    pub fn extended_sys_state(&self) -> MavMessage {
        MavMessage::EXTENDED_SYS_STATE(EXTENDED_SYS_STATE_DATA {
            vtol_state: MavVtolState::MAV_VTOL_STATE_MC,
            landed_state: if self.landed {
                MavLandedState::MAV_LANDED_STATE_ON_GROUND
            } else if self.mode == Px4Mode::AutoLand {
                MavLandedState::MAV_LANDED_STATE_LANDING
            } else {
                MavLandedState::MAV_LANDED_STATE_IN_AIR
            },
        })
    }
}

/// Why ArduCopter (no RC) refuses to arm now, if it does.
fn ardupilot_not_armable(ap: &ardupilot::ArduState, mode: Px4Mode, t: f64) -> Option<String> {
    if !ap.ready_to_arm(t) {
        return Some("PreArm: AHRS: waiting for home".into());
    }
    match mode {
        Px4Mode::AutoLand => Some("Arm: LAND mode not armable".into()),
        Px4Mode::AutoLoiter if !ap.has_origin(t) => Some("Arm: GUIDED requires position".into()),
        _ => None,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ned;
    use aeromanip::control::ThrustCurve;
    use control::FcuGains;
    use nalgebra::Matrix3;

    fn fcu() -> Fcu {
        let gains = FcuGains {
            attitude_p: [6.0; 3],
            rate_k: [20.0; 3],
            rate_i: [0.0; 3],
            max_rate: [3.0; 3],
            position_p: 1.0,
            velocity_p: 2.0,
            velocity_i: 0.0,
            max_velocity: 2.0,
            land_speed: 0.5,
            hover_throttle: 0.5,
            max_tilt: 0.5,
        };
        let curve = ThrustCurve {
            max_thrust: 40.0,
            model_factor: 0.0,
        };
        let ctl = FcuController::new(gains, Vector3::new(0.03, 0.03, 0.05), curve, 0.25, 0.02);
        Fcu::new(1, 0.5, LossAction::Hold, 0.5, ctl, 9.81)
    }

    fn still() -> FcuState {
        FcuState {
            p: Vector3::zeros(),
            v: Vector3::zeros(),
            r: Matrix3::identity(),
            w: Vector3::zeros(),
        }
    }

    fn target(q: [f32; 4], rates: [f32; 3], type_mask: AttitudeTargetTypemask) -> MavMessage {
        MavMessage::SET_ATTITUDE_TARGET(SET_ATTITUDE_TARGET_DATA {
            time_boot_ms: 0,
            q,
            body_roll_rate: rates[0],
            body_pitch_rate: rates[1],
            body_yaw_rate: rates[2],
            thrust: 0.6,
            target_system: 1,
            target_component: AUTOPILOT_COMPONENT,
            type_mask,
            thrust_body: [0.0; 3],
        })
    }

    #[test]
    fn a_nose_right_ned_attitude_target_becomes_a_negative_nwu_yaw() {
        let mut f = fcu();
        let half = 15f64.to_radians();
        let q = [half.cos() as f32, 0.0, 0.0, half.sin() as f32];
        let rates_ignored = AttitudeTargetTypemask::ATTITUDE_TARGET_TYPEMASK_BODY_ROLL_RATE_IGNORE
            | AttitudeTargetTypemask::ATTITUDE_TARGET_TYPEMASK_BODY_PITCH_RATE_IGNORE
            | AttitudeTargetTypemask::ATTITUDE_TARGET_TYPEMASK_BODY_YAW_RATE_IGNORE;
        assert!(f
            .handle(
                1.0,
                (255, 190),
                &target(q, [0.0; 3], rates_ignored),
                &still()
            )
            .is_empty());
        let Some((_, Setpoint::Attitude { r, throttle })) = f.setpoint.clone() else {
            panic!("no attitude setpoint")
        };
        assert!((throttle - 0.6).abs() < 1e-6);
        // −30° about NWU's up, written out.
        let (c, s) = (30f64.to_radians().cos(), 30f64.to_radians().sin());
        let expected = Matrix3::new(c, s, 0.0, -s, c, 0.0, 0.0, 0.0, 1.0);
        assert!((r - expected).abs().max() < 1e-6, "{r}");
        assert!((control::yaw_of(&r) + 30f64.to_radians()).abs() < 1e-6);
    }

    #[test]
    fn frd_rate_targets_become_flu_rates() {
        let mut f = fcu();
        let msg = target(
            [1.0, 0.0, 0.0, 0.0],
            [0.1, 0.2, 0.3],
            AttitudeTargetTypemask::ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE,
        );
        f.handle(1.0, (255, 190), &msg, &still());
        let Some((_, Setpoint::Rates { w, .. })) = f.setpoint.clone() else {
            panic!("no rate setpoint")
        };
        assert!((w - Vector3::new(0.1, -0.2, -0.3)).norm() < 1e-6, "{w}");
    }

    fn arm(f: &mut Fcu, t: f64) {
        let msg = MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
            param1: 1.0,
            param2: 0.0,
            param3: 0.0,
            param4: 0.0,
            param5: 0.0,
            param6: 0.0,
            param7: 0.0,
            command: MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
            target_system: 1,
            target_component: 1,
            confirmation: 0,
        });
        f.handle(t, (255, 190), &msg, &still());
        assert!(f.armed);
    }

    fn long(command: MavCmd, p1: f32, p7: f32) -> MavMessage {
        MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
            param1: p1,
            param7: p7,
            command,
            target_system: 1,
            target_component: 1,
            ..Default::default()
        })
    }

    #[test]
    fn like_px4_takeoff_climbs_to_mis_takeoff_alt_then_loiters_there() {
        let mut f = fcu();
        let ground = still();
        let out = f.handle(
            0.0,
            (255, 190),
            &long(MavCmd::MAV_CMD_NAV_TAKEOFF, 0.0, f32::NAN),
            &ground,
        );
        assert_eq!(result(&out), MavResult::MAV_RESULT_ACCEPTED);
        assert_eq!(f.mode, Px4Mode::AutoTakeoff);
        assert!((f.hold.z - 2.5).abs() < 1e-9, "{}", f.hold.z);
        arm(&mut f, 0.1);
        // Landed, it still climbs, where LOITER on the ground idles.
        let thrust: f64 = f.control(0.2, 0.01, &ground, 4).iter().sum();
        let mut idle = fcu();
        arm(&mut idle, 0.1);
        let idle: f64 = idle.control(0.2, 0.01, &ground, 4).iter().sum();
        assert!(thrust > 5.0 * idle, "{thrust} against {idle}");
        // At the altitude it holds in LOITER.
        let up = FcuState {
            p: Vector3::new(0.0, 0.0, 2.45),
            ..still()
        };
        f.landed = false;
        f.control(5.0, 0.01, &up, 0);
        assert_eq!((f.mode, f.hold.z), (Px4Mode::AutoLoiter, 2.5));
        // In the air a takeoff is refused.
        let out = f.handle(
            6.0,
            (255, 190),
            &long(MavCmd::MAV_CMD_NAV_TAKEOFF, 0.0, f32::NAN),
            &up,
        );
        assert_eq!(result(&out), MavResult::MAV_RESULT_DENIED);
    }

    #[test]
    fn like_px4_it_answers_what_ground_stations_ask_at_connect() {
        let mut f = fcu();
        let out = f.handle(
            0.0,
            (255, 190),
            &long(MavCmd::MAV_CMD_REQUEST_MESSAGE, 148.0, 0.0),
            &still(),
        );
        assert_eq!(result(&out), MavResult::MAV_RESULT_ACCEPTED);
        let Some(MavMessage::AUTOPILOT_VERSION(v)) = f.outbox.pop() else {
            panic!("no AUTOPILOT_VERSION")
        };
        assert!(v
            .capabilities
            .contains(MavProtocolCapability::MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE));
        let out = f.handle(
            0.0,
            (255, 190),
            &long(MavCmd::MAV_CMD_REQUEST_MESSAGE, 77.0, 0.0),
            &still(),
        );
        assert_eq!(result(&out), MavResult::MAV_RESULT_DENIED);
        // Setting COM_OF_LOSS_T changes what the offboard loss waits for.
        let set = MavMessage::PARAM_SET(PARAM_SET_DATA {
            param_value: 0.3,
            target_system: 1,
            target_component: 1,
            param_id: "COM_OF_LOSS_T".into(),
            param_type: MavParamType::MAV_PARAM_TYPE_REAL32,
        });
        let out = f.handle(0.0, (255, 190), &set, &still());
        assert!(matches!(&out[..], [MavMessage::PARAM_VALUE(v)] if v.param_value == 0.3));
        assert!((f.loss_timeout - 0.3).abs() < 1e-6);
        // Healthy and armable on the ground in LOITER; not in LAND.
        let MavMessage::SYS_STATUS(s) = f.sys_status(0.0) else {
            panic!()
        };
        assert!(s
            .onboard_control_sensors_health
            .contains(MavSysStatusSensor::MAV_SYS_STATUS_PREARM_CHECK));
        f.mode = Px4Mode::AutoLand;
        let MavMessage::SYS_STATUS(s) = f.sys_status(0.0) else {
            panic!()
        };
        assert!(!s
            .onboard_control_sensors_health
            .contains(MavSysStatusSensor::MAV_SYS_STATUS_PREARM_CHECK));
    }

    #[test]
    fn like_px4_it_disarms_after_landing_and_goes_back_to_offboard() {
        let mut f = fcu();
        arm(&mut f, 0.0);
        f.mode = Px4Mode::Offboard;
        f.loss_timeout = 100.0; // one setpoint stands for a stream here
        let sp = target(
            [1.0, 0.0, 0.0, 0.0],
            [0.0; 3],
            AttitudeTargetTypemask::ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE,
        );
        f.handle(0.0, (255, 190), &sp, &still());
        let dt = 0.01;
        // Fly a second, land in AUTO.LAND, stand on the ground.
        for k in 0..100 {
            f.control(k as f64 * dt, dt, &still(), 0);
        }
        assert!(!f.landed);
        f.set_mode(1.0, Px4Mode::AutoLand, &still());
        let mut t = 1.0;
        while f.armed && t < 10.0 {
            f.control(t, dt, &still(), 4);
            t += dt;
        }
        // 0.5 s to detect the landing, then COM_DISARM_LAND.
        assert!((t - (1.0 + 0.5 + DISARM_LAND)).abs() < 0.05, "{t}");
        assert_eq!(f.mode, Px4Mode::Offboard, "back to the mode it landed from");
    }

    #[test]
    fn like_px4_it_disarms_when_armed_and_never_taking_off() {
        let mut f = fcu();
        arm(&mut f, 0.0);
        let dt = 0.01;
        let mut t = 0.0;
        while f.armed && t < 20.0 {
            f.control(t, dt, &still(), 4);
            t += dt;
        }
        assert!((t - DISARM_PREFLIGHT).abs() < 0.05, "{t}");
        assert_eq!(f.mode, Px4Mode::AutoLoiter);
    }

    fn set_mode(base: f32, main: f32, sub: f32) -> MavMessage {
        MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
            param1: base,
            param2: main,
            param3: sub,
            command: MavCmd::MAV_CMD_DO_SET_MODE,
            target_system: 1,
            target_component: AUTOPILOT_COMPONENT,
            ..Default::default()
        })
    }

    fn result(out: &[MavMessage]) -> MavResult {
        let MavMessage::COMMAND_ACK(a) = &out[0] else {
            panic!("no COMMAND_ACK first: {out:?}")
        };
        a.result
    }

    #[test]
    fn set_mode_and_heartbeat_use_px4_numbers() {
        let mut f = fcu();
        let MavMessage::HEARTBEAT(h) = f.heartbeat() else {
            panic!()
        };
        assert_eq!(h.custom_mode, 0x0304_0000, "PX4 boots in AUTO.LOITER");
        let out = f.handle(2.0, (255, 190), &set_mode(1.0, 4.0, 6.0), &still());
        assert_eq!(result(&out), MavResult::MAV_RESULT_ACCEPTED);
        assert_eq!(f.mode, Px4Mode::AutoLand);
        let MavMessage::HEARTBEAT(h) = f.heartbeat() else {
            panic!()
        };
        assert_eq!(h.custom_mode, 0x0604_0000);
        assert!(f
            .journal
            .iter()
            .any(|(_, s)| s == "mode AUTO.LOITER -> AUTO.LAND"));
        // AUTO.RTL is a real mode the FCU does not emulate.
        let out = f.handle(3.0, (255, 190), &set_mode(1.0, 4.0, 5.0), &still());
        assert_eq!(result(&out), MavResult::MAV_RESULT_UNSUPPORTED);
        assert!(f
            .journal
            .iter()
            .any(|(_, s)| s == "Mode AUTO.RTL not emulated"));
    }

    #[test]
    fn like_px4_a_mode_or_arming_change_is_announced_by_a_heartbeat_at_once() {
        let heartbeats = |f: &mut Fcu| {
            f.outbox
                .drain(..)
                .filter_map(|m| match m {
                    MavMessage::HEARTBEAT(h) => Some(h.custom_mode),
                    _ => None,
                })
                .collect::<Vec<_>>()
        };
        let mut f = fcu();
        f.handle(1.0, (255, 190), &set_mode(1.0, 4.0, 6.0), &still());
        assert_eq!(heartbeats(&mut f), vec![0x0604_0000]);
        // The same mode again: no change, no heartbeat.
        f.handle(1.1, (255, 190), &set_mode(1.0, 4.0, 6.0), &still());
        assert!(heartbeats(&mut f).is_empty());
        f.handle(1.2, (255, 190), &set_mode(1.0, 4.0, 3.0), &still());
        heartbeats(&mut f);
        arm(&mut f, 2.0);
        assert_eq!(heartbeats(&mut f), vec![0x0304_0000]);
    }

    #[test]
    fn like_px4_a_custom_mode_needs_its_flag_and_a_nan_mode_is_nothing() {
        // PX4 SITL: ACCEPTED, and the mode stays (measured).
        let mut f = fcu();
        for msg in [
            set_mode(0.0, 4.0, 6.0),
            set_mode(1.0, f32::NAN, 0.0),
            set_mode(f32::NAN, 4.0, 6.0),
        ] {
            let out = f.handle(1.0, (255, 190), &msg, &still());
            assert_eq!(result(&out), MavResult::MAV_RESULT_ACCEPTED);
            assert_eq!(f.mode, Px4Mode::AutoLoiter);
        }
    }

    #[test]
    fn like_px4_it_takes_commands_as_command_int_too() {
        let mut f = fcu();
        let msg = MavMessage::COMMAND_INT(COMMAND_INT_DATA {
            param1: 1.0,
            param2: 4.0,
            param3: 6.0,
            command: MavCmd::MAV_CMD_DO_SET_MODE,
            target_system: 1,
            target_component: AUTOPILOT_COMPONENT,
            ..Default::default()
        });
        let out = f.handle(1.0, (255, 190), &msg, &still());
        assert_eq!(result(&out), MavResult::MAV_RESULT_ACCEPTED);
        assert_eq!(f.mode, Px4Mode::AutoLand);
    }

    fn arm_command() -> MavMessage {
        MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
            param1: 1.0,
            command: MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
            target_system: 1,
            target_component: 1,
            ..Default::default()
        })
    }

    fn arm_result(f: &mut Fcu, t: f64) -> MavResult {
        result(&f.handle(t, (255, 190), &arm_command(), &still()))
    }

    #[test]
    fn like_px4_it_arms_in_loiter_and_offboard_with_a_stream_only() {
        use MavResult::*;
        // PX4 SITL without RC (measured): AUTO.LAND and POSCTL refuse,
        // OFFBOARD is selectable on the ground before a stream but arms
        // only with one.
        let mut f = fcu();
        for (main, sub) in [(4.0, 6.0), (3.0, 0.0)] {
            f.handle(1.0, (255, 190), &set_mode(1.0, main, sub), &still());
            assert_eq!(
                arm_result(&mut f, 1.0),
                MAV_RESULT_TEMPORARILY_REJECTED,
                "{:?}",
                f.mode
            );
            assert!(!f.armed);
        }
        let out = f.handle(2.0, (255, 190), &set_mode(1.0, 6.0, 0.0), &still());
        assert_eq!(result(&out), MAV_RESULT_ACCEPTED);
        assert_eq!(f.mode, Px4Mode::Offboard);
        assert_eq!(arm_result(&mut f, 2.0), MAV_RESULT_TEMPORARILY_REJECTED);
        let sp = target(
            [1.0, 0.0, 0.0, 0.0],
            [0.0; 3],
            AttitudeTargetTypemask::ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE,
        );
        let mut t = 2.0;
        while t < 3.2 {
            f.handle(t, (255, 190), &sp, &still());
            t += 0.1;
        }
        assert_eq!(arm_result(&mut f, t), MAV_RESULT_ACCEPTED);
        // Armed, a stream that stopped: OFFBOARD is refused again.
        f.handle(t, (255, 190), &set_mode(1.0, 4.0, 3.0), &still());
        let out = f.handle(t + 1.0, (255, 190), &set_mode(1.0, 6.0, 0.0), &still());
        assert_eq!(result(&out), MAV_RESULT_DENIED);
        let mut g = fcu();
        assert_eq!(
            arm_result(&mut g, 0.0),
            MAV_RESULT_ACCEPTED,
            "AUTO.LOITER arms"
        );
    }

    #[test]
    fn the_daemons_setpoints_arrive_as_it_meant_them() {
        // A cross-check, not a borrowing: the daemon's NED/FRD encoding
        // against this FCU's decoding (pinned above to a known attitude).
        use aeromanip::control::Setpoint as Sent;
        use aeromanip::flight::to_fcu::setpoint;
        let mut f = fcu();
        let r = ned::from_zyx(0.4, -0.3, 0.2);
        let msg = setpoint(1, 0, &Sent::Attitude { r, throttle: 0.5 }).unwrap();
        f.handle(1.0, (1, 191), &msg, &still());
        let Some((_, Setpoint::Attitude { r: got, .. })) = f.setpoint.clone() else {
            panic!("no attitude setpoint")
        };
        assert!((got - r).abs().max() < 1e-6, "{got} vs {r}");
        let w = Vector3::new(0.3, -0.2, 0.1);
        let msg = setpoint(
            1,
            0,
            &Sent::Rates {
                body_rates: w,
                throttle: 0.5,
            },
        )
        .unwrap();
        f.handle(1.1, (1, 191), &msg, &still());
        let Some((_, Setpoint::Rates { w: got, .. })) = f.setpoint.clone() else {
            panic!("no rate setpoint")
        };
        assert!((got - w).norm() < 1e-6, "{got}");
    }

    fn ap() -> Fcu {
        fcu().ardupilot(ardupilot::ArduSpec {
            companion_watch: true,
            ..Default::default()
        })
    }

    fn ap_heartbeat(f: &Fcu) -> HEARTBEAT_DATA {
        let MavMessage::HEARTBEAT(h) = f.heartbeat() else {
            panic!()
        };
        h
    }

    #[test]
    fn as_arducopter_it_boots_in_stabilize_streaming_nothing_but_its_heartbeat() {
        let mut f = ap();
        let h = ap_heartbeat(&f);
        assert_eq!(h.autopilot, MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA);
        assert_eq!(h.custom_mode, ardupilot::STABILIZE);
        let due: Vec<u32> = (0..2000).flat_map(|k| f.due(k as f64 * 1e-3)).collect();
        assert!(due.iter().all(|&id| id == 0), "{due:?}");
        assert!(due.len() >= 2);
        // Asked by SET_MESSAGE_INTERVAL: streamed.
        let ask = MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
            param1: 30.0,
            param2: 10_000.0,
            command: MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL,
            target_system: 1,
            target_component: 1,
            ..Default::default()
        });
        f.handle(2.0, (255, 190), &ask, &still());
        assert_eq!(f.interval(30), Some(0.01));
        // A ground station's REQUEST_DATA_STREAM overrides it (as MAVProxy's
        // 4 Hz did on ArduCopter).
        #[allow(deprecated)]
        let rds = MavMessage::REQUEST_DATA_STREAM(REQUEST_DATA_STREAM_DATA {
            req_message_rate: 4,
            target_system: 1,
            target_component: 1,
            req_stream_id: MavDataStream::MAV_DATA_STREAM_EXTRA1,
            start_stop: 1,
        });
        f.handle(3.0, (255, 190), &rds, &still());
        assert_eq!(f.interval(30), Some(0.25));
        // The position only once the EKF has an origin.
        assert!(!f.has_position(4.9));
        assert!(f.has_position(5.0));
    }

    #[test]
    fn as_arducopter_it_refuses_to_arm_before_prearm_and_in_land() {
        use MavResult::*;
        let mut f = ap();
        assert_eq!(arm_result(&mut f, 1.0), MAV_RESULT_FAILED, "before pre-arm");
        f.handle(4.0, (255, 190), &set_mode(1.0, 9.0, 0.0), &still());
        assert_eq!(ap_heartbeat(&f).custom_mode, ardupilot::LAND);
        let out = f.handle(4.0, (255, 190), &arm_command(), &still());
        assert_eq!(result(&out), MAV_RESULT_FAILED);
        assert!(
            out.iter().any(|m| matches!(m, MavMessage::STATUSTEXT(t)
                if t.text.to_str().unwrap_or("").contains("LAND mode not armable"))),
            "{out:?}"
        );
        // GUIDED_NOGPS arms without a stream; PX4's AUTO.LAND pair (4, 6)
        // is GUIDED here, refused without a position.
        let out = f.handle(4.0, (255, 190), &set_mode(1.0, 4.0, 6.0), &still());
        assert_eq!(result(&out), MAV_RESULT_FAILED);
        f.handle(4.0, (255, 190), &set_mode(1.0, 20.0, 0.0), &still());
        assert_eq!(arm_result(&mut f, 4.0), MAV_RESULT_ACCEPTED);
        assert_eq!(ap_heartbeat(&f).custom_mode, ardupilot::GUIDED_NOGPS);
    }

    fn thrust_target(throttle: f32) -> MavMessage {
        MavMessage::SET_ATTITUDE_TARGET(SET_ATTITUDE_TARGET_DATA {
            q: [1.0, 0.0, 0.0, 0.0],
            thrust: throttle,
            target_system: 1,
            target_component: AUTOPILOT_COMPONENT,
            type_mask: AttitudeTargetTypemask::ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE,
            ..Default::default()
        })
    }

    /// Mean rotor force over `n` ticks of a setpoint at `throttle`.
    fn force_of(f: &mut Fcu, t0: f64, throttle: f32, n: usize) -> f64 {
        let dt = 0.01;
        let mut sum = 0.0;
        for k in 0..n {
            let t = t0 + k as f64 * dt;
            f.handle(t, (1, 191), &thrust_target(throttle), &still());
            sum += f.control(t, dt, &still(), 0).iter().sum::<f64>();
        }
        sum / n as f64
    }

    #[test]
    fn as_arducopter_thrust_is_a_climb_rate_unless_guid_options_bit_3() {
        let flying = |opts: f32| {
            let mut f = ap();
            f.handle(4.0, (255, 190), &set_mode(1.0, 20.0, 0.0), &still());
            arm(&mut f, 4.0);
            let set = MavMessage::PARAM_SET(PARAM_SET_DATA {
                param_value: opts,
                target_system: 1,
                target_component: 1,
                param_id: "GUID_OPTIONS".into(),
                param_type: MavParamType::MAV_PARAM_TYPE_INT32,
            });
            f.handle(4.0, (255, 190), &set, &still());
            f
        };
        // Bit 3 set: a thrust of 0.2 and 0.8 give very different forces.
        let mut f = flying(8.0);
        let (lo, hi) = (
            force_of(&mut f, 5.0, 0.2, 20),
            force_of(&mut f, 6.0, 0.8, 20),
        );
        assert!(hi > 3.0 * lo, "{lo} {hi}");
        // Stock (0): 0.5 is "hold the height", about the hover thrust, and
        // 0.8 asks for a climb (more), not for 80 %.
        let mut g = flying(0.0);
        let hold = force_of(&mut g, 5.0, 0.5, 20);
        let climb = force_of(&mut g, 6.0, 0.8, 20);
        let hover = g.ctl.curve.thrust(g.ctl.gains.hover_throttle);
        assert!((hold - hover).abs() < 0.2 * hover, "{hold} vs {hover}");
        assert!(climb > hold, "{climb} {hold}");
    }

    #[test]
    fn as_arducopter_setpoint_loss_levels_it_in_guided_nogps_and_the_watch_lands_it() {
        let mut f = ap();
        f.handle(4.0, (255, 190), &set_mode(1.0, 20.0, 0.0), &still());
        arm(&mut f, 4.0);
        let hb = MavMessage::HEARTBEAT(HEARTBEAT_DATA::default());
        f.handle(4.0, (1, 191), &hb, &still());
        force_of(&mut f, 4.0, 0.6, 50); // in the air from here
        assert!(!f.landed);
        // No watch heard for... : the companion's heartbeat stops at 4 s.
        let dt = 0.01;
        let mut t = 4.5;
        while t < 5.0 {
            f.control(t, dt, &still(), 0);
            t += dt;
        }
        assert_eq!(f.mode, Px4Mode::Offboard, "within AMW_TIMEOUT");
        f.control(6.6, dt, &still(), 0);
        assert_eq!(f.mode, Px4Mode::AutoLand);
        assert_eq!(ap_heartbeat(&f).custom_mode, ardupilot::LAND);
        // Without the script: GUIDED_NOGPS forever, level.
        let mut g = fcu().ardupilot(Default::default());
        g.handle(4.0, (255, 190), &set_mode(1.0, 20.0, 0.0), &still());
        arm(&mut g, 4.0);
        force_of(&mut g, 4.0, 0.6, 50);
        let mut t = 4.5;
        while t < 20.0 {
            g.control(t, dt, &still(), 0);
            t += dt;
        }
        assert_eq!(g.mode, Px4Mode::Offboard);
        assert!(g.armed);
    }

    #[test]
    fn as_arducopter_land_disarms_on_the_ground_and_stays_in_land() {
        let mut f = ap();
        f.handle(4.0, (255, 190), &set_mode(1.0, 20.0, 0.0), &still());
        arm(&mut f, 4.0);
        force_of(&mut f, 4.0, 0.6, 50);
        f.handle(5.0, (1, 191), &set_mode(1.0, 9.0, 0.0), &still());
        let dt = 0.01;
        let mut t = 5.0;
        while f.armed && t < 20.0 {
            f.control(t, dt, &still(), 4);
            t += dt;
        }
        assert!(!f.armed);
        assert!(t < 5.0 + LAND_DETECT + AP_LAND_DISARM + 0.1, "{t}");
        assert_eq!(ap_heartbeat(&f).custom_mode, ardupilot::LAND);
    }
}
