//! The peers a `udpin` endpoint serves: admitted after their first good
//! frame, forgotten after a silence, limited in number and in rate. A full
//! table makes room for a signed newcomer by evicting the longest-silent
//! unsigned peer, and for anyone by evicting a peer silent for a while, so
//! spoofed addresses cannot lock the operator out. Time is an argument (s).

/// How fast one peer may send, frames/s, and how many at once.
pub const PEER_RATE: f64 = 300.0;
pub const PEER_BURST: f64 = 600.0;
/// A full table evicts a peer silent this long for any newcomer.
pub const EVICT_SILENT: f64 = 2.0;

#[derive(Debug, Clone)]
struct Peer<A> {
    addr: A,
    heard: f64,
    signed: bool,
    tokens: f64,
    refilled: f64,
}

#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Admission<A> {
    /// Already served.
    Known,
    New,
    /// New, in the place of this one.
    Evicted(A),
    /// No room: not served.
    Full,
}

#[derive(Debug, Clone)]
pub struct PeerTable<A> {
    max: usize,
    timeout: f64,
    peers: Vec<Peer<A>>,
}

impl<A: PartialEq + Clone> PeerTable<A> {
    pub fn new(max: usize, timeout: f64) -> Self {
        PeerTable {
            max,
            timeout,
            peers: Vec::new(),
        }
    }

    pub fn addrs(&self) -> impl Iterator<Item = &A> {
        self.peers.iter().map(|p| &p.addr)
    }

    pub fn len(&self) -> usize {
        self.peers.len()
    }

    pub fn is_empty(&self) -> bool {
        self.peers.is_empty()
    }

    /// A good frame from `addr` (`signed`: its signature verified).
    pub fn admit(&mut self, addr: &A, signed: bool, now: f64) -> Admission<A> {
        if let Some(p) = self.peers.iter_mut().find(|p| p.addr == *addr) {
            p.heard = now;
            p.signed |= signed;
            return Admission::Known;
        }
        let fresh = Peer {
            addr: addr.clone(),
            heard: now,
            signed,
            tokens: PEER_BURST,
            refilled: now,
        };
        if self.peers.len() < self.max {
            self.peers.push(fresh);
            return Admission::New;
        }
        let oldest = |ok: &dyn Fn(&Peer<A>) -> bool| {
            self.peers
                .iter()
                .enumerate()
                .filter(|(_, p)| ok(p))
                .min_by(|a, b| a.1.heard.total_cmp(&b.1.heard))
                .map(|(i, _)| i)
        };
        let victim = oldest(&|p| now - p.heard >= EVICT_SILENT).or_else(|| {
            if signed {
                oldest(&|p| !p.signed)
            } else {
                None
            }
        });
        match victim {
            Some(i) => Admission::Evicted(std::mem::replace(&mut self.peers[i], fresh).addr),
            None => Admission::Full,
        }
    }

    /// One frame's worth of `addr`'s allowance; false: over its rate, drop it.
    /// An address not in the table is not limited here.
    pub fn take(&mut self, addr: &A, now: f64) -> bool {
        let Some(p) = self.peers.iter_mut().find(|p| p.addr == *addr) else {
            return true;
        };
        let dt = (now - p.refilled).max(0.0);
        p.tokens = (p.tokens + dt * PEER_RATE).min(PEER_BURST);
        p.refilled = now;
        if p.tokens >= 1.0 {
            p.tokens -= 1.0;
            true
        } else {
            false
        }
    }

    /// Forget the peers silent for the timeout; returns them.
    pub fn expire(&mut self, now: f64) -> Vec<A> {
        let timeout = self.timeout;
        let (gone, kept): (Vec<_>, Vec<_>) =
            self.peers.drain(..).partition(|p| now - p.heard >= timeout);
        self.peers = kept;
        gone.into_iter().map(|p| p.addr).collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn peers_are_admitted_up_to_the_limit_and_forgotten_when_silent() {
        let mut t = PeerTable::new(2, 10.0);
        assert_eq!(t.admit(&1, false, 0.0), Admission::New);
        assert_eq!(t.admit(&1, false, 0.5), Admission::Known);
        assert_eq!(t.admit(&2, false, 1.0), Admission::New);
        // Both talking: an unsigned newcomer waits.
        assert_eq!(t.admit(&3, false, 1.5), Admission::Full);
        assert_eq!(t.expire(10.6), vec![1]);
        assert_eq!(t.addrs().cloned().collect::<Vec<_>>(), vec![2]);
    }

    #[test]
    fn spoofed_chatter_cannot_lock_out_a_signed_ground_station() {
        let mut t = PeerTable::new(32, 10.0);
        for a in 0..32 {
            assert_eq!(t.admit(&a, false, 0.0), Admission::New);
        }
        for a in 0..32 {
            t.admit(&a, false, 1.0);
        }
        assert_eq!(t.admit(&100, false, 1.0), Admission::Full);
        assert_eq!(t.admit(&101, true, 1.0), Admission::Evicted(0));
        // A signed peer is not evicted for another signed one while it talks.
        let mut s = PeerTable::new(1, 10.0);
        s.admit(&7, true, 0.0);
        assert_eq!(s.admit(&8, true, 0.5), Admission::Full);
        // But a silent one makes room for anyone.
        assert_eq!(s.admit(&9, false, 2.5), Admission::Evicted(7));
    }

    #[test]
    fn a_flooding_peer_is_held_to_its_rate_after_its_burst() {
        let mut t = PeerTable::new(4, 10.0);
        t.admit(&1, false, 0.0);
        let passed = (0..2000).filter(|_| t.take(&1, 0.0)).count();
        assert_eq!(passed, PEER_BURST as usize);
        // One second later, one second's worth.
        let passed = (0..2000).filter(|_| t.take(&1, 1.0)).count();
        assert_eq!(passed, PEER_RATE as usize);
        assert!(t.take(&99, 1.0), "unknown addresses are not limited here");
    }
}
