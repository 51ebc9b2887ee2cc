//! How often each message reaches each ground-station peer: a telemetry
//! radio's budget per endpoint. A peer gets the FCU's control-rate streams
//! at its endpoint's rate (the long ones at a fifth of it), everything
//! else as it comes, unless it asked otherwise with SET_MESSAGE_INTERVAL
//! addressed to the companion: then that message id reaches that peer at
//! the interval it asked (or never, −1; its default again, 0), whoever
//! sends it (the FCU or the companion). Named messages (DEBUG_VECT,
//! NAMED_VALUE_*, DEBUG_FLOAT_ARRAY) are paced per name. Time is an
//! argument (s). The sequence numbers stay gap-free: see `sequencer`.

use std::collections::HashMap;
use std::hash::Hash;

/// Message ids the FCU sends at control rate (thinned by default).
pub const HIGH_RATE: [u32; 8] = [30, 31, 32, 83, 105, 116, 245, 331];
/// Of those, the long ones (HIGHRES_IMU, HIL_STATE_QUATERNION, ODOMETRY:
/// 70–230 bytes) that no ground station's display needs fast.
pub const HEAVY: [u32; 3] = [105, 116, 331];
pub const HEAVY_SHARE: f64 = 0.2;
/// Peer-message pairs kept at most; past that the table starts afresh
/// (a peer asking for every id cannot grow it).
const MAX_ENTRIES: usize = 8192;

/// What a peer asked for one message id.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Asked {
    /// Never.
    Off,
    /// At most once per this many seconds.
    Every(f64),
}

/// Why a SET_MESSAGE_INTERVAL is not taken.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Refused {
    /// param1 is not a whole message id.
    NotAnId,
    /// param2 is neither −1, 0 nor a positive interval (µs).
    BadInterval,
}

#[derive(Debug)]
pub struct Budget<P> {
    /// The endpoint's rate for the FCU's control-rate streams, by link
    /// (Hz; 0: no limit).
    stream_hz: HashMap<usize, f64>,
    default_hz: f64,
    asked: HashMap<(P, u32), Asked>,
    last: HashMap<(P, u32, u64), f64>,
}

/// A SET_MESSAGE_INTERVAL's (param1, param2) as a request.
pub fn parse_request(p1: f32, p2: f32) -> Result<(u32, Option<Asked>), Refused> {
    if !(p1.is_finite() && p1 >= 0.0 && p1.fract() == 0.0 && p1 < 16_777_216.0) {
        return Err(Refused::NotAnId);
    }
    let asked = match p2 {
        -1.0 => Some(Asked::Off),
        0.0 => None,
        v if v.is_finite() && v > 0.0 => Some(Asked::Every(f64::from(v) * 1e-6)),
        _ => return Err(Refused::BadInterval),
    };
    Ok((p1 as u32, asked))
}

/// A peer knows its link (the endpoint whose rate applies).
pub trait HasLink {
    fn link(&self) -> usize;
}

impl HasLink for (usize, std::net::SocketAddr) {
    fn link(&self) -> usize {
        self.0
    }
}

impl<P: Copy + Eq + Hash + HasLink> Budget<P> {
    pub fn with_rates(default_hz: f64, per_link: &[(usize, f64)]) -> Self {
        Budget {
            stream_hz: per_link.iter().copied().collect(),
            default_hz,
            asked: HashMap::new(),
            last: HashMap::new(),
        }
    }

    /// A peer's request for a message id (None: its default again).
    pub fn ask(&mut self, peer: P, id: u32, asked: Option<Asked>) {
        if self.asked.len() >= MAX_ENTRIES && !self.asked.contains_key(&(peer, id)) {
            self.asked.clear();
        }
        match asked {
            Some(a) => {
                self.asked.insert((peer, id), a);
            }
            None => {
                self.asked.remove(&(peer, id));
            }
        }
    }

    /// The interval a peer gets a message id at (None: as it comes).
    pub fn period(&self, peer: P, id: u32) -> Option<Asked> {
        if let Some(a) = self.asked.get(&(peer, id)) {
            return Some(*a);
        }
        let hz = *self.stream_hz.get(&peer.link()).unwrap_or(&self.default_hz);
        if hz <= 0.0 || !HIGH_RATE.contains(&id) {
            return None;
        }
        let hz = if HEAVY.contains(&id) {
            hz * HEAVY_SHARE
        } else {
            hz
        };
        Some(Asked::Every(1.0 / hz))
    }

    /// Whether this frame (message `id`, `instance` for named messages)
    /// goes to `peer` at `now`; counted as sent if it does.
    pub fn pass(&mut self, peer: P, id: u32, instance: u64, now: f64) -> bool {
        let every = match self.period(peer, id) {
            None => return true,
            Some(Asked::Off) => return false,
            Some(Asked::Every(s)) => s,
        };
        let key = (peer, id, instance);
        match self.last.get(&key) {
            // (1 µs of slack: the clock's rounding.)
            Some(&t) if now - t < every - 1e-6 => false,
            _ => {
                if self.last.len() >= MAX_ENTRIES {
                    self.last.clear();
                }
                self.last.insert(key, now);
                true
            }
        }
    }

