//! Faults on the emulated FCU's MAVLink link, both ways: datagrams lost,
//! delayed (latency plus uniform jitter, which also reorders them),
//! duplicated and corrupted (one byte flipped), from a seeded generator so
//! a run repeats. `[faults.link]` in the SITL config or `--link-*` options.
//! Time is an argument (s of wall clock since the run began).

use crate::sim::noise::Rng;
use serde::Deserialize;

#[derive(Debug, Clone, Default, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LinkFaults {
    /// Probability a datagram is lost.
    #[serde(default)]
    pub loss: f64,
    /// Added delay, ms, and a uniform extra of up to `jitter_ms`.
    #[serde(default)]
    pub latency_ms: f64,
    #[serde(default)]
    pub jitter_ms: f64,
    /// Probability a datagram arrives twice.
    #[serde(default)]
    pub duplicate: f64,
    /// Probability one of its bytes is flipped.
    #[serde(default)]
    pub corrupt: f64,
    #[serde(default)]
    pub seed: u64,
    /// The window the faults hold for, s of the run's wall clock (the
    /// whole run by default).
    #[serde(default)]
    pub from: f64,
    #[serde(default)]
    pub until: Option<f64>,
}

impl LinkFaults {
    pub fn active(&self) -> bool {
        self.loss > 0.0
            || self.latency_ms > 0.0
            || self.jitter_ms > 0.0
            || self.duplicate > 0.0
            || self.corrupt > 0.0
    }

    /// Why these values cannot be used, naming the key.
    pub fn check(&self) -> Result<(), String> {
        for (k, p) in [
            ("loss", self.loss),
            ("duplicate", self.duplicate),
            ("corrupt", self.corrupt),
        ] {
            if !(0.0..=1.0).contains(&p) {
                return Err(format!("faults.link.{k} = {p}: a probability in [0, 1]"));
            }
        }
        for (k, ms) in [
            ("latency_ms", self.latency_ms),
            ("jitter_ms", self.jitter_ms),
        ] {
            if !(0.0..=10_000.0).contains(&ms) {
                return Err(format!("faults.link.{k} = {ms}: must lie in [0, 10000] ms"));
            }
        }
        if !(self.from.is_finite() && self.from >= 0.0) {
            return Err(format!("faults.link.from = {}: s, ≥ 0", self.from));
        }
        if let Some(u) = self.until.filter(|u| !(u.is_finite() && *u > self.from)) {
            return Err(format!(
                "faults.link.until = {u}: s, after from ({})",
                self.from
            ));
        }
        Ok(())
    }

    fn on(&self, now: f64) -> bool {
        now >= self.from && self.until.is_none_or(|u| now < u)
    }
}

#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
pub struct FaultCounts {
    pub offered: u64,
    pub lost: u64,
    pub duplicated: u64,
    pub corrupted: u64,
}

/// One direction of the link.
#[derive(Debug, Clone)]
pub struct FaultyPipe<T> {
    faults: LinkFaults,
    rng: Rng,
    /// (due, order, item): delivered in due order, ties in offer order.
    queue: Vec<(f64, u64, T)>,
    order: u64,
    pub counts: FaultCounts,
}

impl<T: Clone> FaultyPipe<T> {
    pub fn new(faults: LinkFaults, salt: u64) -> Self {
        let rng = Rng::new(faults.seed ^ salt);
        FaultyPipe {
            faults,
            rng,
            queue: Vec::new(),
            order: 0,
            counts: FaultCounts::default(),
        }
    }

    /// A datagram (`bytes` of `item`) offered at `now`.
    pub fn offer(&mut self, mut item: T, bytes: impl Fn(&mut T) -> &mut Vec<u8>, now: f64) {
        self.counts.offered += 1;
        if !self.faults.on(now) {
            self.order += 1;
            self.queue.push((now, self.order, item));
            return;
        }
        if self.rng.uniform() < self.faults.loss {
            self.counts.lost += 1;
            return;
        }
        let b = bytes(&mut item);
        if !b.is_empty() && self.rng.uniform() < self.faults.corrupt {
            let i = (self.rng.next_u64() % b.len() as u64) as usize;
            b[i] ^= 1 << (self.rng.next_u64() % 8);
            self.counts.corrupted += 1;
        }
        let copies = if self.rng.uniform() < self.faults.duplicate {
            self.counts.duplicated += 1;
            2
        } else {
            1
        };
        for _ in 0..copies {
            let delay =
                (self.faults.latency_ms + self.rng.uniform() * self.faults.jitter_ms) * 1e-3;
            self.order += 1;
            self.queue.push((now + delay, self.order, item.clone()));
        }
    }

