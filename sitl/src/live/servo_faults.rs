//! Faults on the SSC-32's serial line, scripted in time (`[[faults.servo]]`
//! in the SITL config, at simulated time): the line silent either way, line
//! noise from the board's side, replies lost, and the line hung up (the pty
//! closed, then linked again). Seeded, so a run repeats.

use crate::sim::noise::Rng;
use serde::Deserialize;

#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum ServoFault {
    /// Nothing either way; the board keeps its last pulses.
    Silent { at: f64, duration: f64 },
    /// The pty closed (the daemon's side reads EIO), a new one linked at the
    /// same path after `duration`, as a USB adapter unplugged and back.
    Hangup { at: f64, duration: f64 },
    /// Random bytes toward the daemon, `bytes_per_s` on average.
    Garbage {
        at: f64,
        duration: f64,
        bytes_per_s: f64,
    },
    /// Each of the board's replies lost with `probability`.
    DropReplies {
        at: f64,
        duration: f64,
        probability: f64,
    },
}

impl ServoFault {
    fn window(&self) -> (f64, f64) {
        match *self {
            ServoFault::Silent { at, duration }
            | ServoFault::Hangup { at, duration }
            | ServoFault::Garbage { at, duration, .. }
            | ServoFault::DropReplies { at, duration, .. } => (at, duration),
        }
    }

    fn on(&self, t: f64) -> bool {
        let (at, duration) = self.window();
        t >= at && t < at + duration
    }

    /// Why this fault cannot be used, naming the entry and key.
    pub fn check(&self, i: usize) -> Result<(), String> {
        let (at, duration) = self.window();
        let key = |k: &str| format!("faults.servo[{i}].{k}");
        if !(at.is_finite() && at >= 0.0) {
            return Err(format!("{} = {at}: a time in s, ≥ 0", key("at")));
        }
        if !(duration.is_finite() && duration > 0.0) {
            return Err(format!("{} = {duration}: s, > 0", key("duration")));
        }
        match *self {
            ServoFault::Garbage { bytes_per_s, .. } if !(0.0..=11_520.0).contains(&bytes_per_s) => {
                Err(format!(
                    "{} = {bytes_per_s}: in [0, 11520] (115200 baud)",
                    key("bytes_per_s")
                ))
            }
            ServoFault::DropReplies { probability, .. } if !(0.0..=1.0).contains(&probability) => {
                Err(format!(
                    "{} = {probability}: a probability in [0, 1]",
                    key("probability")
                ))
            }
            _ => Ok(()),
        }
    }
}

/// What the faults did.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
pub struct ServoFaultCounts {
    pub garbage_bytes: u64,
    pub replies_dropped: u64,
}

#[derive(Debug, Clone)]
pub struct ServoLineFaults {
    faults: Vec<ServoFault>,
    rng: Rng,
    /// Garbage owed but not yet a whole byte.
    owed: f64,
    pub counts: ServoFaultCounts,
}

impl ServoLineFaults {
    pub fn new(faults: Vec<ServoFault>, seed: u64) -> Self {
        ServoLineFaults {
            faults,
            rng: Rng::new(seed ^ 0x5e27_0fa1),
            owed: 0.0,
            counts: ServoFaultCounts::default(),
        }
    }

