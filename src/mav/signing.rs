//! MAVLink 2 message signing: keys, signatures, and the per-link check of
//! incoming frames (policy, allow-list, replay). Time is an argument: the
//! caller passes the signing clock (10 µs units since 2015-01-01 UTC).

use super::frame::{restamp_crc, RawFrame, IFLAG_SIGNED};
use sha2::{Digest, Sha256};
use std::collections::HashMap;

/// Unix time of the signing epoch, 2015-01-01T00:00:00Z.
pub const EPOCH_UNIX_S: u64 = 1_420_070_400;
/// A new stream may start at most this far (10 µs units) behind our clock.
pub const NEW_STREAM_WINDOW: u64 = 60 * 100_000;

/// Signing timestamp for a Unix time in microseconds.
pub fn timestamp_from_unix_us(unix_us: u64) -> u64 {
    unix_us.saturating_sub(EPOCH_UNIX_S * 1_000_000) / 10
}

#[derive(Clone, PartialEq, Eq)]
pub struct SigningKey(pub [u8; 32]);

impl std::fmt::Debug for SigningKey {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        // Never print the secret.
        write!(f, "SigningKey(..)")
    }
}

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum KeyError {
    #[error("a signing key is 64 hex digits (32 bytes); this one has {0} characters")]
    Length(usize),
    #[error("a signing key is hex; {0:?} is not a hex digit")]
    NotHex(char),
}

impl SigningKey {
    /// 64 hex digits, surrounding whitespace ignored.
    pub fn from_hex(s: &str) -> Result<Self, KeyError> {
        let s = s.trim();
        if s.chars().count() != 64 {
            return Err(KeyError::Length(s.chars().count()));
        }
        let mut k = [0u8; 32];
        let digits: Vec<char> = s.chars().collect();
        for (i, pair) in digits.chunks(2).enumerate() {
            let hi = pair[0].to_digit(16).ok_or(KeyError::NotHex(pair[0]))?;
            let lo = pair[1].to_digit(16).ok_or(KeyError::NotHex(pair[1]))?;
            k[i] = (hi * 16 + lo) as u8;
        }
        Ok(SigningKey(k))
    }

    /// SHA-256 of the passphrase, as MAVProxy (`signing setup`) and QGC derive it.
    pub fn from_passphrase(p: &str) -> Self {
        SigningKey(Sha256::digest(p.as_bytes()).into())
    }

    /// First 6 bytes of SHA-256(key ‖ frame through CRC ‖ link id ‖ timestamp).
    pub fn signature(&self, unsigned_part: &[u8], link_id: u8, timestamp: u64) -> [u8; 6] {
        let mut h = Sha256::new();
        h.update(self.0);
        h.update(unsigned_part);
        h.update([link_id]);
        h.update(&timestamp.to_le_bytes()[..6]);
        let d = h.finalize();
        let mut s = [0u8; 6];
        s.copy_from_slice(&d[..6]);
        s
    }

    /// The frame signed (MAVLink 2 only; a MAVLink 1 frame is returned as is).
    pub fn sign(&self, frame: &RawFrame, link_id: u8, timestamp: u64) -> RawFrame {
        if frame.bytes[0] != super::frame::STX_V2 {
            return frame.clone();
        }
        let mut b = frame.stripped().bytes;
        b[2] |= IFLAG_SIGNED;
        restamp_crc(&mut b);
        let sig = self.signature(&b, link_id, timestamp);
        b.push(link_id);
        b.extend_from_slice(&timestamp.to_le_bytes()[..6]);
        b.extend_from_slice(&sig);
        RawFrame { bytes: b }
    }

    pub fn verifies(&self, frame: &RawFrame) -> bool {
        match frame.signature() {
            Some((link, ts, sig)) => self.signature(frame.unsigned_part(), link, ts) == sig,
            None => false,
        }
    }
}

/// What a link does with signatures.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Deserialize, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Policy {
    /// No signing: outgoing frames unsigned, incoming signatures not checked.
    Off,
    /// Sign outgoing frames; accept unsigned frames, but a signed frame must verify.
    AcceptUnsigned,
    /// Sign outgoing frames; drop every frame that is not correctly signed.
    Require,
}

