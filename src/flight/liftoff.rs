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
/// The climb rate integrated from the accelerometer, from when the thrust
/// could lift, that means airborne, m/s (about 3 cm up). Why the accelerometer: resting
/// on the ground it reads exactly g whatever the thrust (the ground takes
/// the rest), so its integral stays near zero until the vehicle really
/// accelerates upward; PX4's EKF height wandered 0.08 m and its velocity
/// 0.05–0.2 m/s on the ground during the ramp, and its land detector said
/// "in air" while the vehicle tipped on a leg.
pub const IMU_CLIMB: f64 = 0.25;
/// A rise that is airborne whatever the accelerometer says, m.
pub const CLEAR_RISE: f64 = 0.3;
/// Below this fraction of the hover throttle the vehicle cannot be in the
/// air: a rise then is the estimate drifting (PX4's EKF on the ground), and
/// the FCU's land detector is not trusted yet.
pub const MIN_LIFT_THROTTLE: f64 = 0.8;
/// No lift-off this long after the ramp reached its top: give up, s.
pub const GIVE_UP_AFTER_TOP: f64 = 3.0;

/// Rate mode's levelling on the ground: body rate per radian of tilt, 1/s
/// (PX4's MC_ROLL_P is 6.5; slower here, the ground holds the rest).
pub const LEVEL_GAIN: f64 = 4.0;

/// Until the climb is this far above the lift-off height, m…
pub const CLEARANCE: f64 = 0.25;
/// …the loops may tilt the body at most this much, rad (5°)…
pub const NEAR_GROUND_TILT: f64 = 0.087;
/// …and not cut the lift below this fraction of the weight. Why: a vertical
/// loop that brakes a brisk lift-off put the vehicle back on the ground
/// (PX4 SIH, throttle 0.26), where the horizontal loops, unable to move it,
/// tipped it to the tilt limit (35°) on one leg.
pub const NEAR_GROUND_LIFT: f64 = 0.9;

/// The rest of the climb tilts at most this much, rad (10°): it is mostly
/// vertical, and PX4's estimate wandering 5–10 cm under a fresh position
/// loop took single climbs to 15° with the 35° flight limit.
pub const CLIMB_TILT: f64 = 0.175;

/// The thrust limits for the take-off climb at `height` above the lift-off
/// point: (max tilt, least lift fraction; None: the flight's own).
pub fn climb_limits(height: f64) -> (f64, Option<f64>) {
    if height < CLEARANCE {
        (NEAR_GROUND_TILT, Some(NEAR_GROUND_LIFT))
    } else {
        (CLIMB_TILT, None)
    }
}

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
    /// Measured vertical acceleration, gravity removed (world z up), m/s².
    pub az: f64,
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
    /// ∫ (az − bias) dt since the thrust could lift, m/s.
    imu_climb: f64,
    /// The accelerometer's mean at rest (the spool-up): its bias and any
    /// error in the configured g, which over the ramp's seconds would
    /// integrate into a false climb.
    rest: (f64, u32),
    last_t: Option<f64>,
}

impl Liftoff {
    /// `hover_throttle`: the throttle the nominal model expects to hover.
    pub fn new(hover_throttle: f64) -> Self {
        Liftoff {
            hover_throttle: hover_throttle.clamp(0.05, 0.95),
            phase: Phase::SpoolUp,
            since: None,
            ground_z: None,
            imu_climb: 0.0,
            rest: (0.0, 0),
            last_t: None,
        }
    }

    pub fn phase(&self) -> Phase {
        self.phase
    }

    fn rest_bias(&self) -> f64 {
        match self.rest {
            (_, 0) => 0.0,
            (sum, n) => sum / f64::from(n),
        }
    }

