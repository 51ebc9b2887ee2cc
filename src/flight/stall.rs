//! The companion's own stalls (SIGSTOP, a swapped-out page, a starved
//! core) told apart from the FCU's silence. The control task observes the
//! links every tick; a gap between two observations far longer than any
//! tick is our stall, not the FCU's, and the part of the FCU's silence that
//! fell inside it is not held against the FCU: messages could not be read
//! then. Silence before the stall, or after it, counts. Time is an
//! argument (s, the daemon's monotonic clock).

/// A gap between observations this long is our own stall (a tick is 1–4 ms).
pub const OWN_STALL: f64 = 0.2;

#[derive(Debug, Clone, Default)]
pub struct StallWatch {
    last: Option<f64>,
    /// The last stall: (start, end).
    stall: Option<(f64, f64)>,
    report: Option<f64>,
}

impl StallWatch {
    /// One observation at `now`.
    pub fn observe(&mut self, now: f64) {
        if let Some(prev) = self.last {
            let gap = now - prev;
            if gap > OWN_STALL {
                self.stall = Some((prev, now));
                self.report = Some(gap);
            }
        }
        self.last = Some(now);
    }

    /// How long the FCU has been silent for the link check: its message's
    /// `age` less the part of it our last stall covered. A message never
    /// heard stays never heard.
    pub fn silence(&self, age: f64, now: f64) -> f64 {
        match self.stall {
            Some((a, b)) if age.is_finite() => {
                let overlap = (b.min(now) - a.max(now - age)).max(0.0);
                age - overlap
            }
            _ => age,
        }
    }

    /// The last stall's length, once.
    pub fn take_report(&mut self) -> Option<f64> {
        self.report.take()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_gap_in_our_own_ticks_is_not_the_fcus_silence() {
        let mut w = StallWatch::default();
        for i in 0..100 {
            w.observe(f64::from(i) * 0.004);
        }
        assert_eq!(w.take_report(), None);
        // Heard at 0.396, then we stop for 1 s.
        assert!((w.silence(0.004, 0.4) - 0.004).abs() < 1e-12);
        w.observe(1.4);
        let gap = w.take_report().unwrap();
        assert!((gap - 1.004).abs() < 1e-9, "{gap}");
        assert_eq!(w.take_report(), None, "reported once");
        // Right after the resume the FCU has been silent 0 s for us (it was
        // heard at the stall's start), not 1 s.
        assert!(w.silence(1.004, 1.4).abs() < 1e-9);
        // Silent long before the stall began: that part still counts.
        assert!((w.silence(1.9, 1.4) - 0.896).abs() < 1e-9);
        // Still nothing 0.6 s later, ticking all along: that silence is the FCU's.
        for i in 1..=150 {
            w.observe(1.4 + f64::from(i) * 0.004);
        }
        assert_eq!(w.take_report(), None);
        assert!((w.silence(1.604, 2.0) - 0.6).abs() < 1e-9);
        // Fresh messages count as they are.
        assert_eq!(w.silence(0.002, 2.0), 0.002);
        // Never heard stays never heard.
        assert_eq!(w.silence(f64::INFINITY, 2.0), f64::INFINITY);
    }
}
