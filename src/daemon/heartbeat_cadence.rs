//! When the companion's heartbeat goes to the ground stations.
//!
//! pymavlink's `set_mode("POSCTL")` takes the autopilot type from the latest
//! HEARTBEAT of any component of the vehicle's system. Ours says
//! MAV_AUTOPILOT_INVALID, so whenever it is the latest a PX4 mode is sent as
//! ArduPilot's and fails. Ours therefore rides just ahead of each forwarded
//! FCU heartbeat, and goes on its own timer only while the FCU's is missing:
//! a timer send between two FCU heartbeats would be the latest until the
//! next one.

use std::time::{Duration, Instant};

/// The FCU's heartbeat counts as missing after this long.
pub const FCU_SILENT: Duration = Duration::from_millis(1500);

/// At most one of ours per this long ahead of the FCU's, so that an FCU
/// beating fast does not multiply ours; at the usual 1 Hz every FCU
/// heartbeat gets one.
pub const MIN_GAP: Duration = Duration::from_millis(500);

#[derive(Debug, Default)]
pub struct GcsHeartbeat {
    sent: Option<Instant>,
    fcu: Option<Instant>,
}

impl GcsHeartbeat {
    /// An FCU heartbeat arrived at `now` and is about to be forwarded:
    /// whether ours goes to the ground stations first.
    pub fn before_fcus(&mut self, now: Instant) -> bool {
        self.fcu = Some(now);
        self.send_if(now, self.sent.is_none_or(|t| now - t >= MIN_GAP))
    }

    /// The companion's 1 Hz timer at `now`: whether ours goes to the ground
    /// stations too (it always goes to the FCU).
    pub fn on_timer(&mut self, now: Instant) -> bool {
        let fcu_missing = self.fcu.is_none_or(|t| now - t >= FCU_SILENT);
        self.send_if(now, fcu_missing)
    }

    fn send_if(&mut self, now: Instant, send: bool) -> bool {
        if send {
            self.sent = Some(now);
        }
        send
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ms(t0: Instant, ms: u64) -> Instant {
        t0 + Duration::from_millis(ms)
    }

    /// Replays a schedule of FCU heartbeats and 1 Hz timer ticks; returns
    /// which component sent the latest heartbeat at every millisecond.
    fn ours_is_latest(fcu_at: &[u64], timer_phase: u64, until: u64) -> Vec<bool> {
        let t0 = Instant::now();
        let mut c = GcsHeartbeat::default();
        let mut ours_latest = false;
        let mut out = Vec::new();
        for t in 0..until {
            if t % 1000 == timer_phase && c.on_timer(ms(t0, t)) {
                ours_latest = true;
            }
            if fcu_at.contains(&t) {
                c.before_fcus(ms(t0, t));
                ours_latest = false;
            }
            out.push(ours_latest);
        }
        out
    }

    #[test]
    fn with_the_fcu_beating_ours_is_never_the_latest() {
        // CI's failure: FCU heartbeats 0.85 s apart skipped one of ours, and
        // the timer then sent one between two of the FCU's.
        for period in [500, 850, 950, 1000, 1100, 1400] {
            let fcu: Vec<u64> = (0..12).map(|k| 2000 + k * period).collect();
            let end = *fcu.last().unwrap();
            for phase in (0..1000).step_by(50) {
                let latest = ours_is_latest(&fcu, phase, end);
                assert!(
                    latest[2000..].iter().all(|o| !o),
                    "period {period} ms, timer phase {phase} ms"
                );
            }
        }
    }

    #[test]
    fn every_fcu_heartbeat_at_1_hz_gets_ours_and_a_fast_one_does_not_multiply_them() {
        let t0 = Instant::now();
        let mut c = GcsHeartbeat::default();
        let sent = (0..10).filter(|k| c.before_fcus(ms(t0, k * 1000))).count();
        assert_eq!(sent, 10);
        let mut c = GcsHeartbeat::default();
        let sent = (0..100).filter(|k| c.before_fcus(ms(t0, k * 100))).count();
        assert_eq!(sent, 20, "10 Hz FCU heartbeat for 10 s");
    }

    #[test]
    fn without_the_fcu_the_timer_sends_ours_and_stops_once_it_beats() {
        let t0 = Instant::now();
        let mut c = GcsHeartbeat::default();
        assert!(c.on_timer(t0), "no FCU yet");
        assert!(c.on_timer(ms(t0, 1000)));
        assert!(!c.before_fcus(ms(t0, 1200)), "ours went 0.2 s ago");
        assert!(!c.on_timer(ms(t0, 2000)), "the FCU beat 0.8 s ago");
        assert!(c.before_fcus(ms(t0, 2200)));
        assert!(!c.on_timer(ms(t0, 3699)));
        assert!(c.on_timer(ms(t0, 3700)), "the FCU silent for 1.5 s");
    }
}
