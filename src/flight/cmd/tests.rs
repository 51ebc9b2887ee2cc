//! Each command against the pure companion: no sockets, no clock.

use super::*;
use crate::config::{Config, Profile};
use crate::flight::testing::{companion, texts, view_at};
use crate::mav::dialect::{MavAutopilot, MavProtocolCapability};
use crate::mav::MavMessage;
use crate::supervisor::State;

fn long(command: MavCmd, p: [f32; 7]) -> COMMAND_LONG_DATA {
    COMMAND_LONG_DATA {
        param1: p[0],
        param2: p[1],
        param3: p[2],
        param4: p[3],
        param5: p[4],
        param6: p[5],
        param7: p[6],
        command,
        target_system: 1,
        target_component: 191,
        confirmation: 0,
    }
}

/// Run one command at t = 1 s with the FCU as `view_at` makes it.
fn run(c: &mut Companion, cmd: MavCmd, p: [f32; 7], landed: bool, armed: bool) -> (Reply, Outbox) {
    run_with(c, cmd, p, &view_at(1.0, landed, armed, 0))
}

/// Run one command at t = 1 s with the FCU as `v` says.
fn run_with(c: &mut Companion, cmd: MavCmd, p: [f32; 7], v: &FcuView) -> (Reply, Outbox) {
    let status = c.observe(v, 1.0, true);
    let now = Now {
        t: 1.0,
        status,
        view: v,
        time_boot_ms: 1000,
        timing: LoopTiming::default(),
    };
    let mut out = Outbox::default();
    let r = c.command(&long(cmd, p), &now, &mut out);
    (r, out)
}

const P0: [f32; 7] = [0.0; 7];

#[test]
fn takeoff_waits_for_the_streams_the_loops_need() {
    let mut c = companion(Config::embedded());
    let mut v = view_at(1.0, true, false, 0);
    v.seen.get_mut(&32).unwrap().rate = 12.0;
    let (r, out) = run_with(&mut c, MavCmd::MAV_CMD_NAV_TAKEOFF, P0, &v);
    assert_eq!(r.result, MavResult::MAV_RESULT_TEMPORARILY_REJECTED);
    assert_eq!(
        texts(&out),
        vec!["NAV_TAKEOFF rejected: LOCAL_POSITION 12 Hz < 50"]
    );
    assert_eq!(c.state(), crate::supervisor::State::Idle);
}

#[test]
fn takeoff_waits_for_a_fresh_position_and_a_known_landed_state() {
    let mut c = companion(Config::embedded());
    // ArduCopter before its EKF has an origin: no LOCAL_POSITION_NED yet.
    let mut v = view_at(1.0, true, false, 0);
    v.seen.remove(&32);
    let (r, out) = run_with(&mut c, MavCmd::MAV_CMD_NAV_TAKEOFF, P0, &v);
    assert_eq!(r.result, MavResult::MAV_RESULT_TEMPORARILY_REJECTED);
    assert_eq!(
        texts(&out),
        vec!["NAV_TAKEOFF rejected: no position (never)"]
    );
    // A position that stopped half a second ago.
    let mut v = view_at(1.0, true, false, 0);
    v.seen.get_mut(&32).unwrap().last = 0.5;
    let (r, out) = run_with(&mut c, MavCmd::MAV_CMD_NAV_TAKEOFF, P0, &v);
    assert_eq!(r.result, MavResult::MAV_RESULT_TEMPORARILY_REJECTED);
    assert_eq!(
        texts(&out),
        vec!["NAV_TAKEOFF rejected: no position (0.5 s old)"]
    );
    // No EXTENDED_SYS_STATE (ArduCopter streams it only when asked).
    let mut v = view_at(1.0, true, false, 0);
    v.seen.remove(&245);
    let (r, out) = run_with(&mut c, MavCmd::MAV_CMD_NAV_TAKEOFF, P0, &v);
    assert_eq!(r.result, MavResult::MAV_RESULT_TEMPORARILY_REJECTED);
    assert!(
        texts(&out)[0].contains("landed state unknown"),
        "{:?}",
        texts(&out)
    );
    assert_eq!(c.state(), State::Idle);
}

