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

/// The pulses of the joints' channels in a servo move.
fn joint_pulses(out: &Outbox, c: &Companion) -> [f64; 2] {
    let Some(crate::ssc32::Command::Move { moves, .. }) = &out.servo else {
        panic!("no servo move: {:?}", out.servo);
    };
    let s = &c.cfg.servos;
    [s.joint1.channel, s.joint2.channel].map(|ch| {
        f64::from(
            moves
                .iter()
                .find(|m| m.channel == ch)
                .expect("the joint's channel")
                .pulse_us,
        )
    })
}

#[test]
fn the_servos_are_told_their_sag_and_the_estimate_is_where_they_settle() {
    let cfg = Config::embedded();
    let sag = SagCompensation::from_config(&cfg);
    assert!(sag.enabled(), "the embedded vehicle compensates");
    let (j1, j2) = (cfg.servos.joint1.clone(), cfg.servos.joint2.clone());
    let mut c = companion(cfg.clone());
    let v = view_at(1.0, true, false, 0);
    let out = tick(&mut c, &v, 1.0);
    let target = c.joints_ref;
    let q = c.measurement(&v).q;
    let free = sag.deflection(&q, target, 0.0);
    let p = joint_pulses(&out, &c);
    // Pulses are whole µs: within half a µs of the target plus the sag.
    assert!(
        (p[0] - j1.pulse_for(target[0] + free[0])).abs() <= 0.5,
        "{p:?}"
    );
    assert!(
        (p[1] - j2.pulse_for(target[1] + free[1])).abs() <= 0.5,
        "{p:?}"
    );
    assert!(
        (p[0] - j1.pulse_for(target[0])).abs() > 2.0,
        "the sag moved joint 1: {p:?}"
    );
    let est = c.joints_estimate();
    assert!(
        (est[0] - target[0]).abs() < 1.0 / j1.us_per_rad,
        "{est:?} vs {target:?}"
    );
    // Holding the payload, joint 1 is told more (the payload's weight).
    c.gripper_closed = true;
    let mut p2 = p;
    for i in 1..=20 {
        let out = tick(&mut c, &v, 1.0 + 0.02 * i as f64);
        if out.servo.is_some() {
            p2 = joint_pulses(&out, &c);
        }
    }
    let held = sag.deflection(&q, target, 0.2);
    assert!(
        (p2[0] - j1.pulse_for(target[0] + held[0])).abs() <= 0.5,
        "{p2:?}"
    );
    assert!(held[0].abs() > free[0].abs());
    // Without a stiffness, the pulses are the targets'.
    let mut plain = cfg;
    plain.servos.joint1.stiffness_nm_per_rad = None;
    plain.servos.joint2.stiffness_nm_per_rad = None;
    let mut c = companion(plain);
    let out = tick(&mut c, &v, 1.0);
    let p = joint_pulses(&out, &c);
    assert!((p[0] - j1.pulse_for(c.joints_ref[0])).abs() <= 0.5, "{p:?}");
}

#[test]
fn planned_references_plan_every_trajectory_and_an_impossible_one_is_named() {
    let mut cfg = Config::embedded();
    cfg.ik.references = crate::config::References::Planned;
    let mut c = companion(cfg.clone());
    c.plan_trajectories().unwrap();
    assert!(c.plans.iter().all(Option::is_some));
    let plan = c.plan.clone().expect("the current trajectory's");
    assert!(plan.max_residual < 1e-8);
    // The plan covers the trajectory the companion follows.
    let tt = c.trajectory.duration() / 2.0;
    let p = plan.at(tt);
    let pose = crate::kinematics::fk(&cfg.arm_geometry(), &p.q);
    assert!((pose.p - c.trajectory.sample(tt).p).norm() < 1e-6);
    // The flight starts the plan's lead-in early and ends after its
    // run-out: the body tilts ahead of the end-effector.
    let lead = -plan.t[0];
    assert!(lead > 0.5, "{lead}");
    let tr = |from, to| crate::supervisor::Transition {
        from,
        to,
        why: "test".into(),
        at: 5.0,
    };
    c.on_transition(
        &tr(State::Hovering, State::Tracking),
        5.0,
        &mut Outbox::default(),
    );
    assert_eq!(c.follow.trajectory_time(5.0), Some(-lead));
    let run_out = plan.t.last().unwrap() - c.trajectory.duration();
    assert!(run_out > 0.5 && (c.plan_run_out() - run_out).abs() < 1e-12);
    // Forty times the helix asks for more than any tilt can give.
    let mut fast = crate::flight::testing::trajectories();
    fast[1] = fast[0].clone().with_speed(40.0);
    fast[1].name = "helix-40x".into();
    let mut c = Companion::new(cfg.clone(), fast.clone());
    let (name, e) = c.plan_trajectories().unwrap_err();
    assert_eq!(name, "helix-40x", "{e}");
    assert!(c.plans.iter().all(Option::is_none) && c.plan.is_none());
    // Ten times plans, tilted 28°: refused under a 20° limit, saying so.
    fast[1] = fast[0].clone().with_speed(10.0);
    fast[1].name = "helix-10x".into();
    let mut tight = cfg;
    tight.limits.max_tilt = 20f64.to_radians();
    let mut c = Companion::new(tight, fast);
    let (name, why) = c.plan_trajectories().unwrap_err();
    assert_eq!(name, "helix-10x");
    assert!(why.contains("limit 20.0°"), "{why}");
}

