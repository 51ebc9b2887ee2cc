//! MAVLink frames as bytes: the layer under messages. A link's bytes are
//! split into whole frames (CRC-checked, garbage skipped and counted) that
//! the router can forward untouched, log as .tlog records, check signatures
//! on, and only then decode. rust-mavlink's reader hides bad frames and
//! signatures; this layer counts them.

use mavlink::{MavlinkVersion, Message};

pub use super::{MavHeader, MavMessage};

pub const STX_V1: u8 = 0xFE;
pub const STX_V2: u8 = 0xFD;
/// incompat_flags bit: the frame carries a 13-byte signature.
pub const IFLAG_SIGNED: u8 = 0x01;
pub const SIGNATURE_LEN: usize = 13;
const V2_HEADER: usize = 10;
const V1_HEADER: usize = 6;

/// CRC-16/MCRF4XX (MAVLink's "X.25").
pub fn crc_accumulate(crc: u16, bytes: &[u8]) -> u16 {
    let mut crc = crc;
    for &b in bytes {
        let mut tmp = b ^ (crc & 0xff) as u8;
        tmp ^= tmp << 4;
        let t = u16::from(tmp);
        crc = (crc >> 8) ^ (t << 8) ^ (t << 3) ^ (t >> 4);
    }
    crc
}

/// One whole, CRC-valid frame.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RawFrame {
    pub bytes: Vec<u8>,
}

impl RawFrame {
    pub fn version(&self) -> MavlinkVersion {
        if self.bytes[0] == STX_V2 {
            MavlinkVersion::V2
        } else {
            MavlinkVersion::V1
        }
    }
    fn is_v2(&self) -> bool {
        self.bytes[0] == STX_V2
    }
    fn header_len(&self) -> usize {
        if self.is_v2() {
            V2_HEADER
        } else {
            V1_HEADER
        }
    }
    pub fn payload_len(&self) -> usize {
        usize::from(self.bytes[1])
    }
    pub fn sequence(&self) -> u8 {
        self.bytes[if self.is_v2() { 4 } else { 2 }]
    }
    pub fn system_id(&self) -> u8 {
        self.bytes[if self.is_v2() { 5 } else { 3 }]
    }
    pub fn component_id(&self) -> u8 {
        self.bytes[if self.is_v2() { 6 } else { 4 }]
    }
    pub fn message_id(&self) -> u32 {
        if self.is_v2() {
            u32::from_le_bytes([self.bytes[7], self.bytes[8], self.bytes[9], 0])
        } else {
            u32::from(self.bytes[5])
        }
    }
    pub fn payload(&self) -> &[u8] {
        let h = self.header_len();
        &self.bytes[h..h + self.payload_len()]
    }
    pub fn is_signed(&self) -> bool {
        self.is_v2() && self.bytes[2] & IFLAG_SIGNED != 0
    }
    /// The frame without its signature block (header through CRC).
    pub fn unsigned_part(&self) -> &[u8] {
        &self.bytes[..self.header_len() + self.payload_len() + 2]
    }
    /// (link id, timestamp in 10 µs units since 2015, 6-byte signature).
    pub fn signature(&self) -> Option<(u8, u64, [u8; 6])> {
        if !self.is_signed() {
            return None;
        }
        let s = &self.bytes[self.unsigned_part().len()..];
        let mut ts = [0u8; 8];
        ts[..6].copy_from_slice(&s[1..7]);
        let mut sig = [0u8; 6];
        sig.copy_from_slice(&s[7..13]);
        Some((s[0], u64::from_le_bytes(ts), sig))
    }
    pub fn header(&self) -> MavHeader {
        MavHeader {
            system_id: self.system_id().into(),
            component_id: self.component_id(),
            sequence: self.sequence(),
        }
    }
    pub fn decode(&self) -> Result<MavMessage, mavlink::error::ParserError> {
        MavMessage::parse(self.version(), self.message_id(), self.payload())
    }

    /// The same frame with the signature removed (flag cleared, CRC redone).
    pub fn stripped(&self) -> RawFrame {
        if !self.is_signed() {
            return self.clone();
        }
        let mut b = self.unsigned_part().to_vec();
        b[2] &= !IFLAG_SIGNED;
        restamp_crc(&mut b);
        RawFrame { bytes: b }
    }

    /// The same frame with another sequence number (CRC redone, signature dropped).
    pub fn with_sequence(&self, seq: u8) -> RawFrame {
        let mut f = self.stripped();
        let i = if f.is_v2() { 4 } else { 2 };
        f.bytes[i] = seq;
        restamp_crc(&mut f.bytes);
        f
    }
}

fn frame_crc(bytes_after_stx: &[u8], msgid: u32) -> u16 {
    let crc = crc_accumulate(0xffff, bytes_after_stx);
    crc_accumulate(crc, &[MavMessage::extra_crc(msgid)])
}

