//! The frames waiting for a serial MAVLink line, in two queues: the
//! companion's own (setpoints, its commands) go first, forwarded ground
//! station traffic after. On a line shared with a ground station (the FCU's
//! telemetry port at 921600 baud) a parameter download or a flooding peer
//! would otherwise queue ahead of the setpoints, and a setpoint 0.3 s late
//! is worse than none. Each queue is bounded: the own queue drops its
//! oldest (a newer setpoint replaces a stale one), the forwarded queue
//! refuses the newest (counted by the router as a drop).

use std::collections::VecDeque;
use std::sync::{Condvar, Mutex};
use std::time::{Duration, Instant};

/// Own frames waiting at most: 64 frames, ~60 ms of 1 kHz setpoints.
pub const OWN_DEPTH: usize = 64;
/// Forwarded frames waiting at most (about 0.15 s at 921600 baud).
pub const FORWARDED_DEPTH: usize = 256;

#[derive(Debug, Default)]
struct Queues {
    own: VecDeque<Vec<u8>>,
    forwarded: VecDeque<Vec<u8>>,
    /// Own frames pushed out by newer ones.
    own_dropped: u64,
}

#[derive(Debug, Default)]
pub struct SerialQueue {
    q: Mutex<Queues>,
    ready: Condvar,
}

impl SerialQueue {
    /// Queue a frame; false if it was refused (the forwarded queue full).
    pub fn push(&self, bytes: Vec<u8>, own: bool) -> bool {
        let mut q = self.q.lock().unwrap();
        if own {
            if q.own.len() >= OWN_DEPTH {
                q.own.pop_front();
                q.own_dropped += 1;
            }
            q.own.push_back(bytes);
        } else if q.forwarded.len() >= FORWARDED_DEPTH {
            return false;
        } else {
            q.forwarded.push_back(bytes);
        }
        drop(q);
        self.ready.notify_one();
        true
    }

    /// The next frame to write, own frames first; waits up to `wait`.
    /// None on a timeout.
    pub fn pop(&self, wait: Duration) -> Option<Vec<u8>> {
        let q = self.q.lock().unwrap();
        let (mut q, _) = self
            .ready
            .wait_timeout_while(q, wait, |q| q.own.is_empty() && q.forwarded.is_empty())
            .unwrap();
        q.own.pop_front().or_else(|| q.forwarded.pop_front())
    }

    pub fn own_dropped(&self) -> u64 {
        self.q.lock().unwrap().own_dropped
    }
}

/// The line's own rate: frames leave the queue no faster than the line
/// carries them (`baud / 10` bytes/s, 8N1), so that the kernel's buffer
/// (a UART's 4 KiB, a pty's 64 KiB) never holds a backlog the queue's
/// priority cannot reorder.
#[derive(Debug, Clone)]
pub struct Pacer {
    bytes_per_s: f64,
    /// Bytes the line could take now.
    budget: f64,
    at: Instant,
}

/// What the line may take at once, bytes (a UART's FIFO and a little).
pub const PACER_BURST: f64 = 512.0;

impl Pacer {
    pub fn new(baud: u32, now: Instant) -> Self {
        Pacer {
            bytes_per_s: f64::from(baud.max(300)) / 10.0,
            budget: PACER_BURST,
            at: now,
        }
    }

    /// How long from `now` until the line has carried what was sent: the
    /// writer waits that long before it takes the next frame, so that the
    /// frame it takes is the most urgent one then.
    pub fn free_in(&mut self, now: Instant) -> Duration {
        let elapsed = now.saturating_duration_since(self.at).as_secs_f64();
        self.budget = (self.budget + self.bytes_per_s * elapsed).min(PACER_BURST);
        self.at = now;
        if self.budget >= 0.0 {
            Duration::ZERO
        } else {
            Duration::from_secs_f64(-self.budget / self.bytes_per_s)
        }
    }

    /// `len` bytes went to the line.
    pub fn sent(&mut self, len: usize) {
        self.budget -= len as f64;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::Arc;

    #[test]
    fn own_frames_go_ahead_of_any_backlog_of_forwarded_ones() {
        let q = SerialQueue::default();
        for i in 0..FORWARDED_DEPTH {
            assert!(q.push(vec![0, i as u8], false));
        }
        assert!(
            !q.push(vec![0, 255], false),
            "the forwarded queue is full: refused"
        );
        assert!(q.push(vec![1, 0], true), "an own frame is never refused");
        assert_eq!(q.pop(Duration::ZERO), Some(vec![1, 0]));
        assert_eq!(
            q.pop(Duration::ZERO),
            Some(vec![0, 0]),
            "then the backlog, in order"
        );
    }

    #[test]
    fn frames_leave_at_the_lines_rate_after_a_burst() {
        let t0 = Instant::now();
        let mut p = Pacer::new(921_600, t0);
        // 92 160 bytes/s: the first 512 at once, then 100-byte frames 1.085 ms apart.
        let mut t = t0;
        for _ in 0..8 {
            assert_eq!(p.free_in(t), Duration::ZERO);
            p.sent(64);
        }
        p.sent(100);
        let w = p.free_in(t);
        assert!((w.as_secs_f64() - 100.0 / 92_160.0).abs() < 1e-9, "{w:?}");
        // A second of frames, sleeping as told: a second's bytes.
        let mut bytes = 0usize;
        while t < t0 + Duration::from_secs(1) {
            t += p.free_in(t);
            p.sent(100);
            bytes += 100;
        }
        assert!((92_000..=92_800).contains(&bytes), "{bytes}");
        // Idle, it never saves up more than the burst.
        let later = t + Duration::from_secs(10);
        assert_eq!(p.free_in(later), Duration::ZERO);
        p.sent(513);
        assert!(p.free_in(later) > Duration::ZERO);
    }

    #[test]
    fn a_full_own_queue_keeps_the_newest_frames() {
        let q = SerialQueue::default();
        for i in 0..OWN_DEPTH + 10 {
            q.push(vec![i as u8], true);
        }
        assert_eq!(q.own_dropped(), 10);
        assert_eq!(q.pop(Duration::ZERO), Some(vec![10]));
    }

    #[test]
    fn the_writer_waits_for_a_frame() {
        let q = Arc::new(SerialQueue::default());
        assert_eq!(q.pop(Duration::from_millis(5)), None, "a timeout");
        let w = {
            let q = q.clone();
            std::thread::spawn(move || q.pop(Duration::from_secs(5)))
        };
        q.push(vec![7], false);
        assert_eq!(w.join().unwrap(), Some(vec![7]));
    }
}