#[test]
fn takeoff_is_denied_when_the_autopilot_is_not_the_profiles() {
    // Profile px4 against ArduCopter: OFFBOARD's numbers are its RTL.
    let mut c = companion(Config::embedded());
    let mut v = view_at(1.0, true, false, 0);
    v.autopilot = Some(MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA);
    let mut out = Outbox::default();
    let k = crate::flight::Tick {
        t: 1.0,
        dt: 0.004,
        now: 1.0,
        fresh: false,
    };
    let st = c.observe(&v, 1.0, true);
    c.tick(&k, &v, &st, &mut out);
    assert!(
        texts(&out).contains(&"FCU is ArduPilot, profile px4: set [daemon] profile = \"ardupilot\" (--profile ardupilot)".to_string()),
        "{:?}",
        texts(&out)
    );
    let (r, out) = run_with(&mut c, MavCmd::MAV_CMD_NAV_TAKEOFF, P0, &v);
    assert_eq!(r.result, MavResult::MAV_RESULT_DENIED);
    assert_eq!(
        texts(&out),
        vec!["NAV_TAKEOFF denied: FCU is ArduPilot, profile px4: set [daemon] profile = \"ardupilot\" (--profile ardupilot)"]
    );
}

#[test]
fn ardupilot_takeoff_waits_for_guid_options_and_the_daemon_sets_bit_3() {
    let mut cfg = Config::embedded();
    cfg.daemon.profile = Profile::Ardupilot;
    let mut c = companion(cfg);
    let mut v = view_at(1.0, true, false, 0);
    v.autopilot = Some(MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA);
    let tick = |c: &mut Companion, v: &FcuView, t: f64| {
        let mut out = Outbox::default();
        let st = c.observe(v, t, true);
        c.tick(
            &crate::flight::Tick {
                t,
                dt: 0.004,
                now: t,
                fresh: false,
            },
            v,
            &st,
            &mut out,
        );
        out
    };
    let out = tick(&mut c, &v, 1.0);
    assert!(out
        .to_fcu
        .iter()
        .any(|m| matches!(m, MavMessage::PARAM_REQUEST_READ(r)
        if r.param_id.to_str().unwrap() == "GUID_OPTIONS")));
    let (r, out) = run_with(&mut c, MavCmd::MAV_CMD_NAV_TAKEOFF, P0, &v);
    assert_eq!(r.result, MavResult::MAV_RESULT_TEMPORARILY_REJECTED);
    assert_eq!(
        texts(&out),
        vec!["NAV_TAKEOFF rejected: GUID_OPTIONS not read yet"]
    );
    // Stock 0: set to 8, and still no take-off until the FCU confirms.
    v.params.insert("GUID_OPTIONS".into(), (0.0, 1.05));
    let out = tick(&mut c, &v, 1.1);
    let set: Vec<f32> = out
        .to_fcu
        .iter()
        .filter_map(|m| match m {
            MavMessage::PARAM_SET(p) if p.param_id.to_str().unwrap() == "GUID_OPTIONS" => {
                Some(p.param_value)
            }
            _ => None,
        })
        .collect();
    assert_eq!(set, vec![8.0]);
    let (r, _) = run_with(&mut c, MavCmd::MAV_CMD_NAV_TAKEOFF, P0, &v);
    assert_eq!(r.result, MavResult::MAV_RESULT_TEMPORARILY_REJECTED);
    v.params.insert("GUID_OPTIONS".into(), (8.0, 1.15));
    tick(&mut c, &v, 1.2);
    let (r, _) = run_with(&mut c, MavCmd::MAV_CMD_NAV_TAKEOFF, P0, &v);
    assert_eq!(r.result, MavResult::MAV_RESULT_IN_PROGRESS);
    // With set_fcu_params = false the daemon only refuses.
    let mut cfg = Config::embedded();
    cfg.daemon.profile = Profile::Ardupilot;
    cfg.daemon.set_fcu_params = false;
    let mut c = companion(cfg);
    let mut v = view_at(1.0, true, false, 0);
    v.autopilot = Some(MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA);
    tick(&mut c, &v, 1.0);
    v.params.insert("GUID_OPTIONS".into(), (0.0, 1.05));
    let out = tick(&mut c, &v, 1.1);
    assert!(!out
        .to_fcu
        .iter()
        .any(|m| matches!(m, MavMessage::PARAM_SET(_))));
    let (r, out) = run_with(&mut c, MavCmd::MAV_CMD_NAV_TAKEOFF, P0, &v);
    assert_eq!(r.result, MavResult::MAV_RESULT_TEMPORARILY_REJECTED);
    assert!(
        texts(&out)[0].contains("GUID_OPTIONS=0 bit 3 unset"),
        "{:?}",
        texts(&out)
    );
}

