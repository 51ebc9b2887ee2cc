//! Lockstep bookkeeping: which HIGHRES_IMU samples are waiting for their
//! setpoint, the latency from a sample to its answer, and whether a
//! setpoint stream is running at all.

use std::collections::VecDeque;
use std::time::Instant;

/// Samples older than this many are forgotten.
const PENDING: usize = 64;

#[derive(Debug, Default)]
pub struct Lockstep {
    /// (time_boot_ms, when sent) of samples not yet answered.
    pending: VecDeque<(u32, Instant)>,
    /// Sample-to-setpoint times, ms.
    pub latencies: Vec<f64>,
    pub setpoints: u64,
    /// Waits that ended without an answer.
    pub timeouts: u64,
    stopped: bool,
}

impl Lockstep {
    /// A sample went out.
    pub fn sample(&mut self, ms: u32, at: Instant) {
        self.pending.push_back((ms, at));
        if self.pending.len() > PENDING {
            self.pending.pop_front();
        }
    }

    /// A setpoint answering sample `ms` arrived at `now`: its latency is
    /// kept, older samples are dropped. Returns true (a stream runs).
    pub fn setpoint(&mut self, ms: u32, now: Instant) -> bool {
        self.setpoints += 1;
        self.stopped = false;
        while let Some(&(sent, at)) = self.pending.front() {
            if sent > ms {
                break;
            }
            if sent == ms {
                self.latencies.push((now - at).as_secs_f64() * 1e3);
            }
            self.pending.pop_front();
        }
        true
    }

    /// A wait ended without its answer. With no setpoint at all during it
    /// (landing, a dead daemon) the stream has stopped: no more waiting
    /// until a setpoint arrives again.
    pub fn timed_out(&mut self, heard_any: bool) {
        self.timeouts += 1;
        self.stopped = !heard_any;
    }

    pub fn stream_live(&self) -> bool {
        !self.stopped
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::time::Duration;

    #[test]
    fn an_answer_counts_its_own_sample_and_clears_older_ones() {
        let mut l = Lockstep::default();
        let t0 = Instant::now();
        for ms in 1..=3 {
            l.sample(ms, t0);
        }
        l.setpoint(2, t0 + Duration::from_millis(1));
        assert_eq!(l.latencies.len(), 1);
        assert!((l.latencies[0] - 1.0).abs() < 1e-9);
        l.setpoint(3, t0 + Duration::from_millis(2));
        assert_eq!(l.latencies.len(), 2);
        l.timed_out(true);
        assert!(l.stream_live(), "setpoints came during the wait");
        l.timed_out(false);
        assert!(!l.stream_live());
        l.setpoint(9, t0);
        assert!(l.stream_live() && l.setpoints == 3 && l.timeouts == 2);
    }
}
