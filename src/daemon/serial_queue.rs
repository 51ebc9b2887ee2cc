//! The frames waiting for a serial MAVLink line. On a line shared with a
//! ground station (the FCU's telemetry port at 921600 baud) a parameter
//! download or a flooding peer would otherwise queue ahead of the
//! setpoints, and a setpoint 0.3 s late is worse than none. So:
//! - the setpoint waits in a slot of one: a newer one replaces it (counted
//!   as stale);
//! - the companion's other frames (its commands: a failsafe's AUTO.LAND,
//!   the hold asked on SIGTERM) wait in a FIFO that refuses only when full;
//! - forwarded frames wait in a FIFO of their own, refused when full, and
//!   get at least one write in `FORWARDED_EVERY` while waiting, so that an
//!   operator's command through the companion is never starved by the
//!   companion's own traffic.
//!
//! The writer keeps to the line's rate (`Pacer`).

use std::collections::VecDeque;
use std::sync::{Condvar, Mutex};
use std::time::{Duration, Instant};

/// The companion's own non-setpoint frames waiting at most.
pub const OWN_DEPTH: usize = 64;
/// Forwarded frames waiting at most (about 0.15 s at 921600 baud).
pub const FORWARDED_DEPTH: usize = 256;
/// A waiting forwarded frame goes at least once in this many writes.
pub const FORWARDED_EVERY: u32 = 4;

/// What a frame is to the queue.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Class {
    /// The companion's setpoint: only the newest matters.
    Setpoint,
    /// The companion's other frames.
    Own,
    /// A ground station's, on its way to the FCU.
    Forwarded,
}

#[derive(Debug, Default)]
struct Queues {
    setpoint: Option<Vec<u8>>,
    own: VecDeque<Vec<u8>>,
    forwarded: VecDeque<Vec<u8>>,
    /// Writes since a forwarded frame went.
    since_forwarded: u32,
    /// Setpoints replaced before they went.
    stale: u64,
    /// The writer is gone (the line failed).
    closed: bool,
}

impl Queues {
    fn is_empty(&self) -> bool {
        self.setpoint.is_none() && self.own.is_empty() && self.forwarded.is_empty()
    }

    fn next(&mut self) -> Option<Vec<u8>> {
        let forwarded_due = self.since_forwarded + 1 >= FORWARDED_EVERY;
        let b = if forwarded_due && !self.forwarded.is_empty() {
            self.forwarded.pop_front()
        } else {
            self.setpoint
                .take()
                .or_else(|| self.own.pop_front())
                .or_else(|| self.forwarded.pop_front())
        };
        if b.is_some() {
            // Counted from the last forwarded write (or a write with none waiting).
            if forwarded_due || self.forwarded.is_empty() {
                self.since_forwarded = 0;
            } else {
                self.since_forwarded += 1;
            }
        }
        b
    }
}

#[derive(Debug, Default)]
pub struct SerialQueue {
    q: Mutex<Queues>,
    ready: Condvar,
}

impl SerialQueue {
    /// Queue a frame; false if it was refused (its FIFO full, or the line
    /// closed).
    pub fn push(&self, bytes: Vec<u8>, class: Class) -> bool {
        let mut q = self.q.lock().unwrap();
        if q.closed {
            return false;
        }
        match class {
            Class::Setpoint => {
                if q.setpoint.replace(bytes).is_some() {
                    q.stale += 1;
                }
            }
            Class::Own if q.own.len() < OWN_DEPTH => q.own.push_back(bytes),
            Class::Forwarded if q.forwarded.len() < FORWARDED_DEPTH => q.forwarded.push_back(bytes),
            Class::Own | Class::Forwarded => return false,
        }
        drop(q);
        self.ready.notify_one();
        true
    }

