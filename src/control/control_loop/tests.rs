//! One control step as one type, tested as PX4's PositionControlTest does:
//! every combination of valid and NaN inputs, saturation, a step response.

use super::*;
use crate::config::Config;
use crate::control::Measurement;
use crate::trajectory::parse_trajectory;

fn cfg() -> Config {
    Config::embedded()
}

fn helix() -> crate::trajectory::Trajectory {
    parse_trajectory(
        include_str!("../../../config/trajectories/helix_fixed.toml"),
        "helix_fixed.toml",
    )
    .unwrap()
}

/// The plan's hover at the trajectory's start, as a measurement.
fn at_start(kind: SetpointKind) -> (ControlLoop, EeReference, Measurement) {
    let c = cfg();
    let mut p = ControlLoopParams::for_fcu(&c, 1000.0);
    if kind == SetpointKind::Forces {
        p = ControlLoopParams::paper(&c, c.control.clone(), 1000.0, SigmaForm::Exact, true);
    }
    p.setpoint = kind;
    let ee = helix().sample(0.0).at_rest();
    let (_, q) = ControlLoop::plan_at_rest(&p.tracker, &ee).unwrap();
    let m = Measurement {
        q,
        qd: Q8::zeros(),
        accel: Vector3::zeros(),
    };
    (ControlLoop::new(p), ee, m)
}

fn finite(sp: &Setpoint) -> bool {
    match sp {
        Setpoint::Forces(u) => u.iter().all(|x| x.is_finite()),
        Setpoint::Rates {
            body_rates,
            throttle,
        } => body_rates.iter().all(|x| x.is_finite()) && throttle.is_finite(),
        Setpoint::Attitude { r, throttle } => {
            r.iter().all(|x| x.is_finite()) && throttle.is_finite()
        }
    }
}

#[test]
fn every_combination_of_nan_inputs_is_refused_and_never_reaches_the_setpoint() {
    for kind in [
        SetpointKind::Forces,
        SetpointKind::Rates,
        SetpointKind::Attitude,
    ] {
        for mask in 0u32..(1 << 9) {
            let (mut lp, mut ee, mut m) = at_start(kind);
            let nan = |bit: u32| mask & (1 << bit) != 0;
            if nan(0) {
                ee.p.y = f64::NAN;
            }
            if nan(1) {
                ee.v.x = f64::NAN;
            }
            if nan(2) {
                ee.a.z = f64::NAN;
            }
            if nan(3) {
                ee.r[(1, 2)] = f64::NAN;
            }
            if nan(4) {
                ee.w.z = f64::INFINITY;
            }
            if nan(5) {
                ee.wd.x = f64::NAN;
            }
            if nan(6) {
                m.q[4] = f64::NAN;
            }
            if nan(7) {
                m.qd[0] = f64::NAN;
            }
            if nan(8) {
                m.accel.y = f64::NEG_INFINITY;
            }
            let r = lp.step(1e-3, &ee, &m);
            match (&r, mask) {
                (Ok(o), 0) => assert!(finite(&o.setpoint), "{kind:?}: {o:?}"),
                (Err(LoopError::Reference { .. }), m) if m & 0x3f != 0 => {}
                (Err(LoopError::Control(ControlError::NotFinite { .. })), m) if m & 0x3f == 0 => {}
                _ => panic!("{kind:?} mask {mask:09b}: {r:?}"),
            }
            // A refused tick leaves the loop able to fly the next good one.
            let (_, ee, m) = at_start(kind);
            let next = lp.step(1e-3, &ee, &m).unwrap();
            assert!(finite(&next.setpoint));
        }
    }
}

#[test]
fn at_the_plans_hover_the_setpoint_is_the_weight_and_no_rotation() {
    let c = cfg();
    for kind in [
        SetpointKind::Forces,
        SetpointKind::Rates,
        SetpointKind::Attitude,
    ] {
        let (mut lp, ee, m) = at_start(kind);
        let o = lp.step(1e-3, &ee, &m).unwrap();
        assert!(!o.ik_fallback);
        let weight = c.environment.gravity * (c.vehicle.mass + c.arm.m0 + c.arm.m1 + c.arm.m2);
        match o.setpoint {
            Setpoint::Forces(u) => {
                let total: f64 = u[..4].iter().sum();
                // The arm's reaction tilts the thrust a little: within 2 %.
                assert!(
                    (total - weight).abs() < 0.02 * weight,
                    "{total} vs {weight}"
                );
            }
            Setpoint::Rates {
                body_rates,
                throttle,
            } => {
                assert!(body_rates.norm() < 0.02, "{body_rates:?}");
                assert!(throttle > 0.2 && throttle < 0.8, "{throttle}");
            }
            Setpoint::Attitude { r, throttle } => {
                // The attitude asked for is the measured one (within 0.5°).
                let now = crate::rotation::euler_zyx_to_matrix(m.q[3], m.q[4], m.q[5]);
                let a = crate::rotation::rotation_angle_between(&r, &now);
                assert!(a < 0.5f64.to_radians(), "{a}");
                assert!(throttle > 0.2 && throttle < 0.8);
            }
        }
    }
}

