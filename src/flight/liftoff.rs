//! The take-off's ground phase, after PX4's multicopter take-off
//! (`mc_pos_control/Takeoff`): spool-up → thrust ramp → lift-off, with time
//! passed in.
//!
//! Why a phase of its own: on the ground the vehicle's estimate drifts (PX4's
//! EKF moves 0.1–0.26 m between the take-off command and arming) and the
//! ground carries part of the weight. A position loop engaged there chases
//! the drift, and its disturbance observers integrate the ground reaction as
//! if it were a disturbance. So until lift-off the companion asks only for a
//! level attitude (zero body rates) and a thrust that ramps up; the loops
//! start at lift-off, from where the vehicle then is, their observers fresh.

/// Motors at idle, level, this long after the FCU follows us, s (PX4's
/// COM_SPOOLUP_TIME is 1 s; arming already spun them up).
pub const SPOOL_UP: f64 = 0.5;
/// Throttle from zero to the nominal hover throttle in this time, s.
pub const RAMP: f64 = 1.5;
/// After the ramp the throttle keeps rising (the thrust curve is a guess)
/// at this fraction of the hover throttle per second…
pub const OVERRAMP_RATE: f64 = 0.2;
/// …up to this multiple of it.
pub const MAX_OVER_HOVER: f64 = 1.5;
/// Measured rise above the ground height that means airborne, m: above
/// what PX4's EKF wanders on the ground in the seconds of the ramp (0.08 m
/// measured, with a velocity bias of 0.05–0.2 m/s).
pub const RISE: f64 = 0.12;
/// Climb rate that, with half that rise, means airborne, m/s.
pub const CLIMB: f64 = 0.3;
/// Below this fraction of the hover throttle the vehicle cannot be in the
/// air: a rise then is the estimate drifting (PX4's EKF on the ground), and
/// the FCU's land detector is not trusted yet.
pub const MIN_LIFT_THROTTLE: f64 = 0.8;
/// No lift-off this long after the ramp reached its top: give up, s.
pub const GIVE_UP_AFTER_TOP: f64 = 3.0;

#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Phase {
    SpoolUp,
    Ramp,
    Airborne,
    Failed,
}

/// What the vehicle reports on the ground, each tick.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Ground {
    /// Measured height (world z up), m.
    pub z: f64,
    /// Measured vertical velocity, m/s.
    pub vz: f64,
    /// The FCU's landed state says in the air (false if unknown); counts
    /// only with a measured rise.
    pub fcu_in_air: bool,
}

/// What to fly this tick.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Step {
    /// Level, zero body rates, this throttle (0..1).
    Ground { throttle: f64 },
    /// Lifted off: start the loops now.
    LiftedOff,
    /// The thrust reached its top and the vehicle did not lift: abort.
    GaveUp { throttle: f64 },
}

#[derive(Debug, Clone, PartialEq)]
pub struct Liftoff {
    hover_throttle: f64,
    phase: Phase,
    since: Option<f64>,
    ground_z: Option<f64>,
}

impl Liftoff {
    /// `hover_throttle`: the throttle the nominal model expects to hover.
    pub fn new(hover_throttle: f64) -> Self {
        Liftoff {
            hover_throttle: hover_throttle.clamp(0.05, 0.95),
            phase: Phase::SpoolUp,
            since: None,
            ground_z: None,
        }
    }

    pub fn phase(&self) -> Phase {
        self.phase
    }

    /// The throttle of the ramp `s` seconds after the spool-up.
    pub fn ramp_throttle(&self, s: f64) -> f64 {
        let h = self.hover_throttle;
        let over = h + OVERRAMP_RATE * h * (s - RAMP).max(0.0);
        if s < RAMP {
            h * (s / RAMP).max(0.0)
        } else {
            over.min(MAX_OVER_HOVER * h).min(1.0)
        }
    }

    /// When the ramp reaches its top, s after the spool-up.
    fn top(&self) -> f64 {
        RAMP + (MAX_OVER_HOVER - 1.0) / OVERRAMP_RATE
    }