/// Recompute the CRC of an unsigned frame in place.
pub(crate) fn restamp_crc(b: &mut [u8]) {
    let f = RawFrame { bytes: b.to_vec() };
    let end = f.header_len() + f.payload_len();
    let crc = frame_crc(&b[1..end], f.message_id());
    b[end..end + 2].copy_from_slice(&crc.to_le_bytes());
}

/// One MAVLink 2 frame for a message.
pub fn encode_frame(header: MavHeader, msg: &MavMessage) -> RawFrame {
    RawFrame {
        bytes: super::encode(header, msg),
    }
}

/// What the splitter could not use, by kind.
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq)]
pub struct FrameErrors {
    /// Bad frames: a stretch of bytes between good frames in which a frame
    /// start failed its CRC (or had a message id this dialect lacks),
    /// counted once however many resynchronisation attempts it took.
    pub bad_crc: u64,
    /// Bytes skipped while looking for a frame start.
    pub garbage_bytes: u64,
    /// Frames cut off at the end of a datagram.
    pub truncated: u64,
    /// Valid frames with incompat_flags this implementation does not know
    /// (MAVLink 2 says: drop them).
    pub unknown_flags: u64,
}

/// The frame starting at `b[0]` (a start byte), once enough of its header
/// is there to tell: (header length, payload length, whole length).
fn frame_layout(b: &[u8]) -> Option<(usize, usize, usize)> {
    let len = usize::from(*b.get(1)?);
    if b[0] == STX_V2 {
        let signed = b.get(2)? & IFLAG_SIGNED != 0;
        let sig = if signed { SIGNATURE_LEN } else { 0 };
        Some((V2_HEADER, len, V2_HEADER + len + 2 + sig))
    } else {
        Some((V1_HEADER, len, V1_HEADER + len + 2))
    }
}

impl Default for FrameSplitter {
    fn default() -> Self {
        FrameSplitter {
            buf: Vec::new(),
            frames: 0,
            errors: FrameErrors::default(),
            resyncing: false,
            unknown_ids: 0,
            at_frame_end: true,
        }
    }
}

/// Splits a byte stream (serial) or datagrams (UDP) into frames.
#[derive(Debug)]
pub struct FrameSplitter {
    buf: Vec<u8>,
    pub frames: u64,
    pub errors: FrameErrors,
    /// Inside a bad stretch (a CRC failed since the last good frame).
    resyncing: bool,
    /// Frames of message ids this dialect lacks, passed on unchecked.
    pub unknown_ids: u64,
    /// The buffer starts where the last good frame ended.
    at_frame_end: bool,
}

impl FrameSplitter {
    /// Bytes of a stream: frames may span calls.
    pub fn push_stream(&mut self, bytes: &[u8]) -> Vec<RawFrame> {
        self.buf.extend_from_slice(bytes);
        self.drain(false)
    }

    /// One datagram: frames never span datagrams, so a partial tail is dropped.
    pub fn push_datagram(&mut self, bytes: &[u8]) -> Vec<RawFrame> {
        self.buf.clear();
        self.buf.extend_from_slice(bytes);
        let out = self.drain(true);
        self.buf.clear();
        self.resyncing = false;
        out
    }