#[test]
fn a_large_error_saturates_rates_and_throttle_within_their_limits() {
    let mut c = cfg();
    c.daemon.max_body_rate = 0.05;
    let (_, mut ee, m) = at_start(SetpointKind::Rates);
    let mut lp = ControlLoop::new(ControlLoopParams::for_fcu(&c, 1000.0));
    ee.p += Vector3::new(5.0, -5.0, 3.0);
    let o = lp.step(1e-3, &ee, &m).unwrap();
    let Setpoint::Rates {
        body_rates,
        throttle,
    } = o.setpoint
    else {
        panic!()
    };
    let max = c.daemon.max_body_rate;
    assert!(
        body_rates.iter().all(|w| w.abs() <= max + 1e-12),
        "{body_rates:?}"
    );
    assert!(
        body_rates.iter().any(|w| (w.abs() - max).abs() < 1e-9),
        "not saturated: {body_rates:?}"
    );
    assert!((0.0..=1.0).contains(&throttle));
}

#[test]
fn a_vertical_step_of_ten_centimetres_settles_without_large_overshoot() {
    // The body moves only vertically, under the forces the mixer asks for,
    // with the arm and attitude held where the plan has them.
    let c = cfg();
    let (mut lp, ee0, mut m) = at_start(SetpointKind::Forces);
    let mut ee = ee0;
    ee.p.z += 0.10;
    let mass = c.vehicle.mass + c.arm.m0 + c.arm.m1 + c.arm.m2;
    let (dt, z0) = (1e-3, m.q[2]);
    let (mut z, mut v, mut peak) = (z0, 0.0, 0.0f64);
    for k in 0..6000 {
        m.q[2] = z;
        m.qd[2] = v;
        let o = lp.step(dt, &ee, &m).unwrap();
        let Setpoint::Forces(u) = o.setpoint else {
            panic!()
        };
        let tilt = m.q[4].cos() * m.q[5].cos();
        let a = u[..4].iter().sum::<f64>() * tilt / mass - c.environment.gravity;
        z += v * dt + 0.5 * a * dt * dt;
        v += a * dt;
        m.accel.z = a;
        peak = peak.max(z - z0);
        if k == 2999 {
            assert!((z - z0 - 0.10).abs() < 0.02, "after 3 s: {}", z - z0);
        }
    }
    assert!((z - z0 - 0.10).abs() < 0.002, "after 6 s: {}", z - z0);
    assert!(peak < 0.10 * 1.3, "overshoot: {peak}");
}

#[test]
fn a_planned_point_replaces_the_trackers_in_the_reference() {
    let (mut lp, ee, m) = at_start(SetpointKind::Rates);
    let (_, tracked) = lp
        .clone()
        .step(0.001, &ee, &m)
        .map(|o| (o.reference, o.plan))
        .unwrap();
    let mut planned = tracked;
    planned.qd[4] = 0.3;
    planned.qdd[4] = -2.0;
    planned.qdd[5] = 1.5;
    planned.qdd[0] = 0.7;
    let o = lp.step_planned(0.001, &ee, Some(&planned), &m).unwrap();
    assert_eq!(o.reference.sigma_d[0], 0.3);
    assert_eq!(o.reference.sigma_dd, [-2.0, 1.5]);
    assert_eq!(o.reference.zeta_dd[0], 0.7);
    assert_eq!(o.plan, planned);
    // And without one, the tracker's.
    let (mut lp, ee, m) = at_start(SetpointKind::Rates);
    let o = lp.step_planned(0.001, &ee, None, &m).unwrap();
    assert_eq!(o.plan, tracked);
}

#[test]
fn the_arm_is_solved_at_the_measured_attitude_when_asked() {
    use crate::config::ArmAttitude;
    use crate::kinematics::fk::fk;
    let (_, ee, mut m) = at_start(SetpointKind::Rates);
    // The body rolled 0.1 rad and pitched 0.05 rad away from what the loop
    // asks (σb,r stays near the plan's).
    m.q[idx::PHI] += 0.1;
    m.q[idx::THETA] += 0.05;
    let orientation_error = |arm: ArmAttitude| {
        let mut p = ControlLoopParams::for_fcu(&cfg(), 250.0);
        p.controller.gains.arm_attitude = arm;
        let geometry = p.tracker.geometry;
        let o = ControlLoop::new(p).step(0.004, &ee, &m).unwrap();
        let mut q = m.q;
        q[6] = o.joints()[0];
        q[7] = o.joints()[1];
        (fk(&geometry, &q).r - ee.r).amax()
    };
    // At the measured attitude the end-effector keeps its orientation (but
    // for the yaw the body has not yet turned to); at σb,r it turns with
    // the body.
    let (measured, reference) = (
        orientation_error(ArmAttitude::Measured),
        orientation_error(ArmAttitude::Reference),
    );
    eprintln!("EE orientation error: {measured:.5} (measured) against {reference:.5}");
    assert!(measured < 0.4 * reference, "{measured} {reference}");
}

#[test]
fn the_ik_takes_sigma_low_passed_at_its_bandwidth() {
    let s = [0.2, -0.1];
    // Unfiltered (the paper's Fig. 7): σb,r itself.
    assert_eq!(ik_sigma_next(Some([0.0, 0.0]), s, None, 0.004), s);
    assert_eq!(ik_sigma_next(None, s, Some(1.0), 0.004), s);
    // At 1 rad/s, one second of a held σb,r gets 1 − 1/e of the way.
    let mut at = [0.0, 0.0];
    for _ in 0..250 {
        at = ik_sigma_next(Some(at), s, Some(1.0), 0.004);
    }
    let k = 1.0 - (-1.0f64).exp();
    assert!(
        (at[0] - k * 0.2).abs() < 1e-9 && (at[1] + k * 0.1).abs() < 1e-9,
        "{at:?}"
    );
}
