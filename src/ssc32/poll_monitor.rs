//! Whether the SSC-32 answers, from its replies to `QP` polls.
//!
//! A `QP` reply has no framing: one byte per channel asked, pulse / 10 (0
//! for a channel with no pulse). What tells a reply from line noise is when
//! it comes and what it holds: its bytes arrive within `REPLY_WINDOW` of the
//! poll, and each is a pulse the board can be at. The board moves each
//! channel in straight lines from where it was toward the targets it was
//! given, so its pulse lies between the last pulse it reported and the
//! targets sent since (`Hull`). Random bytes land there rarely (a 2-channel
//! reply of noise about once in 3000 at rest). Bytes outside a window, and
//! replies outside the hull, are line noise: skipped and counted. Only a
//! whole, plausible reply counts as the board answering, so a line that
//! carries garbage (a loose ground, the wrong baud rate) is not taken for a
//! live board. Time is an argument: seconds of any monotonic clock.

/// How long after a poll its reply may take to arrive at least, s (the
/// board answers within a millisecond; the rest is the serial stack).
pub const REPLY_WINDOW: f64 = 0.05;

/// The reply window at `baud`: what may be on the line ahead of the poll (a
/// group move, about 40 B), the poll and its reply, plus 20 ms; at least
/// `REPLY_WINDOW`. At 2400 baud that is 0.25 s.
pub fn reply_window(baud: u32, channels: usize) -> f64 {
    let bytes = 40 + 4 + 4 * channels;
    (bytes as f64 * 10.0 / f64::from(baud.max(300)) + 0.02).max(REPLY_WINDOW)
}

/// The board counts as silent after this long without a good reply, s
/// (three polls at 2 Hz).
pub const SILENT_AFTER: f64 = 1.5;

/// What the line did, since the port opened.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct PollCounts {
    pub polls: u64,
    /// Whole, plausible replies.
    pub replies: u64,
    /// Polls with no reply in their window.
    pub missed: u64,
    /// Replies that were not pulses the board could hold, or came short.
    pub bad_replies: u64,
    /// Bytes that came outside any reply.
    pub stray_bytes: u64,
}

#[derive(Debug, Clone)]
pub struct PollMonitor {
    channels: usize,
    /// s a reply may take.
    window: f64,
    hulls: Vec<Hull>,
    latest: Vec<Option<u16>>,
    /// The open poll: when it went and what has come for it.
    open: Option<(f64, Vec<u8>)>,
    last_reply: Option<f64>,
    counts: PollCounts,
}

/// Slack around the hull, in reply units (10 µs): rounding and offsets.
const SLACK: u16 = 2;

/// Where one channel's pulse can be, µs: between what the board last said
/// and every target sent since. Empty until the board first answers and a
/// target is sent (then anything the board could hold, 500–2500 µs, or 0).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Hull {
    range: Option<(u16, u16)>,
    known: bool,
}

impl Hull {
    /// A target sent to the channel.
    pub fn target(&mut self, pulse_us: u16) {
        self.range = Some(match self.range {
            Some((lo, hi)) => (lo.min(pulse_us), hi.max(pulse_us)),
            None => (pulse_us, pulse_us),
        });
    }

    fn admits(&self, reply: u8) -> bool {
        let r = u16::from(reply);
        match (self.known, self.range) {
            (true, Some((lo, hi))) => r + SLACK >= lo / 10 && r <= hi.div_ceil(10) + SLACK,
            _ => r == 0 || (50..=250).contains(&r),
        }
    }

    /// The board said `reply`; the latest target is where it goes next.
    fn reported(&mut self, reply: u8, latest: Option<u16>) {
        let at = u16::from(reply) * 10;
        self.known = reply != 0;
        self.range = Some((at, at));
        if let Some(p) = latest {
            self.target(p);
        }
    }
}

impl PollMonitor {
    /// Polls that ask for `channels` channels, each reply within `window` s.
    pub fn new(channels: usize, window: f64) -> Self {
        let channels = channels.max(1);
        PollMonitor {
            channels,
            window,
            hulls: vec![Hull::default(); channels],
            latest: vec![None; channels],
            open: None,
            last_reply: None,
            counts: PollCounts::default(),
        }
    }

