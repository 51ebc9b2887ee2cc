//! The companion's flight states and every transition between them, in one
//! place: driven by commands (from a ground station or the demo) and by what
//! the FCU reports. Pure: time and FCU status are arguments.

use std::fmt;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum State {
    /// On the ground, disarmed (or armed by someone else, idle).
    Idle,
    /// Streaming, arming, switching to OFFBOARD, climbing to the start.
    TakingOff,
    /// At the trajectory's start (or its end), holding the pose.
    Hovering,
    Tracking,
    /// Paused mid-trajectory, holding the pose it had.
    Holding,
    /// The FCU's AUTO.LAND is bringing it down; setpoints stopped.
    Landing,
    /// Link lost or the FCU left OFFBOARD on its own; setpoints stopped,
    /// the FCU's own failsafe flies.
    Failsafe,
}

impl State {
    pub fn name(self) -> &'static str {
        match self {
            State::Idle => "IDLE",
            State::TakingOff => "TAKING_OFF",
            State::Hovering => "HOVERING",
            State::Tracking => "TRACKING",
            State::Holding => "HOLDING",
            State::Landing => "LANDING",
            State::Failsafe => "FAILSAFE",
        }
    }

    /// Whether the control loop streams setpoints in this state.
    pub fn streams(self) -> bool {
        matches!(
            self,
            State::TakingOff | State::Hovering | State::Tracking | State::Holding
        )
    }
}

impl fmt::Display for State {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Command {
    Takeoff,
    Start,
    Pause,
    Resume,
    Land,
    /// true: close.
    Gripper(bool),
}

/// What the companion knows about the FCU and its other links.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Status {
    /// The FCU is heard: a heartbeat within 3 s and some frame, of any
    /// kind, within `link_timeout`.
    pub fcu_link: bool,
    /// The streams the loops fly on (ATTITUDE; HIGHRES_IMU when ticking on
    /// it) are fresh: within `link_timeout`. Their staleness with the link
    /// up is not a lost link, but nothing can fly on it either.
    pub fcu_stream: bool,
    pub servo_link: bool,
    pub armed: bool,
    pub offboard: bool,
    pub landed: bool,
    /// The FCU says it is in the air (taking off, flying or landing).
    pub in_air: bool,
}

#[derive(Debug, Clone, PartialEq)]
pub enum Decision {
    Accepted,
    /// Makes no sense now (MAV_RESULT_DENIED).
    Denied(String),
    /// Would make sense shortly (MAV_RESULT_TEMPORARILY_REJECTED).
    TemporarilyRejected(String),
}

#[derive(Debug, Clone, PartialEq)]
pub struct Transition {
    pub at: f64,
    pub from: State,
    pub to: State,
    pub why: String,
}

/// Progress the control task reports.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Progress {
    pub takeoff_done: bool,
    pub trajectory_done: bool,
}

/// Why the arm's commands wait.
pub const SERVO_SILENT: &str = "servo controller not answering";

#[derive(Debug, Clone)]
pub struct Supervisor {
    state: State,
    since: f64,
    /// OFFBOARD and armed have been seen since the take-off began.
    airborne_control: bool,
    pub transitions: Vec<Transition>,
}

impl Default for Supervisor {
    fn default() -> Self {
        Supervisor {
            state: State::Idle,
            since: 0.0,
            airborne_control: false,
            transitions: Vec::new(),
        }
    }
}

impl Supervisor {
    pub fn state(&self) -> State {
        self.state
    }

    /// Time the current state was entered.
    pub fn since(&self) -> f64 {
        self.since
    }

    fn go(&mut self, t: f64, to: State, why: impl Into<String>) -> Transition {
        let tr = Transition {
            at: t,
            from: self.state,
            to,
            why: why.into(),
        };
        self.state = to;
        self.since = t;
        if to == State::TakingOff {
            self.airborne_control = false;
        }
        self.transitions.push(tr.clone());
        tr
    }

