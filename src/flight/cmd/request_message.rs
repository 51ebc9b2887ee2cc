//! MAV_CMD_REQUEST_MESSAGE for the companion's own messages: param1 the id.
//! The message goes out after the ACK, as the protocol says.

use super::{refuse, Now, Reply};
use crate::flight::companion::{Companion, Outbox};
use crate::flight::telemetry;
use crate::mav::dialect::*;
use crate::mav::MavMessage;

/// HEARTBEAT.
const HEARTBEAT: u32 = 0;
const AUTOPILOT_VERSION: u32 = 148;
/// What the telemetry report carries: DEBUG_FLOAT_ARRAY (the end-effector),
/// DEBUG_VECT, NAMED_VALUE_INT.
const FROM_REPORT: [u32; 3] = [350, 250, 252];

pub fn run(c: &mut Companion, cmd: &COMMAND_LONG_DATA, now: &Now, out: &mut Outbox) -> Reply {
    let id = cmd.param1;
    let whole = id.fract() == 0.0 && id >= 0.0;
    let msgs: Vec<MavMessage> = match id as u32 {
        _ if !whole => Vec::new(),
        AUTOPILOT_VERSION => vec![autopilot_version(c.cfg.daemon.profile)],
        HEARTBEAT => vec![MavMessage::HEARTBEAT(HEARTBEAT_DATA {
            custom_mode: telemetry::state_number(c.sup.state()) as u32,
            mavtype: MavType::MAV_TYPE_ONBOARD_CONTROLLER,
            autopilot: MavAutopilot::MAV_AUTOPILOT_INVALID,
            base_mode: MavModeFlag::empty(),
            system_status: MavState::MAV_STATE_ACTIVE,
            mavlink_version: 3,
        })],
        n if FROM_REPORT.contains(&n) => {
            let sample = c.telemetry_sample(now.view, now.time_boot_ms, now.timing);
            telemetry::report(&c.cfg, &sample, true)
                .into_iter()
                .filter(|m| mavlink::Message::message_id(m) == n)
                .collect()
        }
        _ => Vec::new(),
    };
    if msgs.is_empty() {
        let why = format!("message {id} not available");
        return refuse(cmd.command, MavResult::MAV_RESULT_DENIED, &why, out);
    }
    out.to_gcs.extend(msgs);
    MavResult::MAV_RESULT_ACCEPTED.into()
}

/// MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES (superseded by REQUEST_MESSAGE
/// 148, still sent by older ground stations): AUTOPILOT_VERSION after the ACK.
pub fn capabilities(c: &mut Companion, _: &COMMAND_LONG_DATA, _: &Now, out: &mut Outbox) -> Reply {
    out.to_gcs.push(autopilot_version(c.cfg.daemon.profile));
    MavResult::MAV_RESULT_ACCEPTED.into()
}

/// AUTOPILOT_VERSION of the companion: what it speaks (integer parameters
/// in its vehicle's encoding), and its version.
pub fn autopilot_version(profile: crate::config::Profile) -> MavMessage {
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
            | MavProtocolCapability::MAV_PROTOCOL_CAPABILITY_FTP
            | crate::mav::param_encoding::Encoding::of(profile).capability(),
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