#[test]
fn takeoff_needs_the_fcu_on_the_ground_and_answers_in_progress() {
    let mut c = companion(Config::embedded());
    let (r, out) = run(&mut c, MavCmd::MAV_CMD_NAV_TAKEOFF, P0, false, false);
    assert_eq!(r.result, MavResult::MAV_RESULT_DENIED);
    assert!(
        texts(&out)[0].contains("FCU reports not landed"),
        "{:?}",
        texts(&out)
    );
    let (r, out) = run(&mut c, MavCmd::MAV_CMD_NAV_TAKEOFF, P0, true, false);
    assert_eq!(r.result, MavResult::MAV_RESULT_IN_PROGRESS);
    assert_eq!(c.state(), State::TakingOff);
    assert_eq!(texts(&out), vec!["IDLE -> TAKING_OFF: takeoff command"]);
    // Not twice.
    let (r, _) = run(&mut c, MavCmd::MAV_CMD_NAV_TAKEOFF, P0, true, false);
    assert_eq!(r.result, MavResult::MAV_RESULT_DENIED);
}

#[test]
fn landing_asks_for_the_landing_mode_of_the_fcus_own_profile() {
    for (profile, main, sub) in [(Profile::Px4, 4.0, 6.0), (Profile::Ardupilot, 9.0, 0.0)] {
        let mut cfg = Config::embedded();
        cfg.daemon.profile = profile;
        let mut c = companion(cfg);
        let (r, _) = run(&mut c, MavCmd::MAV_CMD_NAV_LAND, P0, true, false);
        assert_eq!(
            r.result,
            MavResult::MAV_RESULT_DENIED,
            "already on the ground"
        );
        run(&mut c, MavCmd::MAV_CMD_NAV_TAKEOFF, P0, true, false);
        let (r, out) = run(&mut c, MavCmd::MAV_CMD_NAV_LAND, P0, false, true);
        assert_eq!(r.result, MavResult::MAV_RESULT_IN_PROGRESS);
        let modes: Vec<(f32, f32)> = out
            .to_fcu
            .iter()
            .filter_map(|m| match m {
                MavMessage::COMMAND_LONG(d) if d.command == MavCmd::MAV_CMD_DO_SET_MODE => {
                    Some((d.param2, d.param3))
                }
                _ => None,
            })
            .collect();
        assert_eq!(modes, vec![(main, sub)], "{profile:?}");
    }
}