    /// One tick at `t` (the FCU follows our setpoints since the first).
    pub fn step(&mut self, t: f64, g: &Ground) -> Step {
        let since = *self.since.get_or_insert(t);
        let ground_z = *self.ground_z.get_or_insert(g.z);
        let s = t - since;
        match self.phase {
            Phase::SpoolUp => {
                // The ground height is the one measured while nothing lifts.
                self.ground_z = Some(g.z);
                if s >= SPOOL_UP {
                    self.phase = Phase::Ramp;
                    self.since = Some(t);
                }
                Step::Ground { throttle: 0.0 }
            }
            Phase::Ramp => {
                let throttle = self.ramp_throttle(s);
                let can_fly = throttle >= MIN_LIFT_THROTTLE * self.hover_throttle;
                // The FCU's land detector alone is not enough: PX4 reports
                // "in air" while a vehicle tips on one leg.
                let rise = g.z - ground_z;
                let some_rise = rise >= RISE / 2.0;
                let lifted = rise >= RISE || some_rise && (g.vz >= CLIMB || g.fcu_in_air);
                if can_fly && lifted {
                    self.phase = Phase::Airborne;
                    Step::LiftedOff
                } else if s >= self.top() + GIVE_UP_AFTER_TOP {
                    self.phase = Phase::Failed;
                    Step::GaveUp { throttle }
                } else {
                    Step::Ground { throttle }
                }
            }
            Phase::Airborne => Step::LiftedOff,
            Phase::Failed => Step::GaveUp { throttle: 0.0 },
        }
    }