    /// The next frame to write; waits up to `wait`. None on a timeout.
    pub fn pop(&self, wait: Duration) -> Option<Vec<u8>> {
        let q = self.q.lock().unwrap();
        let (mut q, _) = self
            .ready
            .wait_timeout_while(q, wait, |q| q.is_empty() && !q.closed)
            .unwrap();
        q.next()
    }

    /// The writer is gone: every later frame is refused (and counted).
    pub fn close(&self) {
        self.q.lock().unwrap().closed = true;
    }

    /// Setpoints a newer one replaced before the line took them.
    pub fn stale(&self) -> u64 {
        self.q.lock().unwrap().stale
    }
}

/// The line's own rate: frames leave the queue no faster than the line
/// carries them (`baud / 10` bytes/s, 8N1), so that the kernel's buffer
/// (a UART's 4 KiB, a pty's 64 KiB) never holds a backlog the queue's
/// order cannot reach.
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

    fn drain(q: &SerialQueue) -> Vec<Vec<u8>> {
        std::iter::from_fn(|| q.pop(Duration::ZERO)).collect()
    }

    #[test]
    fn the_setpoint_and_own_frames_go_ahead_of_a_forwarded_backlog_which_still_moves() {
        let q = SerialQueue::default();
        for i in 0..FORWARDED_DEPTH {
            assert!(q.push(vec![0, i as u8], Class::Forwarded));
        }
        assert!(
            !q.push(vec![0, 255], Class::Forwarded),
            "the forwarded queue is full: refused"
        );
        assert!(q.push(vec![2, 0], Class::Setpoint));
        assert!(q.push(vec![1, 0], Class::Own));
        assert!(q.push(vec![1, 1], Class::Own));
        let out = drain(&q);
        assert_eq!(out[..3], [vec![2, 0], vec![1, 0], vec![1, 1]]);
        assert_eq!(out[3], vec![0, 0], "then the backlog, in order");
        assert_eq!(out.len(), 3 + FORWARDED_DEPTH);
    }

    #[test]
    fn a_setpoint_stream_faster_than_the_line_leaves_forwarded_frames_their_share() {
        let q = SerialQueue::default();
        for i in 0..10 {
            q.push(vec![0, i], Class::Forwarded);
        }
        // A setpoint is always waiting: forwarded frames still get 1 in 4.
        let mut forwarded = 0;
        for k in 0..40u8 {
            q.push(vec![2, k], Class::Setpoint);
            if q.pop(Duration::ZERO).unwrap()[0] == 0 {
                forwarded += 1;
            }
        }
        assert_eq!(forwarded, 10);
        // Each forwarded write left its setpoint to be replaced (the last one waits).
        assert_eq!(q.stale(), 9);
    }

    #[test]
    fn only_the_newest_setpoint_waits_and_the_companions_commands_are_never_displaced() {
        let q = SerialQueue::default();
        q.push(vec![1, 7], Class::Own);
        for i in 0..5 {
            q.push(vec![2, i], Class::Setpoint);
        }
        assert_eq!(q.stale(), 4);
        assert_eq!(drain(&q), vec![vec![2, 4], vec![1, 7]]);
        for i in 0..OWN_DEPTH {
            assert!(q.push(vec![1, i as u8], Class::Own));
        }
        assert!(
            !q.push(vec![1, 255], Class::Own),
            "full: refused, not pushing one out"
        );
        assert_eq!(drain(&q)[0], vec![1, 0]);
    }

    #[test]
    fn the_writer_waits_for_a_frame_and_a_closed_line_refuses_everything() {
        let q = Arc::new(SerialQueue::default());
        assert_eq!(q.pop(Duration::from_millis(5)), None, "a timeout");
        let w = {
            let q = q.clone();
            std::thread::spawn(move || q.pop(Duration::from_secs(5)))
        };
        q.push(vec![7], Class::Forwarded);
        assert_eq!(w.join().unwrap(), Some(vec![7]));
        q.close();
        assert!(!q.push(vec![8], Class::Setpoint) && !q.push(vec![8], Class::Own));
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
}