    /// The faults holding at `t`.
    fn on_at(&self, t: f64) -> impl Iterator<Item = ServoFault> + '_ {
        self.faults.iter().copied().filter(move |f| f.on(t))
    }

    pub fn silent(&self, t: f64) -> bool {
        self.on_at(t)
            .any(|f| matches!(f, ServoFault::Silent { .. }))
    }

    pub fn hung_up(&self, t: f64) -> bool {
        self.on_at(t)
            .any(|f| matches!(f, ServoFault::Hangup { .. }))
    }

    /// The board's reply at `t`, or nothing if it is lost.
    pub fn reply(&mut self, t: f64, reply: Vec<u8>) -> Vec<u8> {
        let p = self
            .on_at(t)
            .filter_map(|f| match f {
                ServoFault::DropReplies { probability, .. } => Some(probability),
                _ => None,
            })
            .fold(0.0, f64::max);
        if !reply.is_empty() && p > 0.0 && self.rng.uniform() < p {
            self.counts.replies_dropped += 1;
            return Vec::new();
        }
        reply
    }

    /// The line noise of a tick of `dt` ending at `t`.
    pub fn noise(&mut self, t: f64, dt: f64) -> Vec<u8> {
        let rate: f64 = self
            .on_at(t)
            .filter_map(|f| match f {
                ServoFault::Garbage { bytes_per_s, .. } => Some(bytes_per_s),
                _ => None,
            })
            .sum();
        if rate <= 0.0 {
            self.owed = 0.0;
            return Vec::new();
        }
        // Bytes at random instants: a whole byte with probability rate·dt.
        self.owed += rate * dt * 2.0 * self.rng.uniform();
        let n = self.owed.floor();
        self.owed -= n;
        let out: Vec<u8> = (0..n as usize).map(|_| self.rng.next_u64() as u8).collect();
        self.counts.garbage_bytes += out.len() as u64;
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn faults() -> ServoLineFaults {
        ServoLineFaults::new(
            vec![
                ServoFault::Silent {
                    at: 1.0,
                    duration: 1.0,
                },
                ServoFault::Garbage {
                    at: 3.0,
                    duration: 2.0,
                    bytes_per_s: 100.0,
                },
                ServoFault::DropReplies {
                    at: 6.0,
                    duration: 10.0,
                    probability: 0.3,
                },
            ],
            7,
        )
    }

    #[test]
    fn each_fault_holds_for_its_window_only() {
        let mut f = faults();
        assert!(!f.silent(0.99) && f.silent(1.0) && f.silent(1.99) && !f.silent(2.0));
        let dt = 0.001;
        let mut garbage = [0usize; 7];
        for k in 0..7000 {
            let t = k as f64 * dt;
            garbage[(t as usize).min(6)] += f.noise(t, dt).len();
        }
        assert_eq!(garbage[..3], [0, 0, 0]);
        assert!(
            (150..=250).contains(&(garbage[3] + garbage[4])),
            "{garbage:?}"
        );
        assert_eq!(garbage[5..], [0, 0]);
        assert_eq!(f.reply(5.9, vec![150]), vec![150], "before the drops");
        let kept = (0..1000)
            .filter(|_| !f.reply(6.5, vec![150]).is_empty())
            .count();
        assert!((620..=780).contains(&kept), "{kept} of 1000 kept at p 0.3");
        assert_eq!(f.counts.replies_dropped as usize, 1000 - kept);
    }

    #[test]
    fn a_hangup_holds_for_its_window() {
        let f = ServoLineFaults::new(
            vec![ServoFault::Hangup {
                at: 2.0,
                duration: 0.5,
            }],
            1,
        );
        assert!(!f.hung_up(1.99) && f.hung_up(2.0) && f.hung_up(2.49) && !f.hung_up(2.5));
        assert!(!f.silent(2.2), "hung up is not silent: the line is gone");
    }

    #[test]
    fn the_same_seed_gives_the_same_noise() {
        let run = || {
            let mut f = faults();
            (0..2000)
                .flat_map(|k| f.noise(3.0 + k as f64 * 1e-3, 1e-3))
                .collect::<Vec<u8>>()
        };
        assert_eq!(run(), run());
        assert!(!run().is_empty());
    }

    #[test]
    fn bad_entries_are_refused_by_name() {
        let bad = ServoFault::DropReplies {
            at: 1.0,
            duration: 1.0,
            probability: 1.5,
        };
        assert_eq!(
            bad.check(2).unwrap_err(),
            "faults.servo[2].probability = 1.5: a probability in [0, 1]"
        );
        let bad = ServoFault::Silent {
            at: f64::NAN,
            duration: 1.0,
        };
        assert!(bad
            .check(0)
            .unwrap_err()
            .starts_with("faults.servo[0].at = NaN"));
        let bad = ServoFault::Garbage {
            at: 0.0,
            duration: 0.0,
            bytes_per_s: 1.0,
        };
        assert!(bad
            .check(1)
            .unwrap_err()
            .starts_with("faults.servo[1].duration"));
    }
}