impl Policy {
    pub fn signs(self) -> bool {
        self != Policy::Off
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Rejection {
    Unsigned,
    BadSignature,
    /// Timestamp not after the last one of its stream.
    Replay,
    /// A new stream too far behind our clock.
    Stale,
    /// Source system not on the allow-list.
    NotAllowed,
}

/// Counts of what a link dropped, by reason.
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq)]
pub struct SignatureCounts {
    pub accepted_signed: u64,
    pub accepted_unsigned: u64,
    pub unsigned: u64,
    pub bad_signature: u64,
    pub replay: u64,
    pub stale: u64,
    pub not_allowed: u64,
}

impl SignatureCounts {
    /// Frames dropped for signing reasons (not the allow-list).
    pub fn rejected(&self) -> u64 {
        self.unsigned + self.bad_signature + self.replay + self.stale
    }
}

/// The last timestamp of every signed stream, keyed (system, component,
/// link id) as the spec keys streams. One table serves every link, so a
/// frame captured on one endpoint and replayed to another is still a
/// replay; it is saved, so a restart does not forget it. (Two ground
/// stations with the same ids must use different link ids.)
#[derive(Debug, Default, Clone, PartialEq)]
pub struct ReplayTable {
    streams: HashMap<(u8, u8, u8), u64>,
    /// Changed since the last [`ReplayTable::render`].
    pub dirty: bool,
}

#[derive(Debug, thiserror::Error, PartialEq)]
#[error("line {line}: {why}")]
pub struct ReplayFileError {
    pub line: usize,
    pub why: String,
}

impl ReplayTable {
    fn judge(&mut self, stream: (u8, u8, u8), ts: u64, now: u64) -> Result<(), Rejection> {
        match self.streams.get(&stream) {
            Some(&last) if ts <= last => return Err(Rejection::Replay),
            None if ts + NEW_STREAM_WINDOW < now => return Err(Rejection::Stale),
            _ => {}
        }
        self.streams.insert(stream, ts);
        self.dirty = true;
        Ok(())
    }

    pub fn len(&self) -> usize {
        self.streams.len()
    }

    pub fn is_empty(&self) -> bool {
        self.streams.is_empty()
    }

    /// One line per stream: `system component link timestamp`.
    pub fn render(&mut self) -> String {
        self.dirty = false;
        let mut rows: Vec<_> = self.streams.iter().collect();
        rows.sort();
        let mut out = String::from("# system component link last-timestamp (10 us since 2015)\n");
        for ((s, c, l), ts) in rows {
            out.push_str(&format!("{s} {c} {l} {ts}\n"));
        }
        out
    }

    pub fn parse(text: &str) -> Result<Self, ReplayFileError> {
        let mut t = ReplayTable::default();
        for (i, raw) in text.lines().enumerate() {
            let line = raw.trim();
            if line.is_empty() || line.starts_with('#') {
                continue;
            }
            let fail = |why: String| ReplayFileError { line: i + 1, why };
            let f: Vec<&str> = line.split_whitespace().collect();
            if f.len() != 4 {
                return Err(fail(format!(
                    "{line:?}: expected 4 numbers, found {}",
                    f.len()
                )));
            }
            let id = |k: usize| {
                f[k].parse::<u8>()
                    .map_err(|_| fail(format!("{:?} is not an id 0..255", f[k])))
            };
            let ts = f[3]
                .parse::<u64>()
                .map_err(|_| fail(format!("{:?} is not a timestamp", f[3])))?;
            t.streams.insert((id(0)?, id(1)?, id(2)?), ts);
        }
        Ok(t)
    }
}

/// The incoming side of one link.
#[derive(Debug)]
pub struct Verifier {
    key: Option<SigningKey>,
    policy: Policy,
    allowed: Option<Vec<u8>>,
    pub counts: SignatureCounts,
}

impl Verifier {
    /// A policy other than Off needs a key; without one the link is Off.
    pub fn new(key: Option<SigningKey>, policy: Policy, allowed: Option<Vec<u8>>) -> Self {
        let policy = if key.is_none() { Policy::Off } else { policy };
        Verifier {
            key,
            policy,
            allowed,
            counts: SignatureCounts::default(),
        }
    }

    pub fn policy(&self) -> Policy {
        self.policy
    }