    /// A command; returns the decision and the transition it caused.
    pub fn command(&mut self, t: f64, c: Command, s: &Status) -> (Decision, Option<Transition>) {
        use Decision::*;
        use State::*;
        let st = self.state;
        let deny = |why: &str| (Denied(why.to_string()), None);
        match c {
            Command::Takeoff => match st {
                Idle if !s.fcu_link => (TemporarilyRejected("no FCU heartbeat".into()), None),
                Idle if !s.fcu_stream => {
                    (TemporarilyRejected("no FCU attitude stream".into()), None)
                }
                Idle if !s.landed => deny("FCU reports not landed"),
                // An arm that cannot be moved is not flown.
                Idle if !s.servo_link => (TemporarilyRejected(SERVO_SILENT.into()), None),
                Idle => (Accepted, Some(self.go(t, TakingOff, "takeoff command"))),
                _ => deny(&format!("cannot take off in {st}")),
            },
            Command::Start => match st {
                Hovering if !s.servo_link => (TemporarilyRejected(SERVO_SILENT.into()), None),
                Hovering => (Accepted, Some(self.go(t, Tracking, "mission start"))),
                Tracking => deny("already tracking"),
                _ => deny(&format!("take off first ({st})")),
            },
            Command::Pause => match st {
                Tracking => (Accepted, Some(self.go(t, Holding, "pause"))),
                _ => deny(&format!("nothing to pause in {st}")),
            },
            Command::Resume => match st {
                Holding if !s.servo_link => (TemporarilyRejected(SERVO_SILENT.into()), None),
                Holding => (Accepted, Some(self.go(t, Tracking, "resume"))),
                _ => deny(&format!("nothing to resume in {st}")),
            },
            Command::Land => match st {
                TakingOff | Hovering | Tracking | Holding | Failsafe => {
                    (Accepted, Some(self.go(t, Landing, "land command")))
                }
                Landing => (Accepted, None),
                // Whether it flies is the FCU's word: not heard yet, ask again.
                Idle if !s.fcu_link => (TemporarilyRejected("no FCU heartbeat".into()), None),
                // A vehicle flying without us (a restarted daemon, a pilot):
                // the FCU's own landing brings it down.
                Idle if s.armed && (s.in_air || !s.landed) => (
                    Accepted,
                    Some(self.go(t, Landing, "land command, FCU in the air")),
                ),
                Idle => deny("already on the ground"),
            },
            Command::Gripper(_) => {
                if s.servo_link {
                    (Accepted, None)
                } else {
                    (TemporarilyRejected(SERVO_SILENT.into()), None)
                }
            }
        }
    }

    /// Link health and progress; returns the transition, if any.
    pub fn update(&mut self, t: f64, s: &Status, p: Progress) -> Option<Transition> {
        use State::*;
        let st = self.state;
        if st.streams() && st != TakingOff && !s.fcu_link {
            return Some(self.go(t, Failsafe, "FCU link lost"));
        }
        if st.streams() && st != TakingOff && !s.fcu_stream {
            return Some(self.go(t, Failsafe, "FCU attitude stream stale"));
        }
        match st {
            TakingOff => {
                if !s.fcu_link {
                    return Some(self.go(t, Failsafe, "FCU link lost during takeoff"));
                }
                if !s.fcu_stream {
                    return Some(self.go(t, Failsafe, "FCU attitude stream stale during takeoff"));
                }
                if s.armed && s.offboard {
                    self.airborne_control = true;
                } else if self.airborne_control {
                    return Some(self.go(t, Failsafe, "FCU left OFFBOARD during takeoff"));
                } else if t - self.since > 10.0 {
                    return Some(self.go(t, Idle, "FCU did not arm or enter OFFBOARD within 10 s"));
                }
                if p.takeoff_done {
                    return Some(self.go(t, Hovering, "at the trajectory's start"));
                }
                None
            }
            Hovering | Tracking | Holding if !(s.armed && s.offboard) => {
                Some(self.go(t, Failsafe, "FCU left OFFBOARD"))
            }
            Tracking if p.trajectory_done => Some(self.go(t, Hovering, "trajectory complete")),
            // The arm no longer follows: the end-effector would leave its
            // path. Hold the pose until the operator resumes (or lands).
            Tracking if !s.servo_link => Some(self.go(t, Holding, SERVO_SILENT)),
            Landing | Failsafe if s.landed && !s.armed => {
                Some(self.go(t, Idle, "landed and disarmed"))
            }
            _ => None,
        }
    }

    /// Something the control loop cannot go on with (IK or controller
    /// failure): stop streaming and let the FCU's failsafe hold.
    pub fn fault(&mut self, t: f64, why: &str) -> Option<Transition> {
        if self.state.streams() {
            Some(self.go(t, State::Failsafe, why))
        } else {
            None
        }
    }

