//! Validate a whole trajectory before anything flies: run the IK tracker over
//! it and check reachability, joint limits, the tilt limit and the available
//! thrust at every step; report the first offending time and why.

use crate::kinematics::{fk, idx};
use crate::rotation::rotation_angle_between;
use crate::tracker::{TrackPoint, Tracker, TrackerParams};
use crate::trajectory::{EeReference, Trajectory};
use serde::Serialize;

/// Limits checked beyond the IK's own (reachability, joint ranges).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FlightLimits {
    /// Largest body tilt (angle between body z and world z), rad.
    pub max_tilt: f64,
    /// Largest total rotor thrust, N.
    pub max_thrust: f64,
}

/// What went wrong first.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Offence {
    pub time: f64,
    pub step: usize,
    pub reason: String,
}

/// Statistics of a tracker run.
#[derive(Debug, Clone, PartialEq, Serialize, Default)]
pub struct TrackSummary {
    pub steps: usize,
    /// |p_e(FK(q)) − p_e,r|, m.
    pub max_position_error: f64,
    /// Angle of R_rᵀ·R_e(FK(q)), rad.
    pub max_orientation_error: f64,
    /// Largest |residual| of (23) and (24).
    pub max_residual: [f64; 2],
    pub rms_residual: [f64; 2],
    /// Largest body tilt and total thrust seen, rad and N.
    pub max_tilt: f64,
    pub max_thrust: f64,
    /// First step where the tracker failed (it stops there).
    pub failure: Option<Offence>,
    /// First step where a flight limit was exceeded (tracking goes on).
    pub first_violation: Option<Offence>,
}

impl TrackSummary {
    /// Flyable: tracked to the end within every limit.
    pub fn ok(&self) -> bool {
        self.failure.is_none() && self.first_violation.is_none()
    }
}

/// Run the tracker over the whole trajectory at its step Δt, calling
/// `on_point` for every step.
pub fn run_tracker(
    traj: &Trajectory,
    params: &TrackerParams,
    limits: &FlightLimits,
    mut on_point: impl FnMut(f64, &EeReference, &TrackPoint),
) -> TrackSummary {
    let mut tracker = Tracker::new(params.clone());
    let n = steps_for(traj, params.dt);
    // T = m·|f| with m the body's own mass: f already carries Fm,q/m.
    let body_mass = params.body_mass;
    let mut s = TrackSummary::default();
    let mut sq = [0.0; 2];
    for i in 0..n {
        let t = i as f64 * params.dt;
        let r = traj.sample(t);
        let pt = match tracker.step(&r) {
            Ok(pt) => pt,
            Err(e) => {
                s.failure = Some(Offence {
                    time: t,
                    step: i,
                    reason: e.to_string(),
                });
                break;
            }
        };
        let pose = fk(&params.geometry, &pt.q);
        s.max_position_error = s.max_position_error.max((pose.p - r.p).norm());
        s.max_orientation_error = s
            .max_orientation_error
            .max(rotation_angle_between(&r.r, &pose.r));
        for ((max, sum), r) in s
            .max_residual
            .iter_mut()
            .zip(sq.iter_mut())
            .zip(pt.residual)
        {
            *max = max.max(r.abs());
            *sum += r * r;
        }
        let tilt = (pt.q[idx::THETA].cos() * pt.q[idx::PHI].cos())
            .clamp(-1.0, 1.0)
            .acos();
        let thrust = body_mass * pt.specific_thrust.norm();
        s.max_tilt = s.max_tilt.max(tilt);
        s.max_thrust = s.max_thrust.max(thrust);
        if s.first_violation.is_none() {
            let reason = if tilt > limits.max_tilt {
                Some(format!(
                    "body tilt {:.2} deg exceeds limits.max_tilt_deg {:.2}",
                    tilt.to_degrees(),
                    limits.max_tilt.to_degrees()
                ))
            } else if thrust > limits.max_thrust {
                Some(format!(
                    "total thrust {:.2} N exceeds the rotors' {:.2} N",
                    thrust, limits.max_thrust
                ))
            } else {
                None
            };
            if let Some(reason) = reason {
                s.first_violation = Some(Offence {
                    time: t,
                    step: i,
                    reason,
                });
            }
        }
        on_point(t, &r, &pt);
        s.steps += 1;
    }
    if s.steps > 0 {
        s.rms_residual = sq.map(|v| (v / s.steps as f64).sqrt());
    }
    s
}

/// Number of tracker steps covering [0, duration].
pub fn steps_for(traj: &Trajectory, dt: f64) -> usize {
    (traj.duration() / dt).round() as usize + 1
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::Config;
    use crate::trajectory::file::parse_trajectory;

    fn limits(c: &Config) -> FlightLimits {
        FlightLimits {
            max_tilt: c.limits.max_tilt,
            max_thrust: 4.0 * c.vehicle.max_rotor_thrust,
        }
    }

    #[test]
    fn a_move_beyond_the_joint_limits_is_reported_with_its_time() {
        let c = Config::embedded();
        // Ends at θ1 = 175 deg, past the 170 deg limit; the segment starts at 1 s.
        let text = "name='x'\nduration=3\n[position]\nkind='waypoints'\nstart=[0,0,1]\nsegments=[]\n\
                    [orientation]\nkind='waypoints'\nstart={hover_joints_deg=[60,20]}\nstart_time=1\n\
                    segments=[{to={hover_joints_deg=[175,20]}, duration=1.5}]\n";
        let tr = parse_trajectory(text, "x").unwrap();
        let p = TrackerParams::from_config(&c);
        let s = run_tracker(&tr, &p, &limits(&c), |_, _, _| {});
        let f = s.failure.expect("must fail");
        assert!(f.reason.contains("joint 1"), "{}", f.reason);
        assert!(f.time > 1.5 && f.time < 2.5, "{}", f.time);
    }

    #[test]
    fn a_tilt_beyond_the_limit_is_a_violation() {
        let c = Config::embedded();
        let mut lim = limits(&c);
        lim.max_tilt = 0.001;
        let tr = parse_trajectory(include_str!("../config/trajectories/helix.toml"), "h").unwrap();
        let s = run_tracker(
            &tr.with_speed(10.0),
            &TrackerParams::from_config(&c),
            &lim,
            |_, _, _| {},
        );
        assert!(s.failure.is_none());
        assert!(!s.ok());
        let v = s.first_violation.expect("tilt must be exceeded");
        assert!(v.reason.starts_with("body tilt"), "{}", v.reason);
    }
}
