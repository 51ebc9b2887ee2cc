use super::*;
use crate::flight::profile::ardupilot;
use crate::mav::Px4Mode;

const PROFILES: [Profile; 2] = [Profile::Px4, Profile::Ardupilot];

fn mode_of(p: Profile, req: &ModeRequest) -> u32 {
    match p {
        Profile::Px4 => Px4Mode::from_main_sub(req.main, req.sub).custom_mode(),
        Profile::Ardupilot => req.main as u32,
    }
}

fn disarmed() -> FcuMode {
    FcuMode {
        armed: false,
        custom_mode: Px4Mode::AutoLoiter.custom_mode(),
    }
}

#[test]
fn take_off_streams_first_then_switches_then_arms_with_retries() {
    for p in PROFILES {
        let mut s = FcuSession::new(p);
        let mut fcu = disarmed();
        assert_eq!(s.entered(0.0, State::Idle, State::TakingOff, false), None);
        // Streaming for 1.2 s before anything is asked.
        for t in [0.0, 0.5, 1.0, 1.2] {
            assert_eq!(
                s.step(t, State::TakingOff, false, &fcu),
                (Stream::Idle, None),
                "{p:?} t={t}"
            );
        }
        let (stream, req) = s.step(1.25, State::TakingOff, false, &fcu);
        assert_eq!(stream, Stream::Idle);
        let Some(FcuRequest::SetMode(m)) = req else {
            panic!("{p:?}: {req:?}")
        };
        assert_eq!(m, profile::offboard(p));
        // Not again within the retry interval; again after it.
        assert_eq!(s.step(2.0, State::TakingOff, false, &fcu).1, None);
        assert_eq!(
            s.step(2.3, State::TakingOff, false, &fcu).1,
            Some(FcuRequest::SetMode(m))
        );
        fcu.custom_mode = mode_of(p, &m);
        assert!(s.is_offboard(&fcu));
        assert_eq!(s.step(3.0, State::TakingOff, false, &fcu).1, None);
        assert_eq!(
            s.step(3.31, State::TakingOff, false, &fcu),
            (Stream::Idle, Some(FcuRequest::Arm))
        );
        fcu.armed = true;
        // Armed and offboard: nothing more to ask; idle until the supervisor
        // says the FCU follows, then the loop's setpoints.
        assert_eq!(
            s.step(5.0, State::TakingOff, false, &fcu),
            (Stream::Idle, None)
        );
        assert_eq!(
            s.step(5.01, State::TakingOff, true, &fcu),
            (Stream::Control, None)
        );
        assert_eq!(
            s.step(9.0, State::Hovering, true, &fcu),
            (Stream::Control, None)
        );
    }
}

#[test]
fn landing_sends_the_profiles_landing_mode_once_then_retries_each_second() {
    for p in PROFILES {
        let mut s = FcuSession::new(p);
        let mut fcu = FcuMode {
            armed: true,
            custom_mode: mode_of(p, &profile::offboard(p)),
        };
        let Some(FcuRequest::SetMode(m)) = s.entered(10.0, State::Hovering, State::Landing, false)
        else {
            panic!("{p:?}: no landing request")
        };
        assert_eq!(m, profile::land(p));
        match p {
            Profile::Px4 => assert_eq!((m.main, m.sub), (4.0, 6.0)),
            // Not PX4's (4, 6): 4 is GUIDED on ArduCopter.
            Profile::Ardupilot => assert_eq!((m.main, m.sub), (ardupilot::LAND as f32, 0.0)),
        }
        // The same tick, and within a second: not again.
        assert_eq!(
            s.step(10.0, State::Landing, false, &fcu),
            (Stream::Nothing, None)
        );
        assert_eq!(
            s.step(10.9, State::Landing, false, &fcu),
            (Stream::Nothing, None)
        );
        // Still not in the landing mode after a second: asked again.
        assert_eq!(
            s.step(11.05, State::Landing, false, &fcu),
            (Stream::Nothing, Some(FcuRequest::SetMode(profile::land(p))))
        );
        fcu.custom_mode = mode_of(p, &m);
        assert_eq!(s.step(13.0, State::Landing, false, &fcu).1, None);
        // Disarmed (landed): nothing to ask.
        fcu.armed = false;
        fcu.custom_mode = 0;
        assert_eq!(s.step(15.0, State::Landing, false, &fcu).1, None);
    }
}

#[test]
fn failsafe_lands_only_when_configured_and_streams_nothing() {
    for p in PROFILES {
        let mut s = FcuSession::new(p);
        assert_eq!(
            s.entered(1.0, State::Tracking, State::Failsafe, false),
            None
        );
        assert_eq!(
            s.entered(1.0, State::Tracking, State::Failsafe, true),
            Some(FcuRequest::SetMode(profile::land(p)))
        );
        let fcu = FcuMode {
            armed: true,
            custom_mode: 0,
        };
        for st in [State::Failsafe, State::Idle] {
            assert_eq!(s.step(2.0, st, false, &fcu), (Stream::Nothing, None));
        }
    }
}

#[test]
fn a_second_take_off_streams_again_before_asking() {
    let mut s = FcuSession::new(Profile::Px4);
    let fcu = disarmed();
    let offboard = Some(FcuRequest::SetMode(profile::offboard(Profile::Px4)));
    s.entered(0.0, State::Idle, State::TakingOff, false);
    s.step(0.0, State::TakingOff, false, &fcu);
    assert_eq!(s.step(1.3, State::TakingOff, false, &fcu).1, offboard);
    s.step(2.0, State::Idle, false, &fcu);
    s.entered(50.0, State::Idle, State::TakingOff, false);
    assert_eq!(s.step(50.0, State::TakingOff, false, &fcu).1, None);
    assert_eq!(s.step(51.0, State::TakingOff, false, &fcu).1, None);
    assert_eq!(s.step(51.3, State::TakingOff, false, &fcu).1, offboard);
}

#[test]
fn after_a_landing_in_px4s_land_mode_it_switches_before_arming() {
    // PX4 without RC refuses to arm in AUTO.LAND (TEMPORARILY_REJECTED,
    // measured with PX4 SITL): asking to arm first would never take off.
    let mut s = FcuSession::new(Profile::Px4);
    let fcu = FcuMode {
        armed: false,
        custom_mode: Px4Mode::AutoLand.custom_mode(),
    };
    s.entered(0.0, State::Idle, State::TakingOff, false);
    s.step(0.0, State::TakingOff, false, &fcu);
    for t in [1.3, 2.4, 3.5] {
        let req = s.step(t, State::TakingOff, false, &fcu).1;
        assert!(
            matches!(req, Some(FcuRequest::SetMode(_))),
            "t={t}: {req:?}"
        );
    }
}

#[test]
fn a_take_off_that_gives_up_disarms_and_a_landing_does_not() {
    for p in PROFILES {
        let mut s = FcuSession::new(p);
        assert_eq!(
            s.entered(11.0, State::TakingOff, State::Idle, false),
            Some(FcuRequest::Disarm)
        );
        // Landed and disarmed by the FCU itself: nothing to ask.
        assert_eq!(s.entered(30.0, State::Landing, State::Idle, false), None);
        assert_eq!(s.entered(30.0, State::Failsafe, State::Idle, true), None);
    }
}
