//! MAVLink framing and the PX4 conventions both ends of the FCU link share:
//! frames to and from datagram bytes (rust-mavlink's codec, no transport),
//! and PX4's custom_mode encoding. Frame conversions live in [`crate::frames`].

pub use dialect::MavMessage;
/// The dialect both ends speak: ArduPilot's, which contains common (PX4's)
/// and ArduPilot's own messages (AHRS2, EKF_STATUS_REPORT, ...), so the
/// router checks and forwards them instead of counting them as bad.
pub use mavlink::dialects::ardupilotmega as dialect;
pub use mavlink::MavHeader;
use mavlink::MavlinkVersion;

pub mod frame;
pub mod ftp;
pub mod gcs_policy;
pub mod param_encoding;
pub mod peers;
pub mod rate_gate;
pub mod retry;
pub mod routing;
pub mod sequencer;
pub mod signing;
pub mod stream_budget;
pub mod throttle;

/// Our component id on the vehicle (MAV_COMP_ID_ONBOARD_COMPUTER).
pub const COMPANION_COMPONENT: u8 = 191;
/// The autopilot's component id (MAV_COMP_ID_AUTOPILOT1).
pub const AUTOPILOT_COMPONENT: u8 = 1;

/// One MAVLink 2 frame.
pub fn encode(header: MavHeader, msg: &MavMessage) -> Vec<u8> {
    let mut out = Vec::with_capacity(64);
    mavlink::write_versioned_msg(&mut out, MavlinkVersion::V2, header, msg)
        .expect("writing to a Vec cannot fail");
    out
}

/// Decodes datagrams (one or more frames each) and counts what it could not.
#[derive(Debug, Default, Clone)]
pub struct Decoder {
    pub frames: u64,
    /// Datagrams that held no valid frame at all (bad CRC, garbage, unknown).
    pub bad_datagrams: u64,
}

impl Decoder {
    pub fn decode(&mut self, bytes: &[u8]) -> Vec<(MavHeader, MavMessage)> {
        let mut reader = mavlink::MavlinkReader::new(bytes);
        let mut out = Vec::new();
        while let Ok(m) = reader.read_any_message::<MavMessage>() {
            out.push(m);
        }
        if out.is_empty() && !bytes.is_empty() {
            self.bad_datagrams += 1;
        }
        self.frames += out.len() as u64;
        out
    }
}

/// PX4 flight modes, as HEARTBEAT.custom_mode carries them
/// (main mode in bits 16–23, sub mode in bits 24–31).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Px4Mode {
    Manual,
    Altitude,
    Position,
    Offboard,
    Stabilized,
    AutoTakeoff,
    AutoLoiter,
    AutoLand,
    Other(u32),
}

impl Px4Mode {
    pub fn custom_mode(self) -> u32 {
        let (main, sub) = match self {
            Px4Mode::Manual => (1, 0),
            Px4Mode::Altitude => (2, 0),
            Px4Mode::Position => (3, 0),
            Px4Mode::Offboard => (6, 0),
            Px4Mode::Stabilized => (7, 0),
            Px4Mode::AutoTakeoff => (4, 2),
            Px4Mode::AutoLoiter => (4, 3),
            Px4Mode::AutoLand => (4, 6),
            Px4Mode::Other(c) => return c,
        };
        (main << 16) | (sub << 24)
    }

    pub fn from_custom_mode(c: u32) -> Self {
        let main = (c >> 16) & 0xff;
        let sub = (c >> 24) & 0xff;
        match (main, sub) {
            (1, _) => Px4Mode::Manual,
            (2, _) => Px4Mode::Altitude,
            (3, _) => Px4Mode::Position,
            (6, _) => Px4Mode::Offboard,
            (7, _) => Px4Mode::Stabilized,
            (4, 2) => Px4Mode::AutoTakeoff,
            (4, 3) => Px4Mode::AutoLoiter,
            (4, 6) => Px4Mode::AutoLand,
            _ => Px4Mode::Other(c),
        }
    }

    /// (main, sub) as MAV_CMD_DO_SET_MODE's param2 and param3 carry them.
    pub fn main_sub(self) -> (f32, f32) {
        let c = self.custom_mode();
        (((c >> 16) & 0xff) as f32, ((c >> 24) & 0xff) as f32)
    }

