//! The demo's flight as a script the control task runs inside its ticks:
//! take off, fly the trajectory with the paper's events (the actuator loss
//! at 15 s, the 200 g payload from 20 to 40 s), land. Commands issued in
//! the tick at the flight's own time, not from another task at the wall
//! clock's, so that a lockstep run is the same every time (same seed, same
//! truth).
//!
//! A small state machine with time passed in, tested transition by
//! transition (after PX4's `Takeoff`).

use crate::mav::dialect::{MavCmd, MavResult};
use crate::supervisor::State::{self, Idle};

/// What the script asks for this tick.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Action {
    /// A command to the companion, as a ground station would send it; its
    /// final result comes back through [`DemoFlight::result`].
    Companion(MavCmd, [f32; 7]),
    /// A command to the FCU (the SITL's injected actuator loss).
    Fcu(MavCmd, [f32; 7]),
}

#[derive(Debug, Clone, PartialEq)]
pub enum Phase {
    /// Until `start_at`, then asking for the take-off every RETRY while it
    /// is temporarily rejected (streams and checks not ready yet).
    Waiting,
    TakingOff,
    Tracking {
        seen_tracking: bool,
    },
    Landing,
    Done,
    Failed(String),
}

#[derive(Debug, Clone)]
pub struct DemoFlight {
    pub phase: Phase,
    start_at: f64,
    asked: Option<f64>,
    /// The actuator loss, the pick and the release, once each.
    fired: [bool; 3],
}

/// Take-off requests are repeated this often while temporarily rejected, s.
const RETRY: f64 = 0.5;
/// No take-off accepted this long after `start_at` fails the flight, s.
const GIVE_UP: f64 = 60.0;