    /// The climb rate integrated from the accelerometer in the ramp, m/s.
    pub fn imu_climb(&self) -> f64 {
        self.imu_climb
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
        let dt = self.last_t.map_or(0.0, |l| (t - l).clamp(0.0, 0.1));
        self.last_t = Some(t);
        match self.phase {
            Phase::SpoolUp => {
                // The ground height and the accelerometer at rest are the
                // ones measured while nothing lifts.
                self.ground_z = Some(g.z);
                if g.az.is_finite() {
                    self.rest = (self.rest.0 + g.az, self.rest.1 + 1);
                }
                if s >= SPOOL_UP {
                    self.phase = Phase::Ramp;
                    self.since = Some(t);
                }
                Step::Ground { throttle: 0.0 }
            }
            Phase::Ramp => {
                let throttle = self.ramp_throttle(s);
                let can_fly = throttle >= MIN_LIFT_THROTTLE * self.hover_throttle;
                if can_fly && g.az.is_finite() {
                    self.imu_climb += (g.az - self.rest_bias()) * dt;
                }
                let lifted = self.imu_climb >= IMU_CLIMB || g.z - ground_z >= CLEAR_RISE;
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
        Ground { z, az: 0.0 }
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
    fn an_estimate_drifting_on_the_ground_is_not_a_lift_off() {
        let mut l = Liftoff::new(H);
        // The estimate wanders 3 cm during the spool-up (the ground height
        // is the last one before the ramp), then 20 cm up in the ramp while
        // the accelerometer, resting, reads nothing.
        run(&mut l, 0.0, SPOOL_UP, |t| still(0.2 + 0.03 * t / SPOOL_UP));
        let steps = run(&mut l, SPOOL_UP + 0.01, 4.0, |t| {
            still(0.23 + 0.2 * (t - SPOOL_UP) / 3.5)
        });
        assert!(steps.iter().all(|(_, s)| matches!(s, Step::Ground { .. })));
        assert!(l.imu_climb().abs() < 1e-12);
    }

    #[test]
    fn an_accelerometer_bias_at_rest_is_not_a_climb() {
        // 0.1 m/s² of bias (or of error in g): over the ramp's seconds it
        // would integrate past IMU_CLIMB; measured at rest, it does not.
        let biased = |z: f64| Ground { z, az: 0.1 };
        let mut l = Liftoff::new(H);
        run(&mut l, 0.0, SPOOL_UP, |_| biased(0.0));
        let steps = run(&mut l, SPOOL_UP + 0.01, 7.0, |_| biased(0.0));
        assert!(steps.iter().all(|(_, s)| matches!(s, Step::Ground { .. })));
        assert!(l.imu_climb().abs() < 1e-9, "{}", l.imu_climb());
    }

    #[test]
    fn a_real_climb_lifts_off_once_the_accelerometer_has_felt_it() {
        let mut l = Liftoff::new(H);
        run(&mut l, 0.0, SPOOL_UP, |_| still(0.0));
        // Lifting at 1 m/s² from t1, when the thrust can lift.
        let t1 = SPOOL_UP + RAMP;
        let climb = |t: f64| {
            let s = (t - t1).max(0.0);
            Ground {
                z: 0.5 * s * s,
                az: if t >= t1 { 1.0 } else { 0.0 },
            }
        };
        let steps = run(&mut l, SPOOL_UP + 0.01, t1 + 2.0, climb);
        let (t, _) = steps
            .iter()
            .find(|(_, s)| *s == Step::LiftedOff)
            .expect("lifts off");
        // 0.25 m/s integrated: 0.25 s at 1 m/s² (3 cm up).
        let expected = t1 + IMU_CLIMB;
        assert!((t - expected).abs() < 0.03, "{t} vs {expected}");
        assert_eq!(l.phase(), Phase::Airborne);
    }

    #[test]
    fn a_rise_before_the_thrust_could_lift_is_not_a_lift_off_but_a_clear_one_is() {
        let mut l = Liftoff::new(H);
        run(&mut l, 0.0, SPOOL_UP, |_| still(0.0));
        // Jolts before the thrust could lift are not even counted.
        let bump = Ground { z: 0.4, az: 50.0 };
        let early = SPOOL_UP + MIN_LIFT_THROTTLE * RAMP - 0.1;
        run(&mut l, SPOOL_UP + 0.01, early, |_| bump);
        assert_eq!(l.imu_climb(), 0.0);
        assert_eq!(l.phase(), Phase::Ramp);
        // Once it could lift, a rise of CLEAR_RISE is airborne on its own.
        let mut l = Liftoff::new(H);
        run(&mut l, 0.0, SPOOL_UP, |_| still(0.0));
        let high = Ground {
            z: CLEAR_RISE,
            az: 0.0,
        };
        assert_eq!(l.step(SPOOL_UP + RAMP, &high), Step::LiftedOff);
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
    fn the_climb_is_gentlest_near_the_ground() {
        let near = (NEAR_GROUND_TILT, Some(NEAR_GROUND_LIFT));
        assert_eq!(climb_limits(0.0), near);
        assert_eq!(climb_limits(-0.1), near);
        assert_eq!(climb_limits(CLEARANCE), (CLIMB_TILT, None));
        const { assert!(NEAR_GROUND_TILT < CLIMB_TILT) };
    }

    #[test]
    fn progress_covers_the_ramp() {
        let mut l = Liftoff::new(H);
        assert_eq!(l.percent(0.0), 0);
        run(&mut l, 0.0, SPOOL_UP, |_| still(0.0));
        assert_eq!(l.percent(SPOOL_UP + 100.0), 9);
    }
}
