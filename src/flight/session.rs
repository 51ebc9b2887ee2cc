//! The companion's session with the FCU: the stream-then-switch handshake
//! (setpoints first, then the offboard mode, then arm), the landing request
//! and its retries, for each autopilot profile. Pure: time and what the FCU
//! reports are arguments; it says what to send, the shell sends it.

use super::profile::{self, ModeRequest};
use crate::config::Profile;
use crate::supervisor::State;

/// Setpoints stream this long before the switch: PX4 wants ≥ 2 Hz for 1 s
/// before it accepts OFFBOARD.
pub const STREAM_BEFORE_SWITCH: f64 = 1.2;
/// An unanswered request (arm, mode) is asked again after this, s.
pub const RETRY: f64 = 1.0;

/// What the FCU reports that the session acts on.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct FcuMode {
    pub armed: bool,
    /// The heartbeat's custom mode.
    pub custom_mode: u32,
}

impl FcuMode {
    pub fn of(v: &super::fcu_view::FcuView) -> Self {
        FcuMode {
            armed: v.armed,
            custom_mode: v.custom_mode,
        }
    }
}

/// A command the session wants sent to the FCU.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum FcuRequest {
    Arm,
    /// A take-off that gave up: the motors must not keep spinning.
    Disarm,
    SetMode(ModeRequest),
}

/// What the control loop should stream this tick.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Stream {
    /// Nothing: the FCU flies on its own (ground, landing, failsafe).
    Nothing,
    /// A neutral setpoint (zero rates, zero thrust) while the FCU is asked
    /// to arm and switch.
    Idle,
    /// The control loop's setpoints.
    Control,
}

#[derive(Debug, Clone)]
pub struct FcuSession {
    profile: Profile,
    streaming_since: Option<f64>,
    last_request: f64,
}

impl FcuSession {
    pub fn new(profile: Profile) -> Self {
        FcuSession {
            profile,
            streaming_since: None,
            last_request: f64::NEG_INFINITY,
        }
    }

    pub fn profile(&self) -> Profile {
        self.profile
    }

    pub fn is_offboard(&self, fcu: &FcuMode) -> bool {
        profile::is_offboard(self.profile, fcu.custom_mode)
    }

    /// The supervisor went from `from` to `to`; `failsafe_lands` is the
    /// configured failsafe action (land, instead of leaving it to the FCU).
    pub fn entered(
        &mut self,
        t: f64,
        from: State,
        to: State,
        failsafe_lands: bool,
    ) -> Option<FcuRequest> {
        match to {
            State::TakingOff => {
                self.streaming_since = None;
                None
            }
            State::Idle if from == State::TakingOff => self.request(t, FcuRequest::Disarm),
            State::Landing => self.request(t, FcuRequest::SetMode(profile::land(self.profile))),
            State::Failsafe if failsafe_lands => {
                self.request(t, FcuRequest::SetMode(profile::land(self.profile)))
            }
            _ => None,
        }
    }

    /// One tick in `state`; `in_control` is the supervisor's word that the
    /// FCU follows the companion (armed and offboard since the take-off).
    pub fn step(
        &mut self,
        t: f64,
        state: State,
        in_control: bool,
        fcu: &FcuMode,
    ) -> (Stream, Option<FcuRequest>) {
        if state == State::Landing {
            self.streaming_since = None;
            let landing = profile::is_landing(self.profile, fcu.custom_mode);
            let again = fcu.armed && !landing && t - self.last_request > RETRY;
            let req = again.then(|| FcuRequest::SetMode(profile::land(self.profile)));
            return (Stream::Nothing, req.and_then(|r| self.request(t, r)));
        }
        if !state.streams() {
            self.streaming_since = None;
            return (Stream::Nothing, None);
        }
        let since = *self.streaming_since.get_or_insert(t);
        if in_control {
            return (Stream::Control, None);
        }
        if t - since <= STREAM_BEFORE_SWITCH || t - self.last_request <= RETRY {
            return (Stream::Idle, None);
        }
        // The mode before arming: PX4 (no RC) refuses to arm in AUTO.LAND
        // or POSCTL and ArduCopter in LAND, where a landing or a failsafe
        // leaves them; both arm in their offboard mode with setpoints.
        let req = if !self.is_offboard(fcu) {
            FcuRequest::SetMode(profile::offboard(self.profile))
        } else if !fcu.armed {
            FcuRequest::Arm
        } else {
            return (Stream::Idle, None);
        };
        (Stream::Idle, self.request(t, req))
    }

    fn request(&mut self, t: f64, r: FcuRequest) -> Option<FcuRequest> {
        self.last_request = t;
        Some(r)
    }
}

#[cfg(test)]
mod tests;
