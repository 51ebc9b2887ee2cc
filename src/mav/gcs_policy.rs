//! What a ground station may ask of the vehicle: every message from a
//! ground-station link is sorted into requests, link upkeep, stream
//! changes, sensors and payload, flight commands and stopping, and judged
//! by who sent it (a trusted peer: signed, or on a loopback or `insecure`
//! endpoint) and whether the companion is flying. Pure: the router passes the facts. docs/security.md
//! has the policy this implements.

use super::MavMessage;
use crate::mav::dialect::MavCmd;

/// PX4's and ArduPilot's magic value in COMPONENT_ARM_DISARM param2:
/// disarm even in flight.
const FORCE_DISARM: f32 = 21196.0;

/// What a message asks.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Class {
    /// Asks for data: parameter, mission and log downloads, message requests.
    Read,
    /// Keeps a link going: heartbeats, time sync, acknowledgements, texts,
    /// MAVLink FTP reads. Harmless to the companion, but a watcher's are not
    /// passed to the FCU (its heartbeat would satisfy PX4's data-link check).
    Upkeep,
    /// Changes what the FCU streams (SET_MESSAGE_INTERVAL, REQUEST_DATA_STREAM).
    Stream,
    /// Sensors and payload: RTK corrections, external position (mocap,
    /// vision), distance sensors, camera and gimbal. A trusted station's
    /// pass while the companion flies.
    Payload,
    /// Anything that can change the flight, the FCU's parameters or files:
    /// every message and command not known to be one of the others.
    Flight,
    /// Stopping: flight termination, a forced disarm, the FCU's own landing
    /// or return. A trusted station's pass while the companion flies.
    Stop,
}

/// Why a message was not passed on.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Refusal {
    /// From an unsigned peer of a network endpoint: it may only read.
    ReadOnly,
    /// A flight command for the FCU while the companion flies it.
    InControl,
    /// SET_MESSAGE_INTERVAL for a stream the companion's loops run on (or the heartbeat).
    ControlStream(u32),
    /// SET_MESSAGE_INTERVAL whose message id is not an id.
    BadMessageId(f32),
    /// REQUEST_MESSAGE from behind the FCU for telemetry that never goes there.
    NotThatWay(f32),
    /// REQUEST_DATA_STREAM: it sets the rates of the FCU's link to the
    /// companion (ArduPilot), which the control loop owns.
    StreamGroups,
    /// A write of ArduPilot's SRn_ stream-rate parameters: the same rates.
    StreamRateParam,
    /// SETUP_SIGNING: keys are set on the companion's own disk, never over
    /// a link (where whoever can send could set one).
    SetupSigning,
    /// A watcher's link upkeep toward the FCU: dropped without a word.
    Quiet,
}

impl Refusal {
    /// A short reason, for counters and log lines.
    pub fn reason(self) -> &'static str {
        match self {
            Refusal::ReadOnly => "read_only",
            Refusal::InControl => "in_control",
            Refusal::ControlStream(_) => "control_stream",
            Refusal::BadMessageId(_) => "bad_message_id",
            Refusal::NotThatWay(_) => "not_that_way",
            Refusal::StreamGroups => "stream_groups",
            Refusal::StreamRateParam => "stream_rate_param",
            Refusal::SetupSigning => "setup_signing",
            Refusal::Quiet => "quiet",
        }
    }

    /// The STATUSTEXT (at most 50 characters) for `what` (e.g. "command 400").
    pub fn text(self, what: &str) -> String {
        match self {
            Refusal::ReadOnly => format!("{what} refused: unsigned peer, read-only"),
            Refusal::InControl => format!("{what} refused: companion flies"),
            Refusal::ControlStream(id) => format!("message {id}: the companion sets its rate"),
            Refusal::BadMessageId(p) => format!("message id {p} is not an id: refused"),
            Refusal::NotThatWay(id) => format!("message {id}: telemetry goes to GCS links only"),
            Refusal::StreamGroups => "REQUEST_DATA_STREAM: the companion sets rates".into(),
            Refusal::StreamRateParam => "SRn_ parameters: the companion sets rates".into(),
            Refusal::SetupSigning => "SETUP_SIGNING refused: use aeromanip keygen".into(),
            Refusal::Quiet => String::new(),
        }
    }
}