    /// A take-off that cannot lift off gives up: LANDING, so the FCU's own
    /// landing takes the thrust off and disarms (a single disarm can be
    /// refused by an FCU that thinks it is flying, and the last setpoint,
    /// the ramp's top, would fly on until its offboard-loss timeout).
    pub fn abort_takeoff(&mut self, t: f64, why: &str) -> Option<Transition> {
        (self.state == State::TakingOff).then(|| self.go(t, State::Landing, why))
    }

    /// Whether the take-off's climb may begin (the FCU follows our setpoints).
    pub fn in_control(&self) -> bool {
        self.airborne_control
            || matches!(
                self.state,
                State::Hovering | State::Tracking | State::Holding
            )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ok() -> Status {
        Status {
            fcu_link: true,
            fcu_stream: true,
            servo_link: true,
            armed: false,
            offboard: false,
            landed: true,
            in_air: false,
        }
    }

    #[test]
    fn a_silent_servo_controller_holds_the_track_and_refuses_what_needs_the_arm() {
        let temporarily = Decision::TemporarilyRejected(SERVO_SILENT.into());
        let mut s = Supervisor::default();
        let mut st = ok();
        st.servo_link = false;
        assert_eq!(s.command(0.0, Command::Takeoff, &st).0, temporarily);
        assert_eq!(s.state(), State::Idle);
        st.servo_link = true;
        s.command(0.0, Command::Takeoff, &st);
        st.armed = true;
        st.offboard = true;
        st.landed = false;
        let done = Progress {
            takeoff_done: true,
            ..Default::default()
        };
        assert_eq!(s.update(3.0, &st, done).unwrap().to, State::Hovering);
        st.servo_link = false;
        assert_eq!(s.command(4.0, Command::Start, &st).0, temporarily);
        // Hovering holds anyway: no transition.
        assert_eq!(s.update(4.1, &st, Progress::default()), None);
        st.servo_link = true;
        s.command(5.0, Command::Start, &st);
        assert_eq!(s.state(), State::Tracking);
        st.servo_link = false;
        let tr = s.update(6.0, &st, Progress::default()).unwrap();
        assert_eq!((tr.to, tr.why.as_str()), (State::Holding, SERVO_SILENT));
        assert_eq!(s.command(7.0, Command::Resume, &st).0, temporarily);
        // Back: the operator resumes; landing needs no arm.
        st.servo_link = true;
        assert_eq!(s.command(8.0, Command::Resume, &st).0, Decision::Accepted);
        st.servo_link = false;
        s.update(9.0, &st, Progress::default());
        assert_eq!(s.command(9.5, Command::Land, &st).0, Decision::Accepted);
    }

    #[test]
    fn a_vehicle_found_in_the_air_is_landed_on_command_and_only_then() {
        let mut s = Supervisor::default();
        let on_ground = ok();
        assert_eq!(
            s.command(0.0, Command::Land, &on_ground).0,
            Decision::Denied("already on the ground".into())
        );
        // Before the FCU has been heard nobody knows: ask again.
        let unheard = Status {
            fcu_link: false,
            ..ok()
        };
        assert!(matches!(
            s.command(0.0, Command::Land, &unheard).0,
            Decision::TemporarilyRejected(_)
        ));
        let flying = Status {
            armed: true,
            landed: false,
            in_air: true,
            ..ok()
        };
        // Nothing is done on our own: the FCU flies it (a pilot may be).
        assert_eq!(s.update(1.0, &flying, Progress::default()), None);
        assert_eq!(
            s.command(1.0, Command::Takeoff, &flying).0,
            Decision::Denied("FCU reports not landed".into())
        );
        let (d, tr) = s.command(2.0, Command::Land, &flying);
        assert_eq!(d, Decision::Accepted);
        assert_eq!(tr.map(|t| t.to), Some(State::Landing));
        let down = Status {
            armed: false,
            ..ok()
        };
        let tr = s.update(20.0, &down, Progress::default()).unwrap();
        assert_eq!((tr.from, tr.to), (State::Landing, State::Idle));
    }

    #[test]
    fn a_stale_stream_with_the_link_up_is_a_failsafe_of_its_own_name() {
        let mut s = Supervisor::default();
        let mut st = ok();
        st.fcu_stream = false;
        assert_eq!(
            s.command(0.0, Command::Takeoff, &st).0,
            Decision::TemporarilyRejected("no FCU attitude stream".into())
        );
        st.fcu_stream = true;
        s.command(0.0, Command::Takeoff, &st);
        st.armed = true;
        st.offboard = true;
        assert_eq!(s.update(0.1, &st, Progress::default()), None);
        st.fcu_stream = false;
        let tr = s.update(0.2, &st, Progress::default()).unwrap();
        assert_eq!(
            (tr.to, tr.why.as_str()),
            (State::Failsafe, "FCU attitude stream stale during takeoff")
        );
    }

    #[test]
    fn only_a_take_off_can_be_abandoned() {
        let mut s = Supervisor::default();
        assert_eq!(s.abort_takeoff(0.0, "x"), None);
        s.command(0.0, Command::Takeoff, &ok());
        let tr = s.abort_takeoff(5.0, "no lift-off").unwrap();
        assert_eq!(
            (tr.from, tr.to, tr.why.as_str()),
            (State::TakingOff, State::Landing, "no lift-off")
        );
        assert_eq!(s.abort_takeoff(6.0, "x"), None);
    }

    #[test]
    fn a_whole_flight() {
        let mut s = Supervisor::default();
        let mut st = ok();
        assert_eq!(
            s.command(0.0, Command::Start, &st).0,
            Decision::Denied("take off first (IDLE)".into())
        );
        assert_eq!(s.command(0.0, Command::Takeoff, &st).0, Decision::Accepted);
        assert!(s.state().streams());
        assert_eq!(s.update(1.0, &st, Progress::default()), None);
        st.armed = true;
        st.offboard = true;
        assert!(s.update(2.0, &st, Progress::default()).is_none());
        assert!(s.in_control());
        st.landed = false;
        let tr = s
            .update(
                8.0,
                &st,
                Progress {
                    takeoff_done: true,
                    ..Default::default()
                },
            )
            .unwrap();
        assert_eq!((tr.from, tr.to), (State::TakingOff, State::Hovering));
        assert_eq!(s.command(8.0, Command::Start, &st).0, Decision::Accepted);
        assert_eq!(s.command(9.0, Command::Pause, &st).0, Decision::Accepted);
        assert_eq!(s.state(), State::Holding);
        assert!(matches!(
            s.command(9.5, Command::Pause, &st).0,
            Decision::Denied(_)
        ));
        assert_eq!(s.command(10.0, Command::Resume, &st).0, Decision::Accepted);
        s.update(
            70.0,
            &st,
            Progress {
                trajectory_done: true,
                ..Default::default()
            },
        );
        assert_eq!(s.state(), State::Hovering);
        assert_eq!(s.command(71.0, Command::Land, &st).0, Decision::Accepted);
        assert!(!s.state().streams());
        st.offboard = false;
        st.landed = true;
        st.armed = false;
        s.update(80.0, &st, Progress::default());
        assert_eq!(s.state(), State::Idle);
        assert_eq!(s.transitions.len(), 8);
    }

    #[test]
    fn link_loss_and_mode_loss_go_to_failsafe_and_bad_commands_are_refused() {
        let mut s = Supervisor::default();
        let mut st = ok();
        st.fcu_link = false;
        assert!(matches!(
            s.command(0.0, Command::Takeoff, &st).0,
            Decision::TemporarilyRejected(_)
        ));
        st.fcu_link = true;
        s.command(0.0, Command::Takeoff, &st);
        st.armed = true;
        st.offboard = true;
        s.update(1.0, &st, Progress::default());
        s.update(
            5.0,
            &st,
            Progress {
                takeoff_done: true,
                ..Default::default()
            },
        );
        st.offboard = false;
        let tr = s.update(6.0, &st, Progress::default()).unwrap();
        assert_eq!(tr.to, State::Failsafe);
        assert!(matches!(
            s.command(6.0, Command::Start, &st).0,
            Decision::Denied(_)
        ));
        st.servo_link = false;
        assert!(matches!(
            s.command(6.0, Command::Gripper(true), &st).0,
            Decision::TemporarilyRejected(_)
        ));
        // A fault while flying stops the stream; on the ground it changes nothing.
        let mut f = Supervisor::default();
        assert_eq!(f.fault(0.0, "IK failed"), None);
        f.command(0.0, Command::Takeoff, &ok());
        assert_eq!(f.fault(1.0, "IK failed").unwrap().to, State::Failsafe);
        // A takeoff that never gets OFFBOARD gives up.
        let mut s = Supervisor::default();
        let st = ok();
        s.command(0.0, Command::Takeoff, &st);
        assert_eq!(
            s.update(11.0, &st, Progress::default()).unwrap().to,
            State::Idle
        );
    }
}