    pub fn from_main_sub(main: f32, sub: f32) -> Self {
        Self::from_custom_mode(((main as u32) << 16) | ((sub as u32) << 24))
    }

    pub fn name(self) -> &'static str {
        match self {
            Px4Mode::Manual => "MANUAL",
            Px4Mode::Altitude => "ALTCTL",
            Px4Mode::Position => "POSCTL",
            Px4Mode::Offboard => "OFFBOARD",
            Px4Mode::Stabilized => "STABILIZED",
            Px4Mode::AutoTakeoff => "AUTO.TAKEOFF",
            Px4Mode::AutoLoiter => "AUTO.LOITER",
            Px4Mode::AutoLand => "AUTO.LAND",
            Px4Mode::Other(_) => "OTHER",
        }
    }
}

/// A COMMAND_INT as the COMMAND_LONG it stands for: x and y (integers,
/// scaled positions) become param5 and param6 as numbers.
pub fn command_int_as_long(
    c: &crate::mav::dialect::COMMAND_INT_DATA,
) -> crate::mav::dialect::COMMAND_LONG_DATA {
    crate::mav::dialect::COMMAND_LONG_DATA {
        param1: c.param1,
        param2: c.param2,
        param3: c.param3,
        param4: c.param4,
        param5: c.x as f32,
        param6: c.y as f32,
        param7: c.z,
        command: c.command,
        target_system: c.target_system,
        target_component: c.target_component,
        confirmation: 0,
    }
}

/// A STATUSTEXT body, cut to the 50 characters the message holds.
/// STATUSTEXT's text field, bytes.
pub const STATUSTEXT_LEN: usize = 50;
/// A long text is sent in at most this many chunks (the rest is cut).
pub const STATUSTEXT_CHUNKS: usize = 8;

/// A text for the ground stations as STATUSTEXTs: one if it fits 50
/// bytes, else MAVLink 2 chunks as PX4 sends long texts (QGroundControl
/// and MAVProxy join them): `id` not 0, `chunk_seq` 0, 1, …, the last
/// shorter than 50 bytes (an empty one after a full last chunk), cut at
/// character boundaries. The id is the text's own hash, so it needs no
/// state: the same text twice has the same id, which joins the same.
pub fn status_texts(severity: crate::mav::dialect::MavSeverity, text: &str) -> Vec<MavMessage> {
    if text.len() <= STATUSTEXT_LEN {
        return vec![status_text(severity, text)];
    }
    let mut chunks: Vec<&str> = Vec::new();
    let mut rest = text;
    while !rest.is_empty() && chunks.len() < STATUSTEXT_CHUNKS {
        let mut cut = rest.len().min(STATUSTEXT_LEN);
        while !rest.is_char_boundary(cut) {
            cut -= 1;
        }
        chunks.push(&rest[..cut]);
        rest = &rest[cut..];
    }
    if chunks.last().is_some_and(|c| c.len() == STATUSTEXT_LEN) && chunks.len() < STATUSTEXT_CHUNKS
    {
        chunks.push("");
    }
    // FNV-1a, folded to 16 bits; 0 means "not chunked".
    let h = text.bytes().fold(0x811c_9dc5u32, |h, b| {
        (h ^ u32::from(b)).wrapping_mul(0x0100_0193)
    });
    let id = ((h >> 16) ^ (h & 0xffff)) as u16;
    let id = if id == 0 { 1 } else { id };
    chunks
        .iter()
        .enumerate()
        .map(|(k, c)| {
            MavMessage::STATUSTEXT(crate::mav::dialect::STATUSTEXT_DATA {
                severity,
                text: (*c).into(),
                id,
                chunk_seq: k as u8,
            })
        })
        .collect()
}