/// The command of a COMMAND_LONG/INT and its first two parameters.
pub fn command(m: &MavMessage) -> Option<(MavCmd, f32, f32)> {
    match m {
        MavMessage::COMMAND_LONG(c) => Some((c.command, c.param1, c.param2)),
        MavMessage::COMMAND_INT(c) => Some((c.command, c.param1, c.param2)),
        _ => None,
    }
}

/// A short name for messages in replies: "command 400" or "message 11".
pub fn what(m: &MavMessage) -> String {
    match command(m) {
        Some((c, _, _)) => format!("command {}", c as u32),
        None => format!("message {}", mavlink::Message::message_id(m)),
    }
}

// Ground stations still send the superseded requests (MAVProxy's
// REQUEST_DATA_STREAM, QGC's AUTOPILOT_CAPABILITIES): they are sorted too.
#[allow(deprecated)]
pub fn classify(m: &MavMessage) -> Class {
    use MavMessage::*;
    if let Some((c, p1, p2)) = command(m) {
        return classify_command(c, p1, p2);
    }
    match m {
        PARAM_REQUEST_READ(_)
        | PARAM_REQUEST_LIST(_)
        | PARAM_EXT_REQUEST_READ(_)
        | PARAM_EXT_REQUEST_LIST(_)
        | MISSION_REQUEST_LIST(_)
        | MISSION_REQUEST(_)
        | MISSION_REQUEST_INT(_)
        | LOG_REQUEST_LIST(_)
        | LOG_REQUEST_DATA(_)
        | LOG_REQUEST_END(_) => Class::Read,
        HEARTBEAT(_) | MISSION_ACK(_) | TIMESYNC(_) | PING(_) | STATUSTEXT(_)
        | NAMED_VALUE_INT(_) | NAMED_VALUE_FLOAT(_) | COMMAND_ACK(_) => Class::Upkeep,
        // QGC reads the FCU's metadata over MAVLink FTP at connect: the
        // reading opcodes (sessions, list, open read-only, read, CRC, burst)
        // are harmless; writing, removing and renaming are not.
        FILE_TRANSFER_PROTOCOL(f) if [0, 1, 2, 3, 4, 5, 14, 15].contains(&f.payload[3]) => {
            Class::Upkeep
        }
        REQUEST_DATA_STREAM(_) => Class::Stream,
        GPS_RTCM_DATA(_)
        | GPS_INJECT_DATA(_)
        | GPS_INPUT(_)
        | ATT_POS_MOCAP(_)
        | VISION_POSITION_ESTIMATE(_)
        | VISION_SPEED_ESTIMATE(_)
        | VICON_POSITION_ESTIMATE(_)
        | GLOBAL_VISION_POSITION_ESTIMATE(_)
        | ODOMETRY(_)
        | LANDING_TARGET(_)
        | DISTANCE_SENSOR(_)
        | OBSTACLE_DISTANCE(_)
        | GIMBAL_MANAGER_SET_ATTITUDE(_)
        | GIMBAL_MANAGER_SET_PITCHYAW(_)
        | GIMBAL_MANAGER_SET_MANUAL_CONTROL(_) => Class::Payload,
        _ => Class::Flight,
    }
}

#[allow(deprecated)]
fn classify_command(c: MavCmd, p1: f32, p2: f32) -> Class {
    use MavCmd::*;
    match c {
        MAV_CMD_REQUEST_MESSAGE
        | MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES
        | MAV_CMD_REQUEST_PROTOCOL_VERSION
        | MAV_CMD_GET_HOME_POSITION
        | MAV_CMD_GET_MESSAGE_INTERVAL => Class::Read,
        MAV_CMD_SET_MESSAGE_INTERVAL => Class::Stream,
        MAV_CMD_DO_FLIGHTTERMINATION if p1 > 0.5 => Class::Stop,
        MAV_CMD_COMPONENT_ARM_DISARM if p1 == 0.0 && p2 == FORCE_DISARM => Class::Stop,
        MAV_CMD_NAV_LAND | MAV_CMD_NAV_RETURN_TO_LAUNCH => Class::Stop,
        MAV_CMD_IMAGE_START_CAPTURE
        | MAV_CMD_IMAGE_STOP_CAPTURE
        | MAV_CMD_VIDEO_START_CAPTURE
        | MAV_CMD_VIDEO_STOP_CAPTURE
        | MAV_CMD_DO_DIGICAM_CONTROL
        | MAV_CMD_DO_DIGICAM_CONFIGURE
        | MAV_CMD_SET_CAMERA_MODE
        | MAV_CMD_SET_CAMERA_ZOOM
        | MAV_CMD_SET_CAMERA_FOCUS
        | MAV_CMD_DO_MOUNT_CONTROL
        | MAV_CMD_DO_MOUNT_CONFIGURE
        | MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW
        | MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE => Class::Payload,
        _ => Class::Flight,
    }
}