    /// Percent of the ground phase, for IN_PROGRESS (0..10: the climb has
    /// the rest).
    pub fn percent(&self, t: f64) -> u8 {
        match (self.phase, self.since) {
            (Phase::Ramp, Some(s)) => ((t - s) / self.top() * 10.0).clamp(0.0, 9.0) as u8,
            _ => 0,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const H: f64 = 0.4;

    fn still(z: f64) -> Ground {
        Ground {
            z,
            vz: 0.0,
            fcu_in_air: false,
        }
    }

    /// Steps at 100 Hz from `t0` while `g(t)` says; returns the steps.
    fn run(l: &mut Liftoff, t0: f64, t1: f64, g: impl Fn(f64) -> Ground) -> Vec<(f64, Step)> {
        let mut out = Vec::new();
        let mut k = 0;
        loop {
            let t = t0 + k as f64 * 0.01;
            if t > t1 {
                return out;
            }
            out.push((t, l.step(t, &g(t))));
            k += 1;
        }
    }

    #[test]
    fn spool_up_holds_idle_then_the_ramp_starts_at_zero() {
        let mut l = Liftoff::new(H);
        let steps = run(&mut l, 10.0, 10.0 + SPOOL_UP - 0.005, |_| still(0.2));
        assert!(steps
            .iter()
            .all(|(_, s)| *s == Step::Ground { throttle: 0.0 }));
        assert_eq!(l.phase(), Phase::SpoolUp);
        l.step(10.0 + SPOOL_UP, &still(0.2));
        assert_eq!(l.phase(), Phase::Ramp);
        assert_eq!(
            l.step(10.0 + SPOOL_UP, &still(0.2)),
            Step::Ground { throttle: 0.0 }
        );
    }

    #[test]
    fn the_ramp_reaches_hover_then_rises_slowly_to_its_top() {
        let l = Liftoff::new(H);
        assert!((l.ramp_throttle(RAMP / 2.0) - H / 2.0).abs() < 1e-12);
        assert!((l.ramp_throttle(RAMP) - H).abs() < 1e-12);
        assert!((l.ramp_throttle(RAMP + 1.0) - H * (1.0 + OVERRAMP_RATE)).abs() < 1e-12);
        assert!((l.ramp_throttle(100.0) - MAX_OVER_HOVER * H).abs() < 1e-12);
        // Monotone: the vehicle is never asked for less on the way up.
        let mut last = -1.0;
        for k in 0..1000 {
            let u = l.ramp_throttle(k as f64 * 0.01);
            assert!(u >= last);
            last = u;
        }
    }

    #[test]
    fn drift_on_the_ground_is_not_a_lift_off_but_a_rise_is() {
        let mut l = Liftoff::new(H);
        // The estimate wanders 3 cm during the spool-up: the ground height
        // is the last one before the ramp.
        run(&mut l, 0.0, SPOOL_UP, |t| still(0.2 + 0.03 * t / SPOOL_UP));
        let steps = run(&mut l, SPOOL_UP + 0.01, 1.5, |_| still(0.23 + 0.03));
        assert!(steps.iter().all(|(_, s)| matches!(s, Step::Ground { .. })));
        // A rise while the thrust is too low to lift is drift too.
        assert!(matches!(
            l.step(0.6, &still(0.23 + RISE + 0.001)),
            Step::Ground { .. }
        ));
        assert_eq!(l.step(2.0, &still(0.23 + RISE + 0.001)), Step::LiftedOff);
        assert_eq!(l.phase(), Phase::Airborne);
    }

    #[test]
    fn a_climb_rate_or_the_fcus_word_after_the_ramp_also_lifts_off() {
        let mut l = Liftoff::new(H);
        run(&mut l, 0.0, SPOOL_UP, |_| still(0.0));
        let climbing = Ground {
            z: RISE / 2.0,
            vz: CLIMB,
            fcu_in_air: false,
        };
        // Not before the thrust could lift it…
        let early = SPOOL_UP + MIN_LIFT_THROTTLE * RAMP - 0.05;
        assert!(matches!(l.step(early, &climbing), Step::Ground { .. }));
        // …then it is.
        assert_eq!(l.step(early + 0.1, &climbing), Step::LiftedOff);

        let mut l = Liftoff::new(H);
        run(&mut l, 0.0, SPOOL_UP, |_| still(0.0));
        let said = Ground {
            fcu_in_air: true,
            ..still(0.0)
        };
        // The FCU's word alone is not a lift-off (PX4 says "in air" while
        // the vehicle tips on a leg)…
        assert!(matches!(
            l.step(SPOOL_UP + RAMP, &said),
            Step::Ground { .. }
        ));
        // …nor with a rise before the ramp could lift the vehicle…
        let said_rising = Ground {
            z: RISE / 2.0,
            ..said
        };
        assert!(matches!(
            l.step(SPOOL_UP + 0.5, &said_rising),
            Step::Ground { .. }
        ));
        // …but with a rise at a thrust that can lift, it is.
        assert_eq!(l.step(SPOOL_UP + RAMP, &said_rising), Step::LiftedOff);
    }

    #[test]
    fn a_vehicle_that_never_lifts_is_given_up_at_the_top_of_the_ramp() {
        let mut l = Liftoff::new(H);
        let steps = run(&mut l, 0.0, 20.0, |_| still(0.0));
        let (t, s) = steps
            .iter()
            .find(|(_, s)| matches!(s, Step::GaveUp { .. }))
            .expect("gives up");
        let top = RAMP + (MAX_OVER_HOVER - 1.0) / OVERRAMP_RATE;
        assert!(
            (t - (SPOOL_UP + top + GIVE_UP_AFTER_TOP)).abs() < 0.02,
            "{t}"
        );
        assert_eq!(
            *s,
            Step::GaveUp {
                throttle: MAX_OVER_HOVER * H
            }
        );
        assert_eq!(l.phase(), Phase::Failed);
        assert_eq!(l.step(30.0, &still(0.0)), Step::GaveUp { throttle: 0.0 });
        // Never more than the top.
        assert!(steps.iter().all(|(_, s)| match s {
            Step::Ground { throttle } => *throttle <= MAX_OVER_HOVER * H + 1e-12,
            _ => true,
        }));
    }

    #[test]
    fn progress_covers_the_ramp() {
        let mut l = Liftoff::new(H);
        assert_eq!(l.percent(0.0), 0);
        run(&mut l, 0.0, SPOOL_UP, |_| still(0.0));
        assert_eq!(l.percent(SPOOL_UP + 100.0), 9);
    }
}