    /// The datagrams due at `now`, in due order.
    pub fn due(&mut self, now: f64) -> Vec<T> {
        if self.queue.is_empty() {
            return Vec::new();
        }
        self.queue
            .sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
        let n = self.queue.partition_point(|(t, _, _)| *t <= now);
        self.queue.drain(..n).map(|(_, _, x)| x).collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn pipe(f: LinkFaults) -> FaultyPipe<Vec<u8>> {
        FaultyPipe::new(f, 7)
    }

    #[test]
    fn a_clean_pipe_passes_everything_at_once_and_in_order() {
        let mut p = pipe(LinkFaults::default());
        for i in 0..10u8 {
            p.offer(vec![i], |b| b, 0.0);
        }
        assert_eq!(p.due(0.0), (0..10u8).map(|i| vec![i]).collect::<Vec<_>>());
    }

    #[test]
    fn faults_come_at_their_rates_and_repeat_with_the_seed() {
        let f = LinkFaults {
            loss: 0.1,
            latency_ms: 20.0,
            jitter_ms: 10.0,
            duplicate: 0.05,
            corrupt: 0.05,
            seed: 3,
            ..Default::default()
        };
        assert!(f.active() && f.check().is_ok());
        let run = || {
            let mut p = pipe(f.clone());
            for i in 0..10_000u32 {
                p.offer(i.to_le_bytes().to_vec(), |b| b, f64::from(i) * 1e-3);
            }
            // Nothing is due before its latency.
            assert!(p.due(0.0199).is_empty());
            let out = p.due(1e9);
            (p.counts, out)
        };
        let (c, out) = run();
        assert_eq!(run(), (c, out.clone()), "the same seed, the same run");
        let rate = |n: u64| n as f64 / 10_000.0;
        assert!((rate(c.lost) - 0.1).abs() < 0.015, "{c:?}");
        assert!((rate(c.duplicated) - 0.045).abs() < 0.01, "{c:?}");
        assert!((rate(c.corrupted) - 0.045).abs() < 0.01, "{c:?}");
        assert_eq!(out.len() as u64, c.offered - c.lost + c.duplicated);
        // 10 ms of jitter over 1 ms spacing reorders some.
        let ids: Vec<u32> = out
            .iter()
            .map(|b| u32::from_le_bytes(b[..4].try_into().unwrap()))
            .collect();
        assert!(ids.windows(2).any(|w| w[1] < w[0]));
        let bad = LinkFaults {
            loss: 1.5,
            ..Default::default()
        };
        assert!(bad.check().unwrap_err().contains("faults.link.loss"));
        let bad = LinkFaults {
            from: 5.0,
            until: Some(5.0),
            ..Default::default()
        };
        assert!(bad.check().unwrap_err().contains("faults.link.until = 5"));
    }

    #[test]
    fn scripted_faults_hold_only_inside_their_window() {
        let f = LinkFaults {
            loss: 1.0,
            from: 1.0,
            until: Some(2.0),
            ..Default::default()
        };
        let mut p = pipe(f);
        for i in 0..300u32 {
            p.offer(i.to_le_bytes().to_vec(), |b| b, f64::from(i) * 0.01);
        }
        let got: Vec<u32> = p
            .due(3.0)
            .iter()
            .map(|b| u32::from_le_bytes(b[..4].try_into().unwrap()))
            .collect();
        let want: Vec<u32> = (0..100).chain(200..300).collect();
        assert_eq!(got, want);
        assert_eq!(p.counts.lost, 100);
    }
}