    /// A target sent to the `i`-th channel polled (the order of the poll's).
    pub fn target(&mut self, i: usize, pulse_us: u16) {
        if let (Some(h), Some(l)) = (self.hulls.get_mut(i), self.latest.get_mut(i)) {
            h.target(pulse_us);
            *l = Some(pulse_us);
        }
    }

    /// A poll went at `t`; a poll still open is closed first.
    pub fn polled(&mut self, t: f64) {
        self.close(t, true);
        self.open = Some((t, Vec::with_capacity(self.channels)));
        self.counts.polls += 1;
    }

    /// Bytes read at `t`.
    pub fn received(&mut self, t: f64, bytes: &[u8]) {
        self.close(t, false);
        for &b in bytes {
            match self.open.as_mut() {
                Some((_, got)) => {
                    got.push(b);
                    if got.len() == self.channels {
                        let reply = std::mem::take(got);
                        self.open = None;
                        let hulls = self.hulls.iter().zip(&reply);
                        if hulls.clone().all(|(h, &b)| h.admits(b)) {
                            self.counts.replies += 1;
                            self.last_reply = Some(t);
                            for (i, &b) in reply.iter().enumerate() {
                                self.hulls[i].reported(b, self.latest[i]);
                            }
                        } else {
                            self.counts.bad_replies += 1;
                        }
                    }
                }
                None => self.counts.stray_bytes += 1,
            }
        }
    }

    /// Closes the open poll if its window has passed at `t` (or always).
    fn close(&mut self, t: f64, always: bool) {
        let Some((sent, got)) = &self.open else {
            return;
        };
        if always || t - sent > self.window {
            if got.is_empty() {
                self.counts.missed += 1;
            } else {
                self.counts.bad_replies += 1;
            }
            self.open = None;
        }
    }

    /// Whether the board answered within `SILENT_AFTER` of `t`.
    pub fn answering(&mut self, t: f64) -> bool {
        self.close(t, false);
        self.last_reply.is_some_and(|r| t - r < SILENT_AFTER)
    }