/// SET_MESSAGE_INTERVAL that the companion refuses from anyone: its own
/// streams (`needed`), the heartbeat, or an id that is not one.
#[allow(deprecated)]
fn stream_refusal(m: &MavMessage, needed: impl Fn(u32) -> bool) -> Option<Refusal> {
    if matches!(m, MavMessage::REQUEST_DATA_STREAM(_)) {
        return Some(Refusal::StreamGroups);
    }
    if let MavMessage::PARAM_SET(p) = m {
        return is_stream_rate_param(p.param_id.to_str().unwrap_or(""))
            .then_some(Refusal::StreamRateParam);
    }
    let (MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL, p1, _) = command(m)? else {
        return None;
    };
    if !(p1.is_finite() && p1 >= 0.0 && p1.fract() == 0.0 && p1 <= 16_777_215.0) {
        return Some(Refusal::BadMessageId(p1));
    }
    let id = p1 as u32;
    (id == 0 || needed(id)).then_some(Refusal::ControlStream(id))
}

/// ArduPilot's per-port stream rates, SR0_EXTRA1 and the like: a ground
/// station's write there cut ArduCopter's ATTITUDE from 245 to 4 Hz.
fn is_stream_rate_param(name: &str) -> bool {
    let b = name.as_bytes();
    b.len() > 4 && b[0] == b'S' && b[1] == b'R' && b[2].is_ascii_digit() && b[3] == b'_'
}

/// The facts a verdict depends on.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Sender {
    /// Signed and verified, or on a loopback or `insecure` endpoint.
    pub trusted: bool,
}

/// A ground station's message for the FCU. `flying`: the companion is in
/// control; `while_flying`: the policy lets trusted flight commands through
/// then too. `needed`: the streams the companion's loops need.
pub fn to_fcu(
    m: &MavMessage,
    from: Sender,
    flying: bool,
    while_flying: bool,
    needed: impl Fn(u32) -> bool,
) -> Result<(), Refusal> {
    if let Some(r) = stream_refusal(m, needed) {
        return Err(r);
    }
    match (classify(m), from.trusted) {
        (Class::Read, _) => Ok(()),
        (Class::Upkeep, false) => Err(Refusal::Quiet),
        (_, false) => Err(Refusal::ReadOnly),
        (Class::Flight, true) if flying && !while_flying => Err(Refusal::InControl),
        (_, true) => Ok(()),
    }
}

/// A ground station's message for the companion itself: what changes
/// anything needs a trusted sender.
pub fn to_companion(m: &MavMessage, from: Sender) -> Result<(), Refusal> {
    match (classify(m), from.trusted) {
        (Class::Read | Class::Upkeep, _) | (_, true) => Ok(()),
        (_, false) => Err(Refusal::ReadOnly),
    }
}

#[cfg(test)]
// The superseded messages are what old ground stations send.
#[allow(deprecated)]
mod tests {
    use super::*;
    use crate::mav::dialect::*;

