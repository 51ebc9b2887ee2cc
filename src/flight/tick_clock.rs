//! The control clock: the time of each tick, its step, and whether it
//! brings a new sample (the FCU's clock in lockstep, the timer's otherwise).

/// Steps longer than this many nominal periods are bounded to it: the loops
/// are discretised for the nominal rate, and a stall is not a long tick.
const MAX_STEP_PERIODS: f64 = 10.0;

#[derive(Debug, Clone, Default)]
pub struct TickClock {
    last: Option<f64>,
}

impl TickClock {
    /// The tick at control time `t`, with `nominal_dt` the configured period
    /// and `now` the companion's clock.
    pub fn next(&mut self, t: f64, nominal_dt: f64, now: f64) -> super::Tick {
        if matches!(self.last, Some(l) if t + 1.0 < l) {
            tracing::warn!(
                was = self.last.unwrap_or(0.0),
                now = t,
                "FCU clock went back (reboot?): restarting the tick clock"
            );
            self.last = None;
        }
        let fresh = !matches!(self.last, Some(l) if t <= l);
        let dt = match self.last {
            Some(l) if t > l => (t - l).min(MAX_STEP_PERIODS * nominal_dt),
            _ => nominal_dt,
        };
        if fresh {
            self.last = Some(t);
        }
        super::Tick { t, dt, fresh, now }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fresh_samples_step_by_their_spacing_and_stale_ones_do_not_count() {
        let mut c = TickClock::default();
        let a = c.next(1.0, 0.001, 0.0);
        assert!(a.fresh && a.dt == 0.001);
        let b = c.next(1.002, 0.001, 0.0);
        assert!(b.fresh && (b.dt - 0.002).abs() < 1e-12);
        assert!(!c.next(1.002, 0.001, 0.0).fresh);
        // A stall of 0.5 s is bounded to ten periods.
        let s = c.next(1.502, 0.001, 0.0);
        assert!(s.fresh && (s.dt - 0.01).abs() < 1e-12);
        // The FCU rebooted: its clock starts again.
        let r = c.next(0.1, 0.001, 0.0);
        assert!(r.fresh && r.dt == 0.001);
        assert!(c.next(0.101, 0.001, 0.0).fresh);
    }
}