    pub fn counts(&self) -> PollCounts {
        self.counts
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Polls at 2 Hz for `seconds`, the board answering as `reply` says.
    fn run(m: &mut PollMonitor, from: f64, seconds: f64, reply: impl Fn(u64) -> Vec<u8>) {
        let mut k = 0;
        while (k as f64) * 0.5 < seconds {
            let t = from + k as f64 * 0.5;
            m.polled(t);
            m.received(t + 0.002, &reply(k));
            k += 1;
        }
    }

    #[test]
    fn a_board_that_answers_every_poll_is_answering_with_nothing_counted_against_it() {
        let mut m = PollMonitor::new(2, REPLY_WINDOW);
        assert!(!m.answering(0.0), "nothing heard yet");
        run(&mut m, 0.0, 5.0, |_| vec![150, 200]);
        assert!(m.answering(5.0));
        let c = m.counts();
        assert_eq!(
            (c.polls, c.replies, c.missed, c.bad_replies, c.stray_bytes),
            (10, 10, 0, 0, 0)
        );
    }

    #[test]
    fn garbage_is_counted_and_never_taken_for_an_answer() {
        let mut m = PollMonitor::new(2, REPLY_WINDOW);
        run(&mut m, 0.0, 2.0, |_| vec![150, 200]);
        // A line of noise: bytes between the polls, and replies out of range.
        for k in 0..10 {
            let t = 2.0 + k as f64 * 0.5;
            m.received(t + 0.2, &[0xff, 0x13, 0x99]);
            m.polled(t + 0.25);
            m.received(t + 0.251, &[255, 3]);
        }
        let c = m.counts();
        assert_eq!(c.stray_bytes, 30);
        assert_eq!(c.bad_replies, 10);
        assert!(!m.answering(7.0), "noise is not a board");
        // The board comes back.
        m.polled(7.1);
        m.received(7.101, &[150, 200]);
        assert!(m.answering(7.2));
    }

    #[test]
    fn replies_dropped_now_and_then_are_counted_but_three_in_a_row_are_silence() {
        let mut m = PollMonitor::new(2, REPLY_WINDOW);
        run(&mut m, 0.0, 10.0, |k| {
            if k % 3 == 1 {
                vec![]
            } else {
                vec![150, 200]
            }
        });
        assert!(m.answering(10.0));
        assert_eq!(m.counts().missed, 7, "polls 1, 4, 7, …, 19 of 20");
        let mut m = PollMonitor::new(2, REPLY_WINDOW);
        run(&mut m, 0.0, 1.0, |_| vec![150, 200]);
        run(&mut m, 1.0, 1.5, |_| vec![]);
        assert!(m.answering(2.0), "the last answer (at 0.502 s) 1.498 s ago");
        assert!(!m.answering(2.003));
    }

    #[test]
    fn a_reply_is_where_the_board_can_be_and_noise_that_looks_like_pulses_is_not() {
        let mut m = PollMonitor::new(2, REPLY_WINDOW);
        m.target(0, 1500);
        m.target(1, 2000);
        m.polled(0.0);
        m.received(0.001, &[150, 200]);
        assert_eq!(m.counts().replies, 1);
        // At rest: only its own pulses (±20 µs) are a reply.
        m.polled(0.5);
        m.received(0.501, &[90, 200]);
        m.polled(1.0);
        m.received(1.001, &[151, 199]);
        assert_eq!((m.counts().replies, m.counts().bad_replies), (2, 1));
        // Moving 1500 → 1000 µs: anywhere on the way.
        m.target(0, 1000);
        m.polled(1.5);
        m.received(1.501, &[120, 200]);
        m.polled(2.0);
        m.received(2.001, &[130, 200]);
        assert_eq!(
            m.counts().replies,
            3,
            "it reported 1200 µs: back toward 1300 is not where it goes"
        );
        // Random bytes within 0–250 pass the range check, not the hull.
        let mut noise = 0x2545_f491_u32;
        let mut passed = 0;
        for k in 0..3000 {
            let t = 3.0 + k as f64 * 0.5;
            m.polled(t);
            let mut b = [0u8; 2];
            for x in &mut b {
                noise ^= noise << 13;
                noise ^= noise >> 17;
                noise ^= noise << 5;
                *x = (noise % 251) as u8;
            }
            let before = m.counts().replies;
            m.received(t + 0.001, &b);
            passed += (m.counts().replies - before) as usize;
            // The board's true reply restores what is known.
            m.polled(t + 0.2);
            m.received(t + 0.201, &[100, 200]);
        }
        assert!(
            passed <= 10,
            "{passed} of 3000 noise replies taken for the board"
        );
    }

    #[test]
    fn a_slow_line_gets_a_longer_window() {
        assert_eq!(reply_window(115_200, 2), REPLY_WINDOW);
        let w = reply_window(2400, 2);
        assert!((w - (52.0 * 10.0 / 2400.0 + 0.02)).abs() < 1e-12, "{w}");
        let mut m = PollMonitor::new(2, w);
        m.polled(0.0);
        m.received(0.2, &[150, 200]);
        assert_eq!(m.counts().replies, 1, "0.2 s is in time at 2400 baud");
    }

    #[test]
    fn a_reply_split_across_reads_counts_and_one_that_comes_short_or_late_does_not() {
        let mut m = PollMonitor::new(3, REPLY_WINDOW);
        m.polled(0.0);
        m.received(0.001, &[150]);
        m.received(0.003, &[200, 0]);
        assert_eq!(m.counts().replies, 1);
        m.polled(0.5);
        m.received(0.501, &[150]);
        m.received(0.6, &[200, 100]); // past the window: stray
        let c = m.counts();
        assert_eq!((c.replies, c.bad_replies, c.stray_bytes), (1, 1, 2));
        assert!(m.answering(0.6), "the first reply is 0.6 s old");
    }
}
