//! The exact planner on the paper's helix at 1× and 5×: the constraints
//! (23)–(24) hold to rounding at every sample, recomputed here from the
//! plan's q alone, and the body tilts before the end-effector moves; and
//! the highest speed factor it finds inside the limits.

use aeromanip::config::Config;
use aeromanip::kinematics::{arm_force_on_body, constraint_residuals, fk, specific_thrust, Q8};
use aeromanip::planner::{plan, PlanOptions};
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

/// The worst residual of (23)–(24), as printed, from q by central
/// differences: nothing of the planner's own bookkeeping is used.
fn recomputed_residual(p: &TrackerParams, qs: &[Q8]) -> f64 {
    let dt = p.dt;
    let mut worst: f64 = 0.0;
    for k in 1..qs.len() - 1 {
        let qd = (qs[k + 1] - qs[k - 1]) / (2.0 * dt);
        let qdd = (qs[k + 1] - 2.0 * qs[k] + qs[k - 1]) / (dt * dt);
        let f_arm = arm_force_on_body(&p.geometry, &p.arm_mass, &qs[k], &qd, &qdd, p.gravity);
        let f = specific_thrust(
            &nalgebra::Vector3::new(qdd[0], qdd[1], qdd[2]),
            &f_arm,
            p.body_mass,
            p.gravity,
        );
        let r = constraint_residuals(&f, qs[k][3], qs[k][4], qs[k][5]);
        worst = worst.max(r[0].abs()).max(r[1].abs());
    }
    worst
}

#[test]
fn the_helix_plans_exactly_at_one_five_and_ten_times_speed() {
    let p = TrackerParams::from_config(&Config::embedded());
    for speed in [1.0, 5.0, 10.0] {
        let traj = helix(speed);
        let plan = plan(&traj, &p, &PlanOptions::default()).unwrap();
        let qs: Vec<Q8> = plan.points.iter().map(|x| x.q).collect();
        let worst = recomputed_residual(&p, &qs);
        assert!(
            worst < 1e-8 && plan.max_residual < 1e-8,
            "{speed}x: residual {worst:.3e} ({:.3e}) after {} iterations",
            plan.max_residual,
            plan.iterations
        );
        // Newton from level, quadratically: no continuation needed (with a
        // spoilt Jacobian it stalled past 7×).
        assert!(
            plan.iterations <= 8,
            "{speed}x: {} iterations",
            plan.iterations
        );
        // FK of every q is the reference (the IK is exact at each sample).
        for (k, &t) in plan.t.iter().enumerate().step_by(97) {
            let r = traj.sample(t.clamp(0.0, traj.duration()));
            let pose = fk(&p.geometry, &qs[k]);
            assert!((pose.p - r.p).amax() < 1e-9, "{speed}x at {t}");
        }
        // The body starts tilting before the end-effector moves: the
        // bounded solution is non-causal.
        let k0 = plan.t.iter().position(|&t| t >= 0.0).unwrap();
        let before = qs[k0 - 20][4].abs() + qs[k0 - 20][5].abs();
        if speed > 1.0 {
            assert!(
                before > 1e-6,
                "{speed}x: no tilt 20 ms before the start: {before:.3e}"
            );
        }
        eprintln!(
            "{speed}x: residual {worst:.2e} in {} Newton iterations",
            plan.iterations
        );
    }
}

#[test]
fn the_highest_speed_is_set_by_the_tilt_limit_and_its_plan_is_exact() {
    let c = Config::embedded();
    let p = TrackerParams::from_config(&c);
    let limits = aeromanip::dry_run::FlightLimits {
        max_tilt: c.limits.max_tilt,
        max_thrust: 4.0 * c.vehicle.max_rotor_thrust,
    };
    let (speed, plan) =
        aeromanip::planner::highest_speed(&helix(1.0), &p, &PlanOptions::default(), &limits, 20.0)
            .expect("1x plans");
    let qs: Vec<Q8> = plan.points.iter().map(|x| x.q).collect();
    assert!(recomputed_residual(&p, &qs) < 1e-8);
    assert!(aeromanip::planner::within(&plan, &p, &limits));
    let tilt = aeromanip::planner::max_tilt(&plan);
    assert!(speed > 10.0 && speed < 13.0, "{speed}");
    // The limit, not the solver, ends the search: the last plan's tilt is
    // within a degree of it (four halvings of a 15 % step).
    assert!(limits.max_tilt - tilt < 1f64.to_radians(), "tilt {tilt}");
    eprintln!(
        "highest speed {speed:.2}x, tilt {:.1} deg",
        tilt.to_degrees()
    );
}
