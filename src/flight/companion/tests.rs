//! The companion's own reactions, tick by tick, against hand-made FCU views.

use super::*;
use crate::flight::testing::{companion, texts, view_at};
use crate::mav::Px4Mode;

fn tick(c: &mut Companion, v: &FcuView, t: f64) -> Outbox {
    let st = c.observe(v, t, true);
    let mut out = Outbox::default();
    let k = Tick {
        t,
        dt: 0.004,
        fresh: true,
        now: t,
    };
    c.tick(&k, v, &st, &mut out);
    out
}

fn set_modes(out: &Outbox) -> Vec<(f32, f32)> {
    out.to_fcu
        .iter()
        .filter_map(|m| match m {
            MavMessage::COMMAND_LONG(d)
                if d.command == crate::mav::dialect::MavCmd::MAV_CMD_DO_SET_MODE =>
            {
                Some((d.param2, d.param3))
            }
            _ => None,
        })
        .collect()
}

fn airborne(mode: Px4Mode) -> FcuView {
    let mut v = view_at(1.0, false, true, mode.custom_mode());
    v.mode = mode;
    v.in_air = true;
    v
}

#[test]
fn an_airborne_fcu_in_offboard_with_nobody_in_control_is_asked_to_hold_once() {
    let mut c = companion(Config::embedded());
    let v = airborne(Px4Mode::Offboard);
    let out = tick(&mut c, &v, 1.0);
    assert_eq!(set_modes(&out), vec![(4.0, 3.0)], "PX4's AUTO.LOITER");
    assert!(
        texts(&out).iter().any(|t| t.contains("hold asked")),
        "{:?}",
        texts(&out)
    );
    assert_eq!(c.state(), State::Idle);
    assert!(
        set_modes(&tick(&mut c, &v, 1.01)).is_empty(),
        "not every tick"
    );
    // Still in OFFBOARD a second later (the request lost): asked again,
    // without a second announcement.
    let mut later = v.clone();
    for s in later.seen.values_mut() {
        s.last = 2.05;
    }
    let out = tick(&mut c, &later, 2.05);
    assert_eq!(set_modes(&out), vec![(4.0, 3.0)]);
    // (The test's 1 s jump is reported as the companion's own stall.)
    assert!(
        !texts(&out).iter().any(|t| t.contains("hold asked")),
        "{:?}",
        texts(&out)
    );
    // Landed and disarmed, then airborne again: a new adoption.
    tick(&mut c, &view_at(2.0, true, false, 0), 2.0);
    let v = airborne(Px4Mode::Offboard);
    let mut v2 = v.clone();
    for s in v2.seen.values_mut() {
        s.last = 3.0;
    }
    assert_eq!(set_modes(&tick(&mut c, &v2, 3.0)), vec![(4.0, 3.0)]);
}

#[test]
fn an_airborne_fcu_in_its_own_mode_is_left_to_it_and_reported() {
    let mut c = companion(Config::embedded());
    let out = tick(&mut c, &airborne(Px4Mode::AutoLoiter), 1.0);
    assert!(set_modes(&out).is_empty(), "{:?}", set_modes(&out));
    assert!(
        texts(&out)
            .iter()
            .any(|t| t.contains("airborne in AUTO.LOITER") && t.contains("NAV_LAND")),
        "{:?}",
        texts(&out)
    );
}

#[test]
fn a_vehicle_on_the_ground_or_armed_only_is_not_adopted() {
    let mut c = companion(Config::embedded());
    for v in [
        view_at(1.0, true, false, Px4Mode::Offboard.custom_mode()),
        view_at(1.0, true, true, Px4Mode::Offboard.custom_mode()),
    ] {
        let out = tick(&mut c, &v, 1.0);
        assert!(set_modes(&out).is_empty());
        assert!(!texts(&out).iter().any(|t| t.contains("airborne")));
    }
}

#[test]
fn stopping_asks_for_the_failsafe_actions_mode_in_the_air_and_landing_on_the_ground() {
    use crate::config::Profile;
    use crate::flight::session::FcuRequest;
    for (action, want) in [(0, (4.0, 3.0)), (1, (4.0, 6.0))] {
        let mut cfg = Config::embedded();
        cfg.daemon.failsafe_action = action;
        let c = companion(cfg);
        let Some(FcuRequest::SetMode(m)) = c.leave_request(&airborne(Px4Mode::Offboard)) else {
            panic!("action {action}: nothing asked")
        };
        assert_eq!((m.main, m.sub), want, "action {action}");
        // Already in a mode of its own, or disarmed: nothing to ask.
        assert_eq!(c.leave_request(&airborne(Px4Mode::AutoLoiter)), None);
        let disarmed = view_at(1.0, true, false, Px4Mode::Offboard.custom_mode());
        assert_eq!(c.leave_request(&disarmed), None);
        // Armed on the ground in OFFBOARD (the take-off's ground phase, the
        // thrust ramped): the landing mode, which takes the thrust off.
        let ground = view_at(1.0, true, true, Px4Mode::Offboard.custom_mode());
        assert_eq!(
            c.leave_request(&ground),
            Some(FcuRequest::SetMode(crate::flight::profile::land(
                Profile::Px4
            )))
        );
    }
}

#[test]
fn an_fcu_refusing_our_request_is_reported_with_its_own_reason_once() {
    use crate::mav::dialect::{MavCmd, MavResult};
    let mut c = companion(Config::embedded());
    let mut v = view_at(1.0, true, false, 0);
    tick(&mut c, &v, 1.0);
    let ack = |v: &mut FcuView, cmd, result, at| {
        v.acks += 1;
        let n = v.acks;
        v.recent_acks.push_back((n, cmd, result, at));
    };
    // ArduCopter: why in a STATUSTEXT just before the FAILED.
    v.last_text = Some(("Arm: LAND mode not armable".into(), 1.05));
    ack(
        &mut v,
        MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
        MavResult::MAV_RESULT_FAILED,
        1.06,
    );
    let out = tick(&mut c, &v, 1.1);
    assert_eq!(
        texts(&out),
        vec!["FCU refused ARM: Arm: LAND mode not armable".to_string()]
    );
    // Once per answer.
    assert!(!texts(&tick(&mut c, &v, 1.2))
        .iter()
        .any(|t| t.starts_with("FCU refused")));
    // A burst: the refusal among accepted ones is not lost; an old text is
    // not its reason.
    for (cmd, r) in [
        (
            MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL,
            MavResult::MAV_RESULT_ACCEPTED,
        ),
        (
            MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL,
            MavResult::MAV_RESULT_DENIED,
        ),
        (
            MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL,
            MavResult::MAV_RESULT_ACCEPTED,
        ),
    ] {
        ack(&mut v, cmd, r, 5.0);
    }
    let refused: Vec<String> = texts(&tick(&mut c, &v, 5.1))
        .into_iter()
        .filter(|t| t.starts_with("FCU refused"))
        .collect();
    assert_eq!(refused, vec!["FCU refused INTERVAL: DENIED".to_string()]);
}