    /// Accept or reject one frame; `now` is our signing clock, `replay`
    /// the table every link shares.
    pub fn check(
        &mut self,
        f: &RawFrame,
        now: u64,
        replay: &mut ReplayTable,
    ) -> Result<(), Rejection> {
        let r = self.judge(f, now, replay);
        let c = &mut self.counts;
        match r {
            Ok(()) if f.is_signed() && self.policy.signs() => c.accepted_signed += 1,
            Ok(()) => c.accepted_unsigned += 1,
            Err(Rejection::Unsigned) => c.unsigned += 1,
            Err(Rejection::BadSignature) => c.bad_signature += 1,
            Err(Rejection::Replay) => c.replay += 1,
            Err(Rejection::Stale) => c.stale += 1,
            Err(Rejection::NotAllowed) => c.not_allowed += 1,
        }
        r
    }

    fn judge(&self, f: &RawFrame, now: u64, replay: &mut ReplayTable) -> Result<(), Rejection> {
        if let Some(a) = &self.allowed {
            if !a.contains(&f.system_id()) {
                return Err(Rejection::NotAllowed);
            }
        }
        let key = match (&self.key, self.policy) {
            (_, Policy::Off) | (None, _) => return Ok(()),
            (Some(k), _) => k,
        };
        let Some((link, ts, _)) = f.signature() else {
            return if self.policy == Policy::Require {
                Err(Rejection::Unsigned)
            } else {
                Ok(())
            };
        };
        if !key.verifies(f) {
            return Err(Rejection::BadSignature);
        }
        replay.judge((f.system_id(), f.component_id(), link), ts, now)
    }
}

/// Our outgoing signing clock: strictly increasing, never behind the wall
/// clock, and never behind what an earlier run used (`floor`, persisted).
#[derive(Debug, Clone, Copy)]
pub struct SigningClock {
    last: u64,
}

impl SigningClock {
    /// `persisted` is the last value saved by an earlier run; `margin` covers
    /// the timestamps used after that save and before the run ended.
    pub fn resume(persisted: u64, margin: u64) -> Self {
        SigningClock {
            last: persisted.saturating_add(margin),
        }
    }
    pub fn next(&mut self, now: u64) -> u64 {
        self.last = now.max(self.last + 1);
        self.last
    }
    pub fn last(&self) -> u64 {
        self.last
    }
}

#[cfg(test)]
mod tests {
    use super::super::frame::encode_frame;
    use super::super::{status_text, MavHeader};
    use super::*;
    use crate::mav::dialect::MavSeverity;

    fn frame(sys: u8) -> RawFrame {
        encode_frame(
            MavHeader {
                system_id: sys.into(),
                component_id: 190,
                sequence: 9,
            },
            &status_text(MavSeverity::MAV_SEVERITY_INFO, "signed"),
        )
    }

    #[test]
    fn keys_come_from_hex_or_a_passphrase() {
        let k = SigningKey::from_passphrase("abc");
        // SHA-256("abc").
        let hex = "ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad";
        assert_eq!(SigningKey::from_hex(hex).unwrap(), k);
        assert_eq!(SigningKey::from_hex("12"), Err(KeyError::Length(2)));
        let bad = format!("{}zz", &hex[..62]);
        assert_eq!(SigningKey::from_hex(&bad), Err(KeyError::NotHex('z')));
    }

    #[test]
    fn a_signed_frame_verifies_decodes_and_strips_back() {
        let k = SigningKey::from_passphrase("secret");
        let f = frame(255);
        let s = k.sign(&f, 3, 1234);
        assert!(s.is_signed());
        assert_eq!(s.bytes.len(), f.bytes.len() + 13);
        assert!(k.verifies(&s));
        assert!(!SigningKey::from_passphrase("other").verifies(&s));
        assert_eq!(s.signature().unwrap().0, 3);
        assert_eq!(s.signature().unwrap().1, 1234);
        assert_eq!(s.decode().unwrap(), f.decode().unwrap());
        assert_eq!(s.stripped(), f);
        // The splitter accepts it (the CRC covers the flag).
        let mut sp = super::super::frame::FrameSplitter::default();
        assert_eq!(sp.push_datagram(&s.bytes), vec![s.clone()]);
        // One flipped signature byte fails.
        let mut t = s.clone();
        let n = t.bytes.len();
        t.bytes[n - 1] ^= 1;
        assert!(!k.verifies(&t));
    }

