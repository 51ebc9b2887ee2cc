//! Lockstep bookkeeping: which HIGHRES_IMU samples are waiting for their
//! answer, the latency from a sample to its answer, and whether the daemon
//! has started answering (from then on every sample waits for its answer).

use std::collections::VecDeque;
use std::time::Instant;

/// Samples older than this many are forgotten.
const PENDING: usize = 64;

#[derive(Debug, Default)]
pub struct Lockstep {
    /// (time_boot_ms, when sent) of samples not yet answered.
    pending: VecDeque<(u32, Instant)>,
    /// Sample-to-answer times, ms.
    pub latencies: Vec<f64>,
    /// Answers: setpoints and the daemon's LOCKSTEP markers.
    pub answers: u64,
    /// Waits that ended without an answer (each one ends the run).
    pub timeouts: u64,
    engaged: bool,
    /// The newest sample answered.
    newest: Option<u32>,
    /// Moves the daemon says it has written to the SSC-32 (its LOCKSTEP
    /// marker's value): a sample counts as answered once the board has
    /// them too, so that a move takes effect at the same tick every run.
    pub moves_due: u64,
}

impl Lockstep {
    /// A sample went out.
    pub fn sample(&mut self, ms: u32, at: Instant) {
        self.pending.push_back((ms, at));
        if self.pending.len() > PENDING {
            self.pending.pop_front();
        }
    }

    /// An answer to sample `ms` arrived at `now`: its latency is kept,
    /// older samples are dropped.
    pub fn answer(&mut self, ms: u32, now: Instant) {
        self.answers += 1;
        self.engaged = true;
        self.newest = Some(self.newest.map_or(ms, |n| n.max(ms)));
        while let Some(&(sent, at)) = self.pending.front() {
            if sent > ms {
                break;
            }
            if sent == ms {
                self.latencies.push((now - at).as_secs_f64() * 1e3);
            }
            self.pending.pop_front();
        }
    }

    /// Sample `ms` (or a later one) has been answered already.
    pub fn answered(&self, ms: u32) -> bool {
        self.newest.is_some_and(|n| n >= ms)
    }

    /// The daemon has answered once: from now on the plant waits for it.
    pub fn engaged(&self) -> bool {
        self.engaged
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::time::Duration;

    #[test]
    fn an_answer_counts_its_own_sample_and_clears_older_ones() {
        let mut l = Lockstep::default();
        assert!(
            !l.engaged(),
            "no answer yet: the plant is paced by the clock"
        );
        let t0 = Instant::now();
        for ms in 1..=3 {
            l.sample(ms, t0);
        }
        l.answer(2, t0 + Duration::from_millis(1));
        assert!(l.engaged() && l.answered(2) && l.answered(1) && !l.answered(3));
        assert_eq!(l.latencies.len(), 1);
        assert!((l.latencies[0] - 1.0).abs() < 1e-9);
        l.answer(3, t0 + Duration::from_millis(2));
        assert_eq!(l.latencies.len(), 2);
        // An answer to a sample already cleared adds no latency.
        l.answer(1, t0 + Duration::from_millis(3));
        assert_eq!((l.latencies.len(), l.answers), (2, 3));
    }
}