    /// A peer is gone: what it asked with it.
    pub fn forget(&mut self, peer: P) {
        self.asked.retain(|(p, _), _| *p != peer);
        self.last.retain(|(p, _, _), _| *p != peer);
    }
}

/// The instance a named message is paced by: its name (or DEBUG_FLOAT_ARRAY's
/// array id), read from the payload (MAVLink 2 may have cut its trailing
/// zeros). 0 for every other message.
pub fn instance(id: u32, payload: &[u8]) -> u64 {
    let field = |from: usize, to: usize| -> u64 {
        let mut h: u64 = 0xcbf2_9ce4_8422_2325;
        for i in from..to {
            h = (h ^ u64::from(payload.get(i).copied().unwrap_or(0))).wrapping_mul(0x100_0000_01b3);
        }
        h
    };
    match id {
        250 => field(20, 30),      // DEBUG_VECT: time_usec, x, y, z, name[10]
        251 | 252 => field(8, 18), // NAMED_VALUE_FLOAT/INT: time_boot_ms, value, name[10]
        350 => field(8, 10),       // DEBUG_FLOAT_ARRAY: time_usec, array_id
        _ => 0,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::net::SocketAddr;

    fn peer(link: usize, port: u16) -> (usize, SocketAddr) {
        (link, SocketAddr::from(([127, 0, 0, 1], port)))
    }

    fn count(
        b: &mut Budget<(usize, SocketAddr)>,
        p: (usize, SocketAddr),
        id: u32,
        inst: u64,
        hz: f64,
        secs: f64,
    ) -> usize {
        let n = (hz * secs) as usize;
        (0..n)
            .filter(|i| b.pass(p, id, inst, *i as f64 / hz))
            .count()
    }

    #[test]
    fn each_endpoint_gets_the_fcus_streams_at_its_own_rate_and_the_rest_as_they_come() {
        // Link 1 a radio at 4 Hz; link 2 at the default 10 Hz.
        let mut b = Budget::with_rates(10.0, &[(1, 4.0)]);
        let (radio, wifi) = (peer(1, 1), peer(2, 2));
        assert_eq!(count(&mut b, radio, 30, 0, 250.0, 10.0), 40);
        assert_eq!(count(&mut b, wifi, 30, 0, 250.0, 10.0), 100);
        // HIGHRES_IMU at a fifth.
        assert_eq!(count(&mut b, wifi, 105, 0, 250.0, 10.0), 20);
        // Not a control-rate stream: untouched.
        assert_eq!(count(&mut b, radio, 33, 0, 5.0, 10.0), 50);
    }

    #[test]
    fn a_peers_request_sets_its_rate_only_and_zero_restores_the_default() {
        let mut b = Budget::with_rates(10.0, &[]);
        let (a, c) = (peer(1, 1), peer(1, 2));
        let (id, asked) = parse_request(30.0, 1e6).unwrap();
        b.ask(a, id, asked);
        assert_eq!(count(&mut b, a, 30, 0, 250.0, 10.0), 10);
        assert_eq!(count(&mut b, c, 30, 0, 250.0, 10.0), 100);
        // Off, then the default again.
        let (id, asked) = parse_request(30.0, -1.0).unwrap();
        b.ask(a, id, asked);
        assert_eq!(count(&mut b, a, 30, 0, 250.0, 1.0), 0);
        let (id, asked) = parse_request(30.0, 0.0).unwrap();
        b.ask(a, id, asked);
        assert_eq!(b.period(a, 30), Some(Asked::Every(0.1)));
        // Faster than the default, for the companion's own messages too.
        let (id, asked) = parse_request(250.0, 5e5).unwrap();
        b.ask(a, id, asked);
        // Two names at 10 Hz each, paced apart: 2 Hz each.
        let (n1, n2) = (
            instance(
                250,
                &[0; 20].iter().chain(b"EE_ERR").copied().collect::<Vec<_>>(),
            ),
            instance(
                250,
                &[0; 20].iter().chain(b"LOOP").copied().collect::<Vec<_>>(),
            ),
        );
        assert_ne!(n1, n2);
        assert_eq!(count(&mut b, a, 250, n1, 10.0, 10.0), 20);
        assert_eq!(count(&mut b, a, 250, n2, 10.0, 10.0), 20);
        b.forget(a);
        assert_eq!(b.period(a, 250), None);
    }

    #[test]
    fn requests_that_are_no_request_are_refused() {
        for (p1, p2, why) in [
            (f32::NAN, 1e6, Refused::NotAnId),
            (30.5, 1e6, Refused::NotAnId),
            (-1.0, 1e6, Refused::NotAnId),
            (30.0, f32::NAN, Refused::BadInterval),
            (30.0, -2.0, Refused::BadInterval),
            (30.0, f32::INFINITY, Refused::BadInterval),
        ] {
            assert_eq!(parse_request(p1, p2), Err(why), "{p1} {p2}");
        }
    }

    #[test]
    fn a_name_cut_short_by_mavlink_2_reads_as_the_same_name() {
        let mut full = vec![0u8; 30];
        full[20..24].copy_from_slice(b"LOOP");
        let cut = &full[..24];
        assert_eq!(instance(250, &full), instance(250, cut));
    }
}