    fn cmd(c: MavCmd, p1: f32, p2: f32) -> MavMessage {
        MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
            target_system: 1,
            target_component: 1,
            command: c,
            confirmation: 0,
            param1: p1,
            param2: p2,
            param3: 0.0,
            param4: 0.0,
            param5: 0.0,
            param6: 0.0,
            param7: 0.0,
        })
    }

    fn set_mode() -> MavMessage {
        MavMessage::SET_MODE(SET_MODE_DATA {
            custom_mode: 3 << 16,
            target_system: 1,
            base_mode: MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
        })
    }

    /// A MAVLink FTP request with this opcode (5 ReadFile, 7 WriteFile).
    fn ftp(opcode: u8) -> MavMessage {
        let mut f = FILE_TRANSFER_PROTOCOL_DATA::default();
        f.payload[3] = opcode;
        MavMessage::FILE_TRANSFER_PROTOCOL(f)
    }

    fn ours(id: u32) -> bool {
        [30, 32, 105].contains(&id)
    }

    const TRUSTED: Sender = Sender { trusted: true };
    const UNSIGNED: Sender = Sender { trusted: false };

    #[test]
    fn messages_are_sorted_by_what_they_can_change() {
        use Class::*;
        let cases = [
            (Read, MavMessage::PARAM_REQUEST_LIST(Default::default())),
            (Read, MavMessage::MISSION_REQUEST_INT(Default::default())),
            (Read, cmd(MavCmd::MAV_CMD_REQUEST_MESSAGE, 148.0, 0.0)),
            (Upkeep, MavMessage::HEARTBEAT(Default::default())),
            (Upkeep, MavMessage::TIMESYNC(Default::default())),
            (Upkeep, ftp(5)),
            (Stream, cmd(MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL, 31.0, 1e4)),
            (Stream, MavMessage::REQUEST_DATA_STREAM(Default::default())),
            (Payload, MavMessage::GPS_RTCM_DATA(Default::default())),
            (
                Payload,
                MavMessage::VISION_POSITION_ESTIMATE(Default::default()),
            ),
            (Payload, MavMessage::ODOMETRY(Default::default())),
            (Payload, cmd(MavCmd::MAV_CMD_IMAGE_START_CAPTURE, 0.0, 0.0)),
            (Flight, set_mode()),
            (Flight, MavMessage::PARAM_SET(Default::default())),
            (Flight, MavMessage::MANUAL_CONTROL(Default::default())),
            (Flight, MavMessage::SERIAL_CONTROL(Default::default())),
            (
                Flight,
                MavMessage::SET_POSITION_TARGET_LOCAL_NED(Default::default()),
            ),
            (Flight, ftp(7)),
            (Flight, MavMessage::MISSION_COUNT(Default::default())),
            (Flight, cmd(MavCmd::MAV_CMD_COMPONENT_ARM_DISARM, 1.0, 0.0)),
            (Flight, cmd(MavCmd::MAV_CMD_COMPONENT_ARM_DISARM, 0.0, 0.0)),
            (Flight, cmd(MavCmd::MAV_CMD_DO_SET_MODE, 1.0, 6.0)),
            (
                Flight,
                cmd(MavCmd::MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, 1.0, 0.0),
            ),
            (Flight, cmd(MavCmd::MAV_CMD_DO_FLIGHTTERMINATION, 0.0, 0.0)),
            (Flight, cmd(MavCmd::MAV_CMD_NAV_TAKEOFF, 0.0, 0.0)),
            (Stop, cmd(MavCmd::MAV_CMD_DO_FLIGHTTERMINATION, 1.0, 0.0)),
            (
                Stop,
                cmd(MavCmd::MAV_CMD_COMPONENT_ARM_DISARM, 0.0, 21196.0),
            ),
            (Stop, cmd(MavCmd::MAV_CMD_NAV_LAND, 0.0, 0.0)),
            (Stop, cmd(MavCmd::MAV_CMD_NAV_RETURN_TO_LAUNCH, 0.0, 0.0)),
        ];
        for (want, m) in &cases {
            assert_eq!(classify(m), *want, "{m:?}");
        }
    }

    /// Every class × sender × flying × policy, as PX4's PositionControlTest
    /// walks every setpoint combination.
    #[test]
    fn every_combination_of_sender_flight_and_policy_has_its_verdict() {
        let samples = [
            (
                Class::Read,
                MavMessage::PARAM_REQUEST_LIST(Default::default()),
            ),
            (Class::Upkeep, MavMessage::HEARTBEAT(Default::default())),
            (
                Class::Stream,
                cmd(MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL, 33.0, 1e5),
            ),
            (
                Class::Payload,
                MavMessage::GPS_RTCM_DATA(Default::default()),
            ),
            (Class::Flight, set_mode()),
            (
                Class::Stop,
                cmd(MavCmd::MAV_CMD_DO_FLIGHTTERMINATION, 1.0, 0.0),
            ),
        ];
        for (class, m) in &samples {
            assert_eq!(classify(m), *class);
            for trusted in [false, true] {
                for flying in [false, true] {
                    for while_flying in [false, true] {
                        let got = to_fcu(m, Sender { trusted }, flying, while_flying, ours);
                        let want = match (class, trusted) {
                            (Class::Read, _) => Ok(()),
                            (Class::Upkeep, false) => Err(Refusal::Quiet),
                            (_, false) => Err(Refusal::ReadOnly),
                            (Class::Flight, true) if flying && !while_flying => {
                                Err(Refusal::InControl)
                            }
                            _ => Ok(()),
                        };
                        assert_eq!(
                            got, want,
                            "{class:?} trusted {trusted} flying {flying} policy {while_flying}"
                        );
                    }
                }
            }
        }
    }

    #[test]
    fn no_one_slows_the_control_streams_or_the_heartbeat_or_sends_a_non_id() {
        for (p1, want) in [
            (30.0, Some(Refusal::ControlStream(30))),
            (0.0, Some(Refusal::ControlStream(0))),
            (33.0, None),
            (-1.0, Some(Refusal::BadMessageId(-1.0))),
            (30.5, Some(Refusal::BadMessageId(30.5))),
            (1e9, Some(Refusal::BadMessageId(1e9))),
        ] {
            let m = cmd(MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL, p1, 1e6);
            assert_eq!(to_fcu(&m, TRUSTED, false, true, ours).err(), want, "{p1}");
        }
        let nan = to_fcu(
            &cmd(MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL, f32::NAN, 1e6),
            TRUSTED,
            false,
            false,
            ours,
        );
        assert!(matches!(nan, Err(Refusal::BadMessageId(p)) if p.is_nan()));
        // ArduPilot applies REQUEST_DATA_STREAM to the link it arrives on: ours.
        let groups = MavMessage::REQUEST_DATA_STREAM(Default::default());
        assert_eq!(
            to_fcu(&groups, TRUSTED, false, true, ours),
            Err(Refusal::StreamGroups)
        );
        // ... and so do its SRn_ parameters; other parameters are flight's.
        let param = |name: &str| {
            MavMessage::PARAM_SET(PARAM_SET_DATA {
                param_id: name.into(),
                ..Default::default()
            })
        };
        for name in ["SR0_EXTRA1", "SR2_POSITION"] {
            assert_eq!(
                to_fcu(&param(name), TRUSTED, false, true, ours),
                Err(Refusal::StreamRateParam),
                "{name}"
            );
        }
        for name in ["SR_X", "SRX_EXTRA1", "GUID_OPTIONS", "SERIAL2_BAUD"] {
            assert_eq!(
                to_fcu(&param(name), TRUSTED, false, true, ours),
                Ok(()),
                "{name}"
            );
        }
    }

    #[test]
    fn an_unsigned_peer_may_read_the_companion_but_not_command_it() {
        let takeoff = cmd(MavCmd::MAV_CMD_NAV_TAKEOFF, 0.0, 0.0);
        assert_eq!(to_companion(&takeoff, UNSIGNED), Err(Refusal::ReadOnly));
        assert_eq!(to_companion(&takeoff, TRUSTED), Ok(()));
        let read = cmd(MavCmd::MAV_CMD_REQUEST_MESSAGE, 148.0, 0.0);
        assert_eq!(to_companion(&read, UNSIGNED), Ok(()));
        let set = MavMessage::PARAM_SET(Default::default());
        assert_eq!(to_companion(&set, UNSIGNED), Err(Refusal::ReadOnly));
        let hb = MavMessage::HEARTBEAT(Default::default());
        assert_eq!(to_companion(&hb, UNSIGNED), Ok(()));
        // ... but not to the FCU: it would keep PX4's data-link check happy.
        assert_eq!(
            to_fcu(&hb, UNSIGNED, false, false, ours),
            Err(Refusal::Quiet)
        );
        for r in [
            Refusal::ReadOnly,
            Refusal::InControl,
            Refusal::BadMessageId(f32::NAN),
            Refusal::StreamGroups,
            Refusal::StreamRateParam,
            Refusal::SetupSigning,
            Refusal::ControlStream(16_777_215),
        ] {
            assert!(r.text("command 31010").len() <= 50, "{r:?}");
        }
    }
}