/// One STATUSTEXT, the text cut at 50 bytes (for a text known to be short).
pub fn status_text(severity: crate::mav::dialect::MavSeverity, text: &str) -> MavMessage {
    let mut t: String = text.chars().take(50).collect();
    while t.len() > 50 {
        t.pop();
    }
    MavMessage::STATUSTEXT(crate::mav::dialect::STATUSTEXT_DATA {
        severity,
        text: t.as_str().into(),
        id: 0,
        chunk_seq: 0,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mav::dialect::*;

    #[test]
    fn frames_round_trip_and_garbage_is_counted() {
        let hb = MavMessage::HEARTBEAT(HEARTBEAT_DATA {
            custom_mode: Px4Mode::Offboard.custom_mode(),
            mavtype: MavType::MAV_TYPE_QUADROTOR,
            autopilot: MavAutopilot::MAV_AUTOPILOT_PX4,
            base_mode: MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
            system_status: MavState::MAV_STATE_STANDBY,
            mavlink_version: 3,
        });
        let h = MavHeader {
            system_id: 7,
            component_id: 1,
            sequence: 3,
        };
        let mut bytes = encode(h, &hb);
        bytes.extend(encode(
            h,
            &status_text(MavSeverity::MAV_SEVERITY_INFO, "hello"),
        ));
        let mut d = Decoder::default();
        let got = d.decode(&bytes);
        assert_eq!(got.len(), 2);
        assert_eq!(got[0].0.system_id, 7);
        assert_eq!(got[0].1, hb);
        // A corrupted CRC gives no frame and is counted.
        let mut bad = encode(h, &hb);
        let n = bad.len();
        bad[n - 1] ^= 0xff;
        assert!(d.decode(&bad).is_empty());
        assert!(d.decode(b"not mavlink at all").is_empty());
        assert_eq!(d.bad_datagrams, 2);
        assert_eq!(d.frames, 2);
    }

    #[test]
    fn px4_modes_encode_as_px4_does() {
        assert_eq!(Px4Mode::Offboard.custom_mode(), 0x0006_0000);
        assert_eq!(Px4Mode::AutoLand.custom_mode(), 0x0604_0000);
        for m in [
            Px4Mode::Position,
            Px4Mode::Offboard,
            Px4Mode::AutoLand,
            Px4Mode::AutoLoiter,
        ] {
            assert_eq!(Px4Mode::from_custom_mode(m.custom_mode()), m);
            let (a, b) = m.main_sub();
            assert_eq!(Px4Mode::from_main_sub(a, b), m);
        }
        let long = "x".repeat(80);
        if let MavMessage::STATUSTEXT(s) = status_text(MavSeverity::MAV_SEVERITY_INFO, &long) {
            assert_eq!(s.text.to_str().unwrap().len(), 50);
        }
    }

    fn chunks(text: &str) -> Vec<(String, u16, u8)> {
        status_texts(MavSeverity::MAV_SEVERITY_INFO, text)
            .into_iter()
            .map(|m| match m {
                MavMessage::STATUSTEXT(s) => {
                    let len = s.text.iter().position(|&b| b == 0).unwrap_or(50);
                    (
                        String::from_utf8(s.text[..len].to_vec()).unwrap(),
                        s.id,
                        s.chunk_seq,
                    )
                }
                _ => panic!(),
            })
            .collect()
    }

    #[test]
    fn a_long_text_goes_in_chunks_that_join_to_it_and_a_short_one_whole() {
        let short = chunks("FCU refused ARM: Arm: LAND mode not armable");
        assert_eq!(short.len(), 1);
        assert_eq!(short[0].1, 0, "id 0: not chunked");
        // 120 bytes with a 3-byte character across the 50-byte cut.
        let long = format!("{}€{}", "a".repeat(49), "b".repeat(68));
        let c = chunks(&long);
        assert_eq!(c.len(), 3);
        assert!(c.iter().all(|x| x.1 == c[0].1 && x.1 != 0));
        assert_eq!(c.iter().map(|x| x.2).collect::<Vec<_>>(), vec![0, 1, 2]);
        assert_eq!(c[0].0.len(), 49, "cut before the character, not through it");
        assert_eq!(c.iter().map(|x| x.0.as_str()).collect::<String>(), long);
        // A full last chunk is followed by an empty one (the terminator).
        let c = chunks(&"z".repeat(100));
        assert_eq!(
            c.iter().map(|x| x.0.len()).collect::<Vec<_>>(),
            vec![50, 50, 0]
        );
        // Another text, another id; at most STATUSTEXT_CHUNKS chunks.
        assert_ne!(chunks(&"y".repeat(100))[0].1, c[0].1);
        assert_eq!(chunks(&"q".repeat(5000)).len(), STATUSTEXT_CHUNKS);
    }
}
