//! The IK tracker on the paper's validation cases (Fig. 5): the helix and the
//! same helix ten times faster.

use aeromanip::config::{Config, TrackerMethod};
use aeromanip::dry_run::{run_tracker, FlightLimits};
use aeromanip::kinematics::{arm_force_on_body, constraint_residuals, specific_thrust, Q8};
use aeromanip::tracker::TrackerParams;
use aeromanip::trajectory::{parse_trajectory, Trajectory};

fn helix(speed: f64) -> Trajectory {
    parse_trajectory(
        include_str!("../config/trajectories/helix.toml"),
        "helix.toml",
    )
    .unwrap()
    .with_speed(speed)
}

fn setup(method: TrackerMethod) -> (TrackerParams, FlightLimits) {
    let c = Config::embedded();
    let mut p = TrackerParams::from_config(&c);
    p.method = method;
    (
        p,
        FlightLimits {
            max_tilt: c.limits.max_tilt,
            max_thrust: 4.0 * c.vehicle.max_rotor_thrust,
        },
    )
}

#[test]
fn exact_method_tracks_the_helix_and_its_fk_is_the_reference() {
    let (p, lim) = setup(TrackerMethod::Exact);
    let mut max_jump: f64 = 0.0;
    let mut prev: Option<Q8> = None;
    let s = run_tracker(&helix(1.0), &p, &lim, |_, _, pt| {
        if let Some(q) = prev {
            max_jump = max_jump.max((pt.q - q).amax());
        }
        prev = Some(pt.q);
    });
    assert!(s.ok(), "{s:?}");
    assert_eq!(s.steps, 60_001);
    assert!(s.max_position_error < 1e-9, "{}", s.max_position_error);
    assert!(
        s.max_orientation_error < 1e-9,
        "{}",
        s.max_orientation_error
    );
    // The one-step lag leaves the constraints off by the quasi-static error only.
    assert!(
        s.max_residual[0] < 1e-3 && s.max_residual[1] < 1e-3,
        "{:?}",
        s.max_residual
    );
    assert!(s.rms_residual[1] < 5e-5, "{:?}", s.rms_residual);
    // Continuity: no root switch or wrap between steps.
    assert!(max_jump < 1e-3, "largest step change in q {max_jump}");
}

#[test]
fn exact_method_tracks_the_ten_times_faster_helix() {
    let (p, lim) = setup(TrackerMethod::Exact);
    let s = run_tracker(&helix(10.0), &p, &lim, |_, _, _| {});
    assert!(s.ok(), "{s:?}");
    assert_eq!(s.steps, 6_001);
    assert!(s.max_position_error < 1e-9 && s.max_orientation_error < 1e-9);
    assert!(
        s.max_tilt > 0.3 && s.max_tilt < lim.max_tilt,
        "{}",
        s.max_tilt
    );
    assert!(
        s.max_residual[1] < 1.0 && s.rms_residual[1] < 0.15,
        "{:?} {:?}",
        s.max_residual,
        s.rms_residual
    );
}

/// The residual reported per step is (23)–(24) evaluated on the output
/// (q, q̇, q̈) itself, recomputed here from scratch.
#[test]
fn reported_residuals_are_those_of_the_output() {
    let (p, lim) = setup(TrackerMethod::Exact);
    let mut checked = 0;
    run_tracker(&helix(10.0), &p, &lim, |_, _, pt| {
        let fa = arm_force_on_body(&p.geometry, &p.arm_mass, &pt.q, &pt.qd, &pt.qdd, p.gravity);
        let f = specific_thrust(
            &nalgebra::Vector3::new(pt.qdd[0], pt.qdd[1], pt.qdd[2]),
            &fa,
            p.body_mass,
            p.gravity,
        );
        let r = constraint_residuals(&f, pt.q[3], pt.q[4], pt.q[5]);
        assert!((r[0] - pt.residual[0]).abs() < 1e-12 && (r[1] - pt.residual[1]).abs() < 1e-12);
        checked += 1;
    });
    assert_eq!(checked, 6_001);
}

/// Fig. 4 as printed feeds σb's own second difference back through the arm's
/// lever ℓ; for roll ℓ = L0 and the loop gain is L0/(g(1 + m_arm/m)Δt²) ≈ 2600
/// per step at Δt = 1 ms (pitch's lever is larger), so it diverges within a
/// handful of steps. This pins that finding on the roll.
#[test]
fn the_printed_algorithm_diverges_at_one_millisecond() {
    let (p, lim) = setup(TrackerMethod::Paper);
    let mut sigma = Vec::new();
    let s = run_tracker(&helix(1.0), &p, &lim, |_, _, pt| sigma.push(pt.q[5].abs()));
    let f = s.failure.expect("the printed algorithm must fail at 1 ms");
    assert!(f.step < 20, "{f:?}");
    // Growth per step of the same order as L0/(g Δt²).
    let g = sigma[sigma.len() - 1] / sigma[sigma.len() - 2];
    assert!(g > 300.0, "growth {g}, sigma {sigma:?}");
}
