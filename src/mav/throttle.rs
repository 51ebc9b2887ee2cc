//! One log line (or STATUSTEXT) per reason per period, however many events:
//! a flood of refused frames must not become a flood of logs and of
//! messages to every ground station. The count of what was held back goes
//! with the next line. Time is an argument (s).

use std::collections::HashMap;
use std::hash::Hash;

#[derive(Debug, Clone)]
pub struct Throttle<K = &'static str> {
    every: f64,
    /// Per reason: when its last line went, and how many were held back since.
    last: HashMap<K, (f64, u64)>,
}

impl<K: Hash + Eq> Throttle<K> {
    pub fn new(every: f64) -> Self {
        Throttle {
            every,
            last: HashMap::new(),
        }
    }

    /// `Some(held back since the last line)` when a line for `reason` may
    /// go now; `None` when it is held back (and counted).
    pub fn allow(&mut self, reason: K, now: f64) -> Option<u64> {
        match self.last.get_mut(&reason) {
            Some((t, held)) if now - *t < self.every => {
                *held += 1;
                None
            }
            Some((t, held)) => {
                let n = *held;
                *t = now;
                *held = 0;
                Some(n)
            }
            None => {
                self.last.insert(reason, (now, 0));
                Some(0)
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn one_line_per_reason_per_period_with_the_count_held_back() {
        let mut t = Throttle::new(5.0);
        assert_eq!(t.allow("a", 0.0), Some(0));
        for i in 0..1000 {
            assert_eq!(t.allow("a", 0.001 * f64::from(i)), None);
        }
        assert_eq!(t.allow("b", 1.0), Some(0), "reasons are separate");
        assert_eq!(t.allow("a", 5.0), Some(1000));
        assert_eq!(t.allow("a", 5.1), None);
    }
}
