//! At most one item per key per period: the ground stations' share of the
//! FCU's control-rate streams, and the FCU .tlog's per-message decimation.
//! Time is an argument (s).

use std::collections::HashMap;
use std::hash::Hash;

#[derive(Debug, Clone)]
pub struct RateGate<K> {
    /// None: everything passes.
    period: Option<f64>,
    last: HashMap<K, f64>,
}

impl<K: Hash + Eq> RateGate<K> {
    /// `max_hz` ≤ 0: no limit.
    pub fn new(max_hz: f64) -> Self {
        RateGate {
            period: (max_hz > 0.0).then(|| 1.0 / max_hz),
            last: HashMap::new(),
        }
    }

    /// Whether an item of `key` at `now` passes (and is counted as passed).
    pub fn pass(&mut self, key: K, now: f64) -> bool {
        let Some(p) = self.period else {
            return true;
        };
        // (1 µs of slack: Unix times in seconds carry ~0.2 µs of rounding.)
        match self.last.get(&key) {
            Some(&t) if now - t < p - 1e-6 => false,
            _ => {
                self.last.insert(key, now);
                true
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn one_item_per_key_per_period_and_no_limit_at_zero() {
        let mut g = RateGate::new(10.0);
        // 1 kHz of one id for one second: 10 pass; another id has its own share.
        let passed = (0..1000)
            .filter(|i| g.pass(30u32, f64::from(*i) * 1e-3))
            .count();
        assert_eq!(passed, 10);
        assert!(g.pass(31, 0.5));
        let mut all = RateGate::new(0.0);
        assert!((0..100).all(|_| all.pass(30u32, 0.0)));
    }
}