    /// Frames from the buffer; `complete`: no more bytes will follow (a
    /// datagram), so a frame start running past the end is no frame and the
    /// search goes on after it (a real frame may follow a stray start byte).
    fn drain(&mut self, complete: bool) -> Vec<RawFrame> {
        let mut out = Vec::new();
        let mut i = 0;
        let b = &self.buf;
        let mut at_boundary = complete || self.at_frame_end;
        loop {
            // Find a start byte.
            let start = match b[i..].iter().position(|&c| c == STX_V1 || c == STX_V2) {
                Some(k) => i + k,
                None => {
                    self.errors.garbage_bytes += (b.len() - i) as u64;
                    i = b.len();
                    break;
                }
            };
            self.errors.garbage_bytes += (start - i) as u64;
            at_boundary &= start == i;
            i = start;
            let (hdr, len, total) = match frame_layout(&b[i..]) {
                Some(l) if b.len() >= i + l.2 => l,
                _ if !complete => break,
                _ => {
                    at_boundary = false;
                    // Cut short, or a stray start byte: counted once per
                    // stretch, and searched on from the next byte.
                    if !self.resyncing {
                        self.errors.truncated += 1;
                        self.resyncing = true;
                    }
                    self.errors.garbage_bytes += 1;
                    i += 1;
                    continue;
                }
            };
            let f = &b[i..i + total];
            let msgid = if f[0] == STX_V2 {
                u32::from_le_bytes([f[7], f[8], f[9], 0])
            } else {
                u32::from(f[5])
            };
            let crc = frame_crc(&f[1..hdr + len], msgid);
            // A message id this dialect lacks has no CRC_EXTRA to check
            // against: passed on unchecked, as MAVLink routers do, but only
            // a MAVLink 2 frame where one is due (at a datagram's start or
            // right after a good frame, never inside garbage) with flags
            // this implementation knows and a frame start (or the
            // datagram's end) right after it.
            let crc_ok = crc.to_le_bytes() == [f[hdr + len], f[hdr + len + 1]];
            // What follows must be a frame start or the datagram's end.
            let next = match b.get(i + total) {
                Some(&c) => Some(c == STX_V1 || c == STX_V2),
                None if complete => Some(true),
                None => None,
            };
            let plausible = f[0] == STX_V2 && f[2] & !IFLAG_SIGNED == 0 && f[3] == 0;
            if !crc_ok && at_boundary && plausible && next.is_none() {
                // An unknown id's frame may end here: wait for one more byte.
                break;
            }
            let unknown = !crc_ok
                && at_boundary
                && plausible
                && next == Some(true)
                && MavMessage::default_message_from_id(msgid).is_none();
            if unknown {
                self.unknown_ids += 1;
            }
            if crc_ok || unknown {
                if f[0] == STX_V2 && f[2] & !IFLAG_SIGNED != 0 {
                    self.errors.unknown_flags += 1;
                } else {
                    out.push(RawFrame { bytes: f.to_vec() });
                    self.frames += 1;
                }
                self.resyncing = false;
                at_boundary = true;
                i += total;
            } else {
                // Not a frame after all: resynchronise one byte later.
                at_boundary = false;
                if !self.resyncing {
                    self.errors.bad_crc += 1;
                    self.resyncing = true;
                }
                self.errors.garbage_bytes += 1;
                i += 1;
            }
        }
        // The bytes kept start where a frame is due only if nothing was
        // skipped before them.
        self.at_frame_end = at_boundary;
        self.buf.drain(..i);
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mav::dialect::*;

    fn hb() -> MavMessage {
        MavMessage::HEARTBEAT(HEARTBEAT_DATA {
            custom_mode: 5,
            mavtype: MavType::MAV_TYPE_QUADROTOR,
            autopilot: MavAutopilot::MAV_AUTOPILOT_PX4,
            base_mode: MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
            system_status: MavState::MAV_STATE_STANDBY,
            mavlink_version: 3,
        })
    }
    fn h(seq: u8) -> MavHeader {
        MavHeader {
            system_id: 7,
            component_id: 191,
            sequence: seq,
        }
    }

    /// A MAVLink 2 frame of a message id no dialect here knows.
    fn unknown_frame(seq: u8) -> Vec<u8> {
        let id: u32 = 300_000;
        let payload = [1u8, 2, 3, 4];
        let mut b = vec![STX_V2, payload.len() as u8, 0, 0, seq, 7, 1];
        b.extend_from_slice(&id.to_le_bytes()[..3]);
        b.extend_from_slice(&payload);
        // Its CRC_EXTRA, which only its own dialect knows.
        let crc = crc_accumulate(crc_accumulate(0xffff, &b[1..]), &[77]);
        b.extend_from_slice(&crc.to_le_bytes());
        b
    }

    #[test]
    fn a_frame_of_an_unknown_id_passes_where_a_frame_is_due_only() {
        let known = encode_frame(h(1), &hb()).bytes;
        // At a datagram's start and right after a good frame: passed.
        let mut s = FrameSplitter::default();
        let dgram = [unknown_frame(0), known.clone(), unknown_frame(2)].concat();
        let out = s.push_datagram(&dgram);
        assert_eq!(out.len(), 3);
        assert_eq!(out[0].message_id(), 300_000);
        assert!(out[0].decode().is_err());
        assert_eq!(s.unknown_ids, 2);
        // In a stream split anywhere, the same; the last waits for the
        // next frame's start byte to show where it ends.
        let mut st = FrameSplitter::default();
        let mut n = 0;
        for chunk in dgram.chunks(5) {
            n += st.push_stream(chunk).len();
        }
        assert_eq!((n, st.unknown_ids), (2, 1));
        n += st.push_stream(&known).len();
        assert_eq!((n, st.unknown_ids), (4, 2));
        // After garbage, an unknown id cannot be told from garbage: dropped.
        let mut g = FrameSplitter::default();
        let out =
            g.push_datagram(&[[0x55u8, 0x13].to_vec(), unknown_frame(0), known.clone()].concat());
        assert_eq!(out.len(), 1);
        assert_eq!(g.unknown_ids, 0);
        // A known id with a bad CRC is still bad, wherever it is.
        let mut bad = known.clone();
        let last = bad.len() - 1;
        bad[last] ^= 0xff;
        let mut k = FrameSplitter::default();
        assert!(k.push_datagram(&bad).is_empty());
        assert_eq!(k.errors.bad_crc, 1);
    }

    #[test]
    fn crc_matches_the_reference_check_value() {
        // CRC-16/MCRF4XX of "123456789" is 0x6F91.
        assert_eq!(crc_accumulate(0xffff, b"123456789"), 0x6f91);
    }

    #[test]
    fn a_stream_split_anywhere_gives_the_same_frames_and_counts_garbage() {
        let mut bytes = b"xx".to_vec();
        let a = encode_frame(h(1), &hb());
        let b = encode_frame(
            h(2),
            &super::super::status_text(MavSeverity::MAV_SEVERITY_INFO, "hi"),
        );
        bytes.extend(&a.bytes);
        bytes.extend(b"\xfd\x03junk");
        bytes.extend(&b.bytes);
        for cut in 0..bytes.len() {
            let mut s = FrameSplitter::default();
            let mut got = s.push_stream(&bytes[..cut]);
            got.extend(s.push_stream(&bytes[cut..]));
            assert_eq!(got, vec![a.clone(), b.clone()], "cut at {cut}");
            assert!(s.errors.garbage_bytes >= 2 + 6, "cut at {cut}");
        }
        let m = a.decode().unwrap();
        assert_eq!(m, hb());
        assert_eq!((a.system_id(), a.component_id(), a.sequence()), (7, 191, 1));
        assert_eq!(a.message_id(), 0);
    }

    #[test]
    fn a_corrupt_frame_is_counted_and_the_next_one_still_found() {
        let mut bad = encode_frame(h(1), &hb()).bytes;
        bad[12] ^= 0x55;
        let good = encode_frame(h(2), &hb());
        let mut s = FrameSplitter::default();
        let mut d = bad.clone();
        d.extend(&good.bytes);
        assert_eq!(s.push_datagram(&d), vec![good.clone()]);
        assert_eq!(s.errors.bad_crc, 1);
        // Unknown incompat flags: a valid frame, dropped and counted.
        let mut odd = good.bytes.clone();
        odd[2] = 0x02;
        super::restamp_crc(&mut odd);
        assert!(s.push_datagram(&odd).is_empty());
        assert_eq!(s.errors.unknown_flags, 1);
        // A datagram cut short is dropped whole and counted.
        assert!(s.push_datagram(&good.bytes[..10]).is_empty());
        assert_eq!(s.errors.truncated, 1);
        assert_eq!(s.push_datagram(&good.bytes), vec![good]);
    }

    #[test]
    fn bad_frames_are_counted_per_stretch_not_per_resync_attempt() {
        // Fuzz-like datagrams full of start bytes: each one is one bad
        // stretch (issue 13: 1.2 M "bad frames" from 120k datagrams).
        let mut x: u32 = 12345;
        let mut noise = |n: usize| -> Vec<u8> {
            (0..n)
                .map(|k| {
                    x = x.wrapping_mul(1_103_515_245).wrapping_add(12_345);
                    if k % 3 == 0 {
                        STX_V2
                    } else {
                        (x >> 16) as u8
                    }
                })
                .collect()
        };
        let mut s = FrameSplitter::default();
        for _ in 0..100 {
            s.push_datagram(&noise(300));
        }
        assert_eq!(s.errors.bad_crc + s.errors.truncated, 100, "{:?}", s.errors);
        assert!(s.errors.garbage_bytes >= 100 * 290, "{:?}", s.errors);
        // Two bad stretches with a good frame between them: two.
        let good = encode_frame(h(3), &hb());
        let mut d = noise(40);
        d.extend(&good.bytes);
        d.extend(noise(40));
        d.extend(&good.bytes);
        let mut s = FrameSplitter::default();
        assert_eq!(s.push_datagram(&d), vec![good.clone(), good.clone()]);
        assert_eq!(s.errors.bad_crc + s.errors.truncated, 2, "{:?}", s.errors);
        // The same on a stream read in two parts, cut inside a stretch: a
        // stray start byte's claimed length is waited for (more bytes may
        // come), so the frames appear once that many bytes are in.
        let mut s = FrameSplitter::default();
        d.extend(vec![0u8; 600]);
        let (a, b) = d.split_at(20);
        let mut got = s.push_stream(a);
        got.extend(s.push_stream(b));
        assert_eq!(got, vec![good.clone(), good]);
        assert_eq!(s.errors.bad_crc, 2, "{:?}", s.errors);
    }

    #[test]
    fn a_new_sequence_number_keeps_the_frame_valid() {
        let f = encode_frame(h(1), &hb()).with_sequence(200);
        let mut s = FrameSplitter::default();
        let got = s.push_datagram(&f.bytes);
        assert_eq!(got.len(), 1);
        assert_eq!(got[0].sequence(), 200);
        assert_eq!(got[0].decode().unwrap(), hb());
    }
}