    #[test]
    fn the_verifier_applies_policy_replay_and_allow_list() {
        let k = SigningKey::from_passphrase("secret");
        let now = 10_000_000;
        let mut r = ReplayTable::default();
        let mut v = Verifier::new(Some(k.clone()), Policy::Require, Some(vec![255]));
        let s1 = k.sign(&frame(255), 0, now);
        assert_eq!(v.check(&s1, now, &mut r), Ok(()));
        assert_eq!(v.check(&s1, now, &mut r), Err(Rejection::Replay));
        assert_eq!(v.check(&frame(255), now, &mut r), Err(Rejection::Unsigned));
        let wrong = SigningKey::from_passphrase("nope").sign(&frame(255), 0, now + 1);
        assert_eq!(v.check(&wrong, now, &mut r), Err(Rejection::BadSignature));
        let old = k.sign(&frame(255), 1, now - NEW_STREAM_WINDOW - 1);
        assert_eq!(v.check(&old, now, &mut r), Err(Rejection::Stale));
        assert_eq!(
            v.check(&k.sign(&frame(42), 0, now + 5), now, &mut r),
            Err(Rejection::NotAllowed)
        );
        assert_eq!(
            v.check(&k.sign(&frame(255), 0, now + 2), now, &mut r),
            Ok(())
        );
        // An older frame of the same stream is a replay, whoever resends it.
        assert_eq!(
            v.check(&k.sign(&frame(255), 0, now + 1), now, &mut r),
            Err(Rejection::Replay)
        );
        assert_eq!(v.counts.rejected(), 5);
        assert_eq!(v.counts.not_allowed, 1);
        assert_eq!(v.counts.accepted_signed, 2);

        let mut lax = Verifier::new(Some(k.clone()), Policy::AcceptUnsigned, None);
        assert_eq!(lax.check(&frame(1), now, &mut r), Ok(()));
        assert_eq!(lax.check(&wrong, now, &mut r), Err(Rejection::BadSignature));
        // Without a key nothing is checked.
        let mut off = Verifier::new(None, Policy::Require, None);
        assert_eq!(off.policy(), Policy::Off);
        assert_eq!(off.check(&wrong, now, &mut r), Ok(()));
    }

    #[test]
    fn a_frame_accepted_on_one_link_is_a_replay_on_another_and_after_a_restart() {
        let k = SigningKey::from_passphrase("secret");
        let now = 10_000_000;
        let mut shared = ReplayTable::default();
        let mut a = Verifier::new(Some(k.clone()), Policy::Require, None);
        let mut b = Verifier::new(Some(k.clone()), Policy::AcceptUnsigned, None);
        let f = k.sign(&frame(255), 4, now);
        assert_eq!(a.check(&f, now, &mut shared), Ok(()));
        assert_eq!(b.check(&f, now, &mut shared), Err(Rejection::Replay));
        assert!(shared.dirty);
        // Saved and loaded by the next run: still a replay there.
        let text = shared.render();
        assert!(!shared.dirty);
        let mut loaded = ReplayTable::parse(&text).unwrap();
        assert_eq!(loaded, shared);
        let mut fresh = Verifier::new(Some(k.clone()), Policy::Require, None);
        assert_eq!(fresh.check(&f, now, &mut loaded), Err(Rejection::Replay));
        assert_eq!(
            fresh.check(&k.sign(&frame(255), 4, now + 1), now, &mut loaded),
            Ok(())
        );
        // A damaged file names its line.
        let e = ReplayTable::parse("# head\n1 2 3 4\n1 2 300 5\n").unwrap_err();
        assert_eq!(e.line, 3);
        assert!(e.why.contains("300"), "{e}");
        assert_eq!(ReplayTable::parse("1 2 3\n").unwrap_err().line, 1);
    }

    #[test]
    fn the_clock_never_repeats_or_goes_behind_a_saved_value() {
        let mut c = SigningClock::resume(1_000, 500);
        assert_eq!(c.next(10), 1_501);
        assert_eq!(c.next(10), 1_502);
        assert_eq!(c.next(5_000), 5_000);
        assert_eq!(c.next(5_000), 5_001);
        assert_eq!(timestamp_from_unix_us(EPOCH_UNIX_S * 1_000_000 + 20), 2);
    }
}