/// The paper's events on trajectory time: (when, what).
const EVENTS: [(f64, Action); 3] = [
    // FAILURE_UNIT_SYSTEM_MOTOR, FAILURE_TYPE_SLOW: the SITL's actuator loss.
    (
        15.0,
        Action::Fcu(
            MavCmd::MAV_CMD_INJECT_FAILURE,
            [101.0, 3.0, 0.0, 0.0, 0.0, 0.0, 0.0],
        ),
    ),
    (
        20.0,
        Action::Companion(
            MavCmd::MAV_CMD_DO_GRIPPER,
            [1.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0],
        ),
    ),
    (
        40.0,
        Action::Companion(
            MavCmd::MAV_CMD_DO_GRIPPER,
            [1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
        ),
    ),
];

impl DemoFlight {
    /// The first take-off request at flight time `start_at`, s.
    pub fn new(start_at: f64) -> Self {
        DemoFlight {
            phase: Phase::Waiting,
            start_at,
            asked: None,
            fired: [false; 3],
        }
    }

    pub fn finished(&self) -> bool {
        matches!(self.phase, Phase::Done | Phase::Failed(_))
    }

    /// One tick at flight time `t`, in supervisor state `state`, at
    /// `trajectory_time` into the trajectory.
    pub fn step(&mut self, t: f64, state: State, trajectory_time: f64) -> Vec<Action> {
        let mut out = Vec::new();
        if !matches!(self.phase, Phase::Waiting | Phase::Done | Phase::Failed(_))
            && state == State::Failsafe
        {
            self.phase = Phase::Failed(format!("the flight ended in {state} at t = {t:.3} s"));
            return out;
        }
        match &mut self.phase {
            Phase::Waiting if state != Idle => self.phase = Phase::TakingOff,
            Phase::Waiting => {
                if t >= self.start_at && self.asked.is_none_or(|a| t - a >= RETRY) {
                    if t - self.start_at > GIVE_UP {
                        self.phase = Phase::Failed(format!("no take-off in {GIVE_UP} s"));
                    } else {
                        self.asked = Some(t);
                        out.push(Action::Companion(MavCmd::MAV_CMD_NAV_TAKEOFF, [0.0; 7]));
                    }
                }
            }
            Phase::TakingOff => {
                if state == State::Hovering {
                    self.phase = Phase::Tracking {
                        seen_tracking: false,
                    };
                    out.push(Action::Companion(MavCmd::MAV_CMD_MISSION_START, [0.0; 7]));
                }
            }
            Phase::Tracking { seen_tracking } => {
                *seen_tracking |= state == State::Tracking;
                if *seen_tracking {
                    for (i, (at, action)) in EVENTS.iter().enumerate() {
                        if trajectory_time >= *at && !self.fired[i] {
                            self.fired[i] = true;
                            out.push(*action);
                        }
                    }
                }
                if *seen_tracking && state == State::Hovering {
                    self.phase = Phase::Landing;
                    out.push(Action::Companion(MavCmd::MAV_CMD_NAV_LAND, [0.0; 7]));
                }
            }
            Phase::Landing => {
                if state == State::Idle {
                    self.phase = Phase::Done;
                }
            }
            Phase::Done | Phase::Failed(_) => {}
        }
        out
    }

    /// The final result of a command the script asked for.
    pub fn result(&mut self, cmd: MavCmd, r: MavResult) {
        use MavResult::*;
        if self.finished() {
            return;
        }
        let fail = |what: &str| Phase::Failed(format!("{what} refused: {r:?}"));
        match (&self.phase, cmd, r) {
            (Phase::Waiting, MavCmd::MAV_CMD_NAV_TAKEOFF, MAV_RESULT_TEMPORARILY_REJECTED) => {}
            // Under way, or (its final result comes once it hovers) done.
            (
                Phase::Waiting,
                MavCmd::MAV_CMD_NAV_TAKEOFF,
                MAV_RESULT_IN_PROGRESS | MAV_RESULT_ACCEPTED,
            ) => self.phase = Phase::TakingOff,
            (_, _, MAV_RESULT_ACCEPTED | MAV_RESULT_IN_PROGRESS) => {}
            (_, MavCmd::MAV_CMD_NAV_TAKEOFF, _) => self.phase = fail("take-off"),
            (_, MavCmd::MAV_CMD_MISSION_START, _) => self.phase = fail("mission start"),
            (_, MavCmd::MAV_CMD_NAV_LAND, _) => self.phase = fail("landing"),
            (_, MavCmd::MAV_CMD_DO_GRIPPER, _) => self.phase = fail("gripper"),
            _ => {}
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use State::*;

    fn takeoff_asked(a: &[Action]) -> bool {
        a.contains(&Action::Companion(MavCmd::MAV_CMD_NAV_TAKEOFF, [0.0; 7]))
    }

    #[test]
    fn waits_for_its_time_then_retries_a_rejected_take_off_every_half_second() {
        let mut f = DemoFlight::new(2.0);
        assert!(f.step(1.999, Idle, 0.0).is_empty());
        assert!(takeoff_asked(&f.step(2.0, Idle, 0.0)));
        f.result(
            MavCmd::MAV_CMD_NAV_TAKEOFF,
            MavResult::MAV_RESULT_TEMPORARILY_REJECTED,
        );
        assert_eq!(f.phase, Phase::Waiting);
        assert!(f.step(2.4, Idle, 0.0).is_empty());
        assert!(takeoff_asked(&f.step(2.5, Idle, 0.0)));
        // Under way: no more requests.
        f.result(
            MavCmd::MAV_CMD_NAV_TAKEOFF,
            MavResult::MAV_RESULT_IN_PROGRESS,
        );
        assert!(f.step(2.6, TakingOff, 0.0).is_empty());
        assert_eq!(f.phase, Phase::TakingOff);
        assert!(f.step(3.1, TakingOff, 0.0).is_empty());
    }

    #[test]
    fn a_take_off_seen_under_way_ends_the_waiting() {
        let mut f = DemoFlight::new(0.0);
        f.step(0.0, Idle, 0.0);
        assert!(f.step(0.001, TakingOff, 0.0).is_empty());
        assert_eq!(f.phase, Phase::TakingOff);
    }

    #[test]
    fn a_denied_take_off_fails_the_flight_and_so_does_a_failsafe_in_the_air() {
        let mut f = DemoFlight::new(0.0);
        f.step(0.0, Idle, 0.0);
        f.result(MavCmd::MAV_CMD_NAV_TAKEOFF, MavResult::MAV_RESULT_DENIED);
        assert!(matches!(&f.phase, Phase::Failed(w) if w.contains("take-off refused")));
        let mut f = DemoFlight::new(0.0);
        f.step(0.0, Idle, 0.0);
        f.result(MavCmd::MAV_CMD_NAV_TAKEOFF, MavResult::MAV_RESULT_ACCEPTED);
        f.step(1.0, Failsafe, 0.0);
        assert!(f.finished() && matches!(&f.phase, Phase::Failed(w) if w.contains("FAILSAFE")));
    }

    #[test]
    fn flies_the_mission_with_the_papers_events_once_each_then_lands() {
        let mut f = DemoFlight::new(0.0);
        f.step(0.0, Idle, 0.0);
        f.result(
            MavCmd::MAV_CMD_NAV_TAKEOFF,
            MavResult::MAV_RESULT_IN_PROGRESS,
        );
        assert!(f.step(1.0, TakingOff, 0.0).is_empty());
        assert_eq!(
            f.step(5.0, Hovering, 0.0),
            vec![Action::Companion(MavCmd::MAV_CMD_MISSION_START, [0.0; 7])]
        );
        // Still hovering before the supervisor starts tracking: no landing.
        assert!(f.step(5.001, Hovering, 0.0).is_empty());
        assert!(f.step(6.0, Tracking, 14.99).is_empty());
        assert!(matches!(
            f.step(6.001, Tracking, 15.0)[..],
            [Action::Fcu(MavCmd::MAV_CMD_INJECT_FAILURE, _)]
        ));
        assert!(f.step(6.002, Tracking, 15.1).is_empty(), "once only");
        let both = f.step(7.0, Tracking, 41.0);
        assert_eq!(both.len(), 2, "the pick and the release: {both:?}");
        let land = f.step(30.0, Hovering, 60.0);
        assert_eq!(
            land,
            vec![Action::Companion(MavCmd::MAV_CMD_NAV_LAND, [0.0; 7])]
        );
        assert_eq!(f.phase, Phase::Landing);
        f.step(40.0, Landing, 60.0);
        assert!(!f.finished());
        f.step(45.0, Idle, 60.0);
        assert_eq!(f.phase, Phase::Done);
    }

    #[test]
    fn gives_up_when_the_take_off_never_comes() {
        let mut f = DemoFlight::new(0.0);
        let mut t = 0.0;
        while !f.finished() && t < 100.0 {
            f.step(t, Idle, 0.0);
            f.result(
                MavCmd::MAV_CMD_NAV_TAKEOFF,
                MavResult::MAV_RESULT_TEMPORARILY_REJECTED,
            );
            t += 0.25;
        }
        assert!(matches!(&f.phase, Phase::Failed(w) if w.contains("no take-off")));
    }
}