#[test]
fn mission_and_pause_refuse_out_of_order() {
    let mut c = companion(Config::embedded());
    let (r, out) = run(&mut c, MavCmd::MAV_CMD_MISSION_START, P0, true, false);
    assert_eq!(r.result, MavResult::MAV_RESULT_DENIED);
    assert!(texts(&out)[0].starts_with("MISSION_START denied: take off first"));
    let (r, _) = run(&mut c, MavCmd::MAV_CMD_DO_PAUSE_CONTINUE, P0, true, false);
    assert_eq!(r.result, MavResult::MAV_RESULT_DENIED);
    let (r, _) = run(
        &mut c,
        MavCmd::MAV_CMD_DO_PAUSE_CONTINUE,
        [1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
        true,
        false,
    );
    assert_eq!(r.result, MavResult::MAV_RESULT_DENIED);
}

#[test]
fn set_servo_checks_channel_travel_and_the_ground() {
    let cfg = Config::embedded();
    let j1 = cfg.servos.joint1.clone();
    let mut c = companion(cfg.clone());
    let p = |ch: f32, us: f32| [ch, us, 0.0, 0.0, 0.0, 0.0, 0.0];
    let (r, _) = run(
        &mut c,
        MavCmd::MAV_CMD_DO_SET_SERVO,
        p(40.0, 1500.0),
        true,
        false,
    );
    assert_eq!(r.result, MavResult::MAV_RESULT_DENIED);
    let (r, _) = run(
        &mut c,
        MavCmd::MAV_CMD_DO_SET_SERVO,
        p(1.5, 1500.0),
        true,
        false,
    );
    assert_eq!(r.result, MavResult::MAV_RESULT_DENIED);
    let ch = f32::from(j1.channel);
    let (r, _) = run(
        &mut c,
        MavCmd::MAV_CMD_DO_SET_SERVO,
        p(ch, (j1.travel_us[1] + 10.0) as f32),
        true,
        false,
    );
    assert_eq!(r.result, MavResult::MAV_RESULT_DENIED);
    let us = 0.5 * (j1.travel_us[0] + j1.travel_us[1]);
    let (r, _) = run(
        &mut c,
        MavCmd::MAV_CMD_DO_SET_SERVO,
        p(ch, us as f32),
        true,
        false,
    );
    assert_eq!(r.result, MavResult::MAV_RESULT_ACCEPTED);
    assert!((c.joints_ref[0] - j1.angle_for(us)).abs() < 1e-9);
    // Armed (a pilot flying): the joints are not ours to move.
    let (r, out) = run(
        &mut c,
        MavCmd::MAV_CMD_DO_SET_SERVO,
        p(ch, us as f32),
        false,
        true,
    );
    assert_eq!(r.result, MavResult::MAV_RESULT_DENIED);
    assert!(
        texts(&out)[0].contains("joints by hand"),
        "{:?}",
        texts(&out)
    );
    let g = &cfg.servos.gripper;
    let (r, _) = run(
        &mut c,
        MavCmd::MAV_CMD_DO_SET_SERVO,
        p(f32::from(g.channel), g.open_us as f32),
        false,
        true,
    );
    assert_eq!(r.result, MavResult::MAV_RESULT_ACCEPTED);
}

#[test]
fn user_1_lists_selects_through_the_parameter_and_refuses_unknown_indices() {
    let mut c = companion(Config::embedded());
    let p = |i: f32| [i, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0];
    let (r, out) = run(&mut c, MavCmd::MAV_CMD_USER_1, p(-1.0), true, false);
    assert_eq!(r.result, MavResult::MAV_RESULT_ACCEPTED);
    let t = texts(&out);
    assert_eq!(t.len(), 2);
    assert!(
        t[0].starts_with("*traj 0: ") && t[1].starts_with(" traj 1: "),
        "{t:?}"
    );
    for bad in [2.0, 0.5, f32::NAN] {
        let (r, _) = run(&mut c, MavCmd::MAV_CMD_USER_1, p(bad), true, false);
        assert_eq!(r.result, MavResult::MAV_RESULT_DENIED, "{bad}");
    }
    let (r, _) = run(&mut c, MavCmd::MAV_CMD_USER_1, p(1.0), true, false);
    assert_eq!(r.result, MavResult::MAV_RESULT_IN_PROGRESS);
    assert_eq!(
        r.save,
        Some(ParamWrite {
            id: "TRAJ_INDEX",
            value: 1.0
        })
    );
}

#[test]
fn request_message_sends_what_exists_after_the_ack_and_refuses_the_rest() {
    let mut c = companion(Config::embedded());
    let p = |i: f32| [i, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0];
    let (r, out) = run(
        &mut c,
        MavCmd::MAV_CMD_REQUEST_MESSAGE,
        p(148.0),
        true,
        false,
    );
    assert_eq!(r.result, MavResult::MAV_RESULT_ACCEPTED);
    assert!(matches!(out.to_gcs[..], [MavMessage::AUTOPILOT_VERSION(_)]));
    let (r, out) = run(
        &mut c,
        MavCmd::MAV_CMD_REQUEST_MESSAGE,
        p(350.0),
        true,
        false,
    );
    assert_eq!(r.result, MavResult::MAV_RESULT_ACCEPTED);
    assert!(matches!(out.to_gcs[..], [MavMessage::DEBUG_FLOAT_ARRAY(_)]));
    // NaN is no message id (it used to read as HEARTBEAT, id 0); the
    // vehicle-state messages the companion no longer sends are refused.
    for bad in [f32::NAN, 9999.0, 148.5, -3.0, 331.0, 85.0] {
        let (r, _) = run(&mut c, MavCmd::MAV_CMD_REQUEST_MESSAGE, p(bad), true, false);
        assert_eq!(r.result, MavResult::MAV_RESULT_DENIED, "{bad}");
    }
}

#[test]
fn autopilot_version_says_the_parameter_encoding_of_the_vehicle() {
    use MavProtocolCapability as Cap;
    for (profile, has, hasnt) in [
        (
            Profile::Px4,
            Cap::MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE,
            Cap::MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST,
        ),
        (
            Profile::Ardupilot,
            Cap::MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST,
            Cap::MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE,
        ),
    ] {
        let mut cfg = Config::embedded();
        cfg.daemon.profile = profile;
        let mut c = companion(cfg);
        #[allow(deprecated)]
        let old = MavCmd::MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES;
        for (cmd, p1) in [(MavCmd::MAV_CMD_REQUEST_MESSAGE, 148.0), (old, 1.0)] {
            let (r, out) = run(&mut c, cmd, [p1, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0], true, false);
            assert_eq!(r.result, MavResult::MAV_RESULT_ACCEPTED, "{cmd:?}");
            let [MavMessage::AUTOPILOT_VERSION(v)] = &out.to_gcs[..] else {
                panic!("{:?}", out.to_gcs)
            };
            assert!(
                v.capabilities.contains(has) && !v.capabilities.contains(hasnt),
                "{profile:?}"
            );
        }
    }
}

/// A companion on the ground whose gripper was just closed (DO_GRIPPER grab).
fn grabbed() -> Companion {
    let mut c = companion(Config::embedded());
    let (r, _) = run(
        &mut c,
        MavCmd::MAV_CMD_DO_GRIPPER,
        [1.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0],
        true,
        false,
    );
    assert_eq!(r.result, MavResult::MAV_RESULT_ACCEPTED);
    c
}

#[test]
fn gripper_needs_the_servo_controller_and_unknown_commands_are_unsupported() {
    let mut c = grabbed();
    assert!(c.gripper_closed);
    let v = view_at(1.0, true, false, 0);
    let status = c.observe(&v, 1.0, false);
    let now = Now {
        t: 1.0,
        status,
        view: &v,
        time_boot_ms: 0,
        timing: LoopTiming::default(),
    };
    let mut out = Outbox::default();
    let r = c.command(&long(MavCmd::MAV_CMD_DO_GRIPPER, P0), &now, &mut out);
    assert_eq!(r.result, MavResult::MAV_RESULT_TEMPORARILY_REJECTED);
    assert!(c.gripper_closed, "a refused release changes nothing");
    let r = c.command(
        &long(MavCmd::MAV_CMD_DO_FLIGHTTERMINATION, P0),
        &now,
        &mut out,
    );
    assert_eq!(r.result, MavResult::MAV_RESULT_UNSUPPORTED);
}

#[test]
fn enumerated_parameters_that_are_not_one_of_their_values_are_denied_and_change_nothing() {
    // DO_GRIPPER's param2 NaN used to release and inf to grab;
    // DO_PAUSE_CONTINUE's param1 NaN used to resume.
    let mut c = grabbed();
    for bad in [f32::NAN, f32::INFINITY, f32::NEG_INFINITY, 0.5, 2.0, -1.0] {
        let (r, out) = run(
            &mut c,
            MavCmd::MAV_CMD_DO_GRIPPER,
            [1.0, bad, 0.0, 0.0, 0.0, 0.0, 0.0],
            true,
            false,
        );
        assert_eq!(r.result, MavResult::MAV_RESULT_DENIED, "{bad}");
        assert!(c.gripper_closed, "{bad} released the gripper");
        let t = texts(&out);
        assert!(
            t.iter()
                .any(|t| t.contains(&format!("param2 {bad}: not 0/1"))),
            "{t:?}"
        );
        let (r, out) = run(
            &mut c,
            MavCmd::MAV_CMD_DO_PAUSE_CONTINUE,
            [bad, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
            true,
            false,
        );
        assert_eq!(r.result, MavResult::MAV_RESULT_DENIED, "{bad}");
        assert!(texts(&out).iter().any(|t| t.contains("param1")), "{bad}");
    }
    assert_eq!(c.state(), State::Idle);
}

mod fuzz {
    //! Every command the companion handles, with any parameters (NaN, ±inf,
    //! huge, fractional), in any FCU state: answered, never a panic, and a
    //! parameter the command reads that is not a number never makes it act.
    use super::*;
    use proptest::prelude::*;

    fn weird() -> impl Strategy<Value = f32> {
        prop_oneof![
            Just(f32::NAN),
            Just(f32::INFINITY),
            Just(f32::NEG_INFINITY),
            Just(0.0f32),
            Just(1.0f32),
            Just(-1.0f32),
            Just(0.5f32),
            Just(1e30f32),
            Just(-1e30f32),
            -10.0f32..10.0,
            0.0f32..3000.0,
            any::<f32>(),
        ]
    }

    /// The parameters each command reads.
    fn read(c: MavCmd) -> &'static [usize] {
        match c {
            MavCmd::MAV_CMD_DO_GRIPPER => &[1],
            MavCmd::MAV_CMD_DO_PAUSE_CONTINUE | MavCmd::MAV_CMD_USER_1 => &[0],
            MavCmd::MAV_CMD_REQUEST_MESSAGE => &[0],
            MavCmd::MAV_CMD_DO_SET_SERVO => &[0, 1],
            _ => &[],
        }
    }

    proptest! {
        #![proptest_config(ProptestConfig {
            cases: 2000,
            rng_seed: proptest::test_runner::RngSeed::Fixed(20_261_220),
            failure_persistence: None,
            ..ProptestConfig::default()
        })]
        #[test]
        fn every_command_with_any_parameters_in_any_state_is_answered(
            which in 0..COMMANDS.len(),
            p in proptest::array::uniform7(weird()),
            landed in any::<bool>(),
            armed in any::<bool>(),
        ) {
            let cmd = COMMANDS[which].0;
            let mut c = companion(Config::embedded());
            let before = c.state();
            let (r, _) = run(&mut c, cmd, p, landed, armed);
            use MavResult::*;
            prop_assert!(matches!(
                r.result,
                MAV_RESULT_ACCEPTED
                    | MAV_RESULT_IN_PROGRESS
                    | MAV_RESULT_DENIED
                    | MAV_RESULT_TEMPORARILY_REJECTED
                    | MAV_RESULT_FAILED
            ), "{cmd:?} {p:?}: {:?}", r.result);
            if read(cmd).iter().any(|&i| !p[i].is_finite()) {
                prop_assert!(
                    !matches!(r.result, MAV_RESULT_ACCEPTED | MAV_RESULT_IN_PROGRESS),
                    "{cmd:?} acted on {p:?}"
                );
                prop_assert_eq!(c.state(), before);
            }
        }
    }
}
