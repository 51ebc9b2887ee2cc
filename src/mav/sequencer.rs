//! Sequence numbers as each destination sees them.
//!
//! Ground stations count link loss per sender from the sequence numbers
//! (MAVProxy's "link loss", QGroundControl's link quality). A router that
//! forwards only some of a sender's frames to a peer — streams thinned to
//! a ground station's rate, frames addressed elsewhere, the companion's
//! replies to one peer — opens gaps that read as loss. So every frame sent
//! to a peer is renumbered in that peer's own sequence for its sender.
//! Frames lost before they reached us still show as gaps: each sender's
//! arrivals are tracked, and the gaps in them are carried over to every
//! peer's numbering.

use std::collections::HashMap;
use std::hash::Hash;

/// A sender: (system, component).
pub type Source = (u8, u8);

/// Senders (and peer-sender pairs) tracked at most; past that the tables
/// start afresh, which costs one sequence jump, not memory (a peer spoofing
/// every id cannot grow them).
const MAX_ENTRIES: usize = 4096;

#[derive(Debug, Clone, Copy)]
struct Arrivals {
    last: u8,
    /// Frames missing from this sender's arrivals so far.
    lost: u64,
}

#[derive(Debug, Clone, Copy)]
struct Numbering {
    last: u8,
    /// `Arrivals::lost` when this peer was last sent a frame.
    lost_seen: u64,
}

#[derive(Debug)]
pub struct Sequencer<P> {
    arrivals: HashMap<Source, Arrivals>,
    numbering: HashMap<(P, Source), Numbering>,
}

impl<P> Default for Sequencer<P> {
    fn default() -> Self {
        Sequencer {
            arrivals: HashMap::new(),
            numbering: HashMap::new(),
        }
    }
}

/// Frames missing between two consecutive arrivals. A step back by at most
/// half the ring is a duplicate or a reordered frame, not 255 lost.
fn missing(last: u8, seq: u8) -> u64 {
    let step = seq.wrapping_sub(last);
    if step == 0 || step > 128 {
        0
    } else {
        u64::from(step - 1)
    }
}

impl<P: Copy + Eq + Hash> Sequencer<P> {
    /// A frame of `from` arrived, numbered `seq` by its sender.
    pub fn arrived(&mut self, from: Source, seq: u8) {
        if self.arrivals.len() >= MAX_ENTRIES && !self.arrivals.contains_key(&from) {
            self.arrivals.clear();
        }
        self.arrivals
            .entry(from)
            .and_modify(|a| {
                // A late frame does not move the sender back.
                if matches!(seq.wrapping_sub(a.last), 1..=128) {
                    a.lost += missing(a.last, seq);
                    a.last = seq;
                }
            })
            .or_insert(Arrivals { last: seq, lost: 0 });
    }

    /// The number of the next frame of `from` sent to `to`: one past the
    /// last one `to` got, plus what was lost on the way in since then. The
    /// first frame to a peer keeps `seq`.
    pub fn next(&mut self, to: P, from: Source, seq: u8) -> u8 {
        let lost = self.arrivals.get(&from).map_or(0, |a| a.lost);
        if self.numbering.len() >= MAX_ENTRIES && !self.numbering.contains_key(&(to, from)) {
            self.numbering.clear();
        }
        let n = self
            .numbering
            .entry((to, from))
            .and_modify(|n| {
                let gap = lost.saturating_sub(n.lost_seen);
                n.last = n.last.wrapping_add(1).wrapping_add((gap % 256) as u8);
                n.lost_seen = lost;
            })
            .or_insert(Numbering {
                last: seq,
                lost_seen: lost,
            });
        n.last
    }

    /// A peer is gone: its numbering with it.
    pub fn forget(&mut self, to: P) {
        self.numbering.retain(|(p, _), _| *p != to);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const FCU: Source = (1, 1);
    const US: Source = (1, 191);

    /// What a ground station computes: frames missing by sequence.
    fn loss_seen(seqs: &[u8]) -> u64 {
        seqs.windows(2).map(|w| missing(w[0], w[1])).sum()
    }

    #[test]
    fn a_thinned_stream_reaches_each_peer_without_gaps() {
        let mut s = Sequencer::default();
        let (mut a, mut b) = (Vec::new(), Vec::new());
        for i in 0..1000u32 {
            let seq = i as u8;
            s.arrived(FCU, seq);
            // Peer a gets one frame in ten, peer b one in three.
            if i % 10 == 0 {
                a.push(s.next('a', FCU, seq));
            }
            if i % 3 == 0 {
                b.push(s.next('b', FCU, seq));
            }
        }
        assert_eq!((loss_seen(&a), loss_seen(&b)), (0, 0));
        assert_eq!((a.len(), b.len()), (100, 334));
        // Without renumbering, a would have seen 9 of 10 missing.
        let raw: Vec<u8> = (0..1000u32).step_by(10).map(|i| i as u8).collect();
        assert_eq!(loss_seen(&raw), 99 * 9);
    }

    #[test]
    fn frames_lost_on_the_way_in_still_show_as_gaps() {
        let mut s = Sequencer::default();
        let mut out = Vec::new();
        // The sender's frames 5..=9 and 40 never arrive; every arrival is forwarded.
        for i in (0u8..60).filter(|i| !(5..=9).contains(i) && *i != 40) {
            s.arrived(FCU, i);
            out.push(s.next('a', FCU, i));
        }
        assert_eq!(loss_seen(&out), 6);
        // Lost while this peer was not being sent anything: counted at its next frame.
        s.arrived(FCU, 70);
        s.arrived(FCU, 72);
        s.arrived(FCU, 73);
        let last = *out.last().unwrap();
        assert_eq!(s.next('a', FCU, 73), last.wrapping_add(1 + 10 + 1));
    }

    #[test]
    fn duplicates_and_reordering_are_not_loss_and_the_ring_wraps() {
        let mut s = Sequencer::<char>::default();
        for seq in [250u8, 251, 251, 250, 252, 253, 254, 255, 0, 1] {
            s.arrived(FCU, seq);
        }
        assert_eq!(s.arrivals[&FCU].lost, 0);
        s.arrived(FCU, 3);
        assert_eq!(s.arrivals[&FCU].lost, 1);
    }

    #[test]
    fn each_sender_and_peer_has_its_own_numbering() {
        let mut s = Sequencer::default();
        // The companion's own frames (never "arrived") to two peers: replies
        // to one peer do not open gaps at the other.
        let mut a = vec![s.next('a', US, 0)];
        let mut b = vec![s.next('b', US, 0)];
        for i in 1..300u32 {
            a.push(s.next('a', US, i as u8));
            if i % 7 != 0 {
                b.push(s.next('b', US, i as u8));
            }
            s.arrived(FCU, i as u8);
            s.next('a', FCU, i as u8);
        }
        assert_eq!((loss_seen(&a), loss_seen(&b)), (0, 0));
        s.forget('a');
        assert!(s.numbering.keys().all(|(p, _)| *p == 'b'));
    }

    #[test]
    fn spoofing_every_id_does_not_grow_the_tables() {
        let mut s = Sequencer::default();
        for sys in 0..=255u8 {
            for comp in 0..=255u8 {
                s.arrived((sys, comp), 0);
                s.next(0u8, (sys, comp), 0);
            }
        }
        assert!(s.arrivals.len() <= MAX_ENTRIES && s.numbering.len() <= MAX_ENTRIES);
    }
}