#[test]
fn the_observed_payload_is_the_weight_added_since_the_grab_within_the_rating() {
    let mut cfg = Config::embedded();
    cfg.servos.gripper.payload_source = crate::config::PayloadSource::Observer;
    let g = cfg.environment.gravity;
    let max = cfg.arm.max_payload;
    let mut c = companion(cfg);
    let ee = c.trajectory.sample(0.0);
    let fly_with = |c: &mut Companion, z: f64| {
        let mut dob = [0.0; 8];
        dob[2] = z;
        c.last_flown = Some(Flown { ee, dob });
    };
    fly_with(&mut c, 12.0);
    assert_eq!(c.payload(), 0.0, "open");
    c.gripper_closed = true;
    c.weight_at_grab = c.z_estimate();
    assert_eq!(c.payload(), 0.0, "nothing added yet");
    fly_with(&mut c, 12.0 + 0.15 * g);
    assert!((c.payload() - 0.15).abs() < 1e-12, "{}", c.payload());
    fly_with(&mut c, 12.0 + 5.0 * g);
    assert_eq!(c.payload(), max, "within the arm's rating");
    fly_with(&mut c, 11.0);
    assert_eq!(c.payload(), 0.0, "never negative");
    // The parameter, whatever the observer says.
    c.cfg.servos.gripper.payload_source = crate::config::PayloadSource::Parameter;
    assert_eq!(c.payload(), c.cfg.servos.gripper.payload_kg);
}

#[test]
fn the_link_is_any_frame_and_a_stalled_attitude_stream_is_said_to_be_that() {
    let mut c = companion(crate::config::Config::embedded());
    let timeout = c.cfg.daemon.link_timeout;
    let mut v = view_at(10.0, true, false, 0);
    // ATTITUDE stalls (a busy FCU, a loaded SITL); the rest keeps coming.
    v.seen.get_mut(&30).unwrap().last = 10.0 - 2.0 * timeout;
    let st = c.observe(&v, 10.0, true);
    assert!(st.fcu_link && !st.fcu_stream, "{st:?}");
    // Every frame silent (observed tick by tick: a jump in the companion's
    // own clock would be its own stall, counted from the resume): lost.
    let mut t = 10.0;
    while t < 10.0 + 2.0 * timeout {
        t += 0.004;
        c.observe(&v, t, true);
    }
    let st = c.observe(&v, t, true);
    assert!(!st.fcu_link, "{st:?}");
    // Only the heartbeat: heard, but nothing to fly on.
    let mut hb_only = view_at(20.0, true, false, 0);
    for (id, s) in hb_only.seen.iter_mut() {
        if *id != 0 {
            s.last = 20.0 - 2.0 * timeout;
        }
    }
    let mut c = companion(crate::config::Config::embedded());
    let mut t = 20.0 - 0.1;
    while t < 20.0 {
        t += 0.004;
        c.observe(&hb_only, t, true);
    }
    let st = c.observe(&hb_only, t, true);
    assert!(st.fcu_link && !st.fcu_stream, "{st:?}");
}

#[test]
fn an_fcu_that_dies_is_a_lost_link_even_when_its_last_attitude_came_first() {
    let mut c = companion(crate::config::Config::embedded());
    let timeout = c.cfg.daemon.link_timeout;
    let mut v = view_at(10.0, true, false, 0);
    // Its last ATTITUDE 5 ms before its last frame, then nothing.
    v.seen.get_mut(&30).unwrap().last = 10.0 - 0.005;
    let mut t = 10.0;
    while t < 10.0 + 2.0 * timeout {
        t += 0.004;
        let st = c.observe(&v, t, true);
        assert!(
            st.fcu_stream || !st.fcu_link,
            "stale before lost at {t}: {st:?}"
        );
    }
    assert!(!c.observe(&v, t, true).fcu_link);
}

#[test]
fn three_heartbeats_lost_with_the_streams_coming_is_not_a_lost_link_five_are() {
    let mut c = companion(crate::config::Config::embedded());
    let mut t = 10.0;
    for (gap, up) in [(3.1, true), (4.9, true), (5.05, false)] {
        let mut v = view_at(10.0 + gap, true, false, 0);
        v.seen.get_mut(&0).unwrap().last = 10.0;
        while t < 10.0 + gap {
            t += 0.004;
            c.observe(&v, t, true);
        }
        let st = c.observe(&v, 10.0 + gap, true);
        assert_eq!(st.fcu_link, up, "heartbeat {gap} s old: {st:?}");
    }
}

#[test]
fn an_fcu_reboot_is_said_once_and_its_streams_and_parameters_are_asked_for_again() {
    let mut c = companion(crate::config::Config::embedded());
    let param_reads = |out: &Outbox| {
        out.to_fcu
            .iter()
            .filter(|m| matches!(m, MavMessage::PARAM_REQUEST_READ(_)))
            .count()
    };
    let mut v = view_at(1.0, true, false, 0);
    let mut t = 1.0;
    let mut asked = 0;
    while t < 3.0 {
        asked += param_reads(&tick(&mut c, &v, t));
        t += 0.004;
        for s in v.seen.values_mut() {
            s.last = t;
        }
    }
    assert!(asked > 0, "the parameters are read at connect");
    c.telemetry_changed = false;
    // The view saw the FCU's clock go back (and forgot its parameters).
    v.reboots = 1;
    v.rebooted_at_ms = Some(8_000);
    let out = tick(&mut c, &v, t);
    let said: Vec<String> = texts(&out)
        .into_iter()
        .filter(|s| s.contains("FCU rebooted"))
        .collect();
    assert_eq!(
        said,
        vec!["FCU rebooted (was up 8 s): streams, params again".to_string()]
    );
    assert!(c.telemetry_changed, "the streams are asked for again");
    let mut again = param_reads(&out);
    for k in 1..500 {
        let out = tick(&mut c, &v, t + k as f64 * 0.004);
        assert!(
            !texts(&out).iter().any(|s| s.contains("FCU rebooted")),
            "said once"
        );
        again += param_reads(&out);
    }
    assert!(again > 0, "the parameters are read again");
}
