//! What the control loop follows in each flight state: the take-off climb,
//! a held pose, the trajectory, or the path to a streamed target. It holds
//! no state machine of its own: the supervisor's transitions choose it
//! (`Companion::on_transition`).

use super::liftoff::Liftoff;
use crate::trajectory::live_target::TargetPath;
use crate::trajectory::{
    EeReference, OrientationPath, OrientationWaypoints, PositionPath, PositionWaypoints, Trajectory,
};
use nalgebra::{Rotation3, Vector3};

#[derive(Debug, Clone)]
pub enum Follow {
    /// Nothing to fly (on the ground, landing, failsafe).
    Nothing,
    /// The take-off's ground phase: level, thrust ramping, loops off.
    Ground(Liftoff),
    /// The climb to the trajectory's start; its clock starts at the first
    /// tick in control.
    Takeoff { path: Trajectory, t0: Option<f64> },
    /// One pose at rest (hover at the start or the end, pause).
    Hold { at: EeReference },
    /// The trajectory, started at t0.
    Track { t0: f64 },
    /// Towards (then at) a streamed end-effector target.
    Live { path: Box<TargetPath> },
}

impl Follow {
    /// The reference at t (None: nothing to follow).
    pub fn sample(&mut self, t: f64, trajectory: &Trajectory) -> Option<EeReference> {
        match self {
            Follow::Takeoff { path, t0 } => {
                let t0 = *t0.get_or_insert(t);
                Some(path.sample(t - t0))
            }
            Follow::Hold { at } => Some(*at),
            Follow::Track { t0 } => {
                // Before the start (a plan's lead-in) and after the end (its
                // run-out) the end-effector waits at rest.
                let tt = t - *t0;
                let r = trajectory.sample(tt);
                Some(if tt < 0.0 || tt > trajectory.duration() {
                    r.at_rest()
                } else {
                    r
                })
            }
            Follow::Live { path } => Some(path.sample(t)),
            Follow::Nothing | Follow::Ground(_) => None,
        }
    }

    pub fn takeoff_done(&self, t: f64) -> bool {
        matches!(self, Follow::Takeoff { path, t0: Some(t0) } if t - t0 >= path.duration())
    }

    /// Seconds into the trajectory, while tracking.
    pub fn trajectory_time(&self, t: f64) -> Option<f64> {
        match self {
            Follow::Track { t0 } => Some(t - t0),
            _ => None,
        }
    }

    /// How far the take-off is, percent: the ground phase 0..10, the climb
    /// 10..99 (None when not taking off).
    pub fn takeoff_percent(&self, t: f64) -> Option<u8> {
        match self {
            Follow::Takeoff { path, t0: Some(t0) } => {
                Some((10.0 + 90.0 * (t - t0) / path.duration()).clamp(10.0, 99.0) as u8)
            }
            Follow::Takeoff { .. } => Some(10),
            Follow::Ground(l) => Some(l.percent(t)),
            _ => None,
        }
    }
}

/// The quintic's peak speed over its mean speed: s(τ) = 10τ³ − 15τ⁴ + 6τ⁵
/// has s'(½) = 15/8.
const QUINTIC_PEAK_OVER_MEAN: f64 = 1.875;
/// The shortest climb, s.
const MIN_TAKEOFF: f64 = 3.0;

/// The yaw rate a take-off turns at, at most (peak), rad/s.
pub const TAKEOFF_YAW_RATE: f64 = 0.5;

/// The take-off climb: the end-effector from where it is now (the body at
/// `body_now`, turned `yaw_now` from the plan's start yaw, the arm as
/// planned for the start) to the trajectory's start, on quintics whose peak
/// speed is `speed` and peak yaw rate [`TAKEOFF_YAW_RATE`]: a vehicle left
/// at another heading (a crash left one at −0.515 rad) turns smoothly in
/// the climb instead of being asked for the whole turn at once.
/// `body_start` is the body position the plan puts at the start.
pub fn takeoff_path(
    start: &EeReference,
    body_start: Vector3<f64>,
    body_now: Vector3<f64>,
    yaw_now: f64,
    speed: f64,
) -> Trajectory {
    let turn = Rotation3::from_axis_angle(&Vector3::z_axis(), yaw_now).into_inner();
    let from = body_now + turn * (start.p - body_start);
    let dist = (start.p - from).norm();
    let duration = (dist / speed * QUINTIC_PEAK_OVER_MEAN)
        .max(yaw_now.abs() / TAKEOFF_YAW_RATE * QUINTIC_PEAK_OVER_MEAN)
        .max(MIN_TAKEOFF);
    let orientation = if yaw_now.abs() < 1e-6 {
        OrientationPath::Fixed(start.r)
    } else {
        OrientationPath::Waypoints(OrientationWaypoints::new(
            vec![turn * start.r, start.r],
            vec![duration],
            0.0,
        ))
    };
    Trajectory {
        name: "takeoff".into(),
        base_duration: duration,
        position: PositionPath::Waypoints(PositionWaypoints::new(
            vec![from, start.p],
            vec![duration],
            0.0,
        )),
        orientation,
        speed: 1.0,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Matrix3;

    fn at(p: Vector3<f64>) -> EeReference {
        EeReference {
            p,
            v: Vector3::zeros(),
            a: Vector3::zeros(),
            r: Matrix3::identity(),
            w: Vector3::zeros(),
            wd: Vector3::zeros(),
        }
    }

    #[test]
    fn the_climb_starts_where_the_vehicle_stands_and_keeps_its_speed_limit() {
        let start = at(Vector3::new(0.1, 0.0, 1.2));
        let body_start = Vector3::new(0.0, 0.0, 1.0);
        let body_now = Vector3::new(0.02, -0.03, 0.05);
        let path = takeoff_path(&start, body_start, body_now, 0.0, 0.3);
        let s0 = path.sample(0.0);
        assert!((s0.p - (start.p + body_now - body_start)).norm() < 1e-12);
        assert!((path.sample(path.duration()).p - start.p).norm() < 1e-9);
        let peak = (0..=1000)
            .map(|k| path.sample(path.duration() * k as f64 / 1000.0).v.norm())
            .fold(0.0, f64::max);
        assert!(peak <= 0.3 + 1e-9 && peak > 0.3 * 0.999, "peak {peak}");
        // A short hop still takes the minimum time.
        let hop = takeoff_path(&start, body_start, body_start, 0.0, 0.3);
        assert_eq!(hop.duration(), MIN_TAKEOFF);
    }

    #[test]
    fn a_vehicle_at_another_heading_turns_smoothly_in_the_climb() {
        let start = at(Vector3::new(0.3, 0.0, 1.2));
        let body_start = Vector3::new(0.0, 0.0, 1.0);
        let yaw_now = -0.515;
        let path = takeoff_path(&start, body_start, Vector3::zeros(), yaw_now, 0.3);
        let yaw = |r: &Matrix3<f64>| r[(1, 0)].atan2(r[(0, 0)]);
        let s0 = path.sample(0.0);
        assert!(
            (yaw(&s0.r) - yaw_now).abs() < 1e-9,
            "starts at the current yaw"
        );
        // The end effector starts ahead of the body along its own heading.
        assert!((s0.p.y - 0.3 * yaw_now.sin()).abs() < 1e-9, "{}", s0.p);
        let end = path.sample(path.duration());
        assert!((end.r - start.r).abs().max() < 1e-9);
        let peak = (0..=1000)
            .map(|k| path.sample(path.duration() * k as f64 / 1000.0).w.norm())
            .fold(0.0, f64::max);
        let quintic_peak = yaw_now.abs() / path.duration() * QUINTIC_PEAK_OVER_MEAN;
        assert!(
            (peak - quintic_peak).abs() < 1e-3 && peak <= TAKEOFF_YAW_RATE,
            "{peak}"
        );
        // A turn long for its climb sets the climb's time.
        let hop = takeoff_path(&start, body_start, body_start, 3.0, 0.3);
        let rates = (0..=1000).map(|k| hop.sample(hop.duration() * k as f64 / 1000.0).w.norm());
        let peak = rates.fold(0.0, f64::max);
        assert!((peak - TAKEOFF_YAW_RATE).abs() < 1e-3, "{peak}");
    }

    #[test]
    fn the_takeoff_clock_starts_on_first_sample_and_reports_progress() {
        let start = at(Vector3::new(0.0, 0.0, 1.0));
        let traj = takeoff_path(&start, Vector3::zeros(), Vector3::zeros(), 0.0, 1.0);
        let mut f = Follow::Takeoff {
            path: traj.clone(),
            t0: None,
        };
        assert_eq!(f.takeoff_percent(5.0), Some(10));
        assert!(!f.takeoff_done(100.0));
        f.sample(10.0, &traj);
        assert_eq!(f.takeoff_percent(10.0 + traj.duration() / 2.0), Some(55));
        assert!(f.takeoff_done(10.0 + traj.duration()));
        assert_eq!(f.trajectory_time(11.0), None);
        let track = Follow::Track { t0: 3.0 };
        assert_eq!(track.trajectory_time(5.0), Some(2.0));
        assert_eq!(Follow::Nothing.sample(1.0, &traj), None);
    }

    /// Before the trajectory's start (a plan's lead-in) and past its end
    /// the end-effector is held at rest there; inside, it moves.
    #[test]
    fn tracking_outside_the_trajectory_holds_its_ends_at_rest() {
        let traj = takeoff_path(
            &at(Vector3::new(1.0, 0.0, 1.0)),
            Vector3::new(1.0, 0.0, 0.0),
            Vector3::zeros(),
            0.0,
            1.0,
        );
        let mut f = Follow::Track { t0: 10.0 };
        let before = f.sample(9.5, &traj).unwrap();
        assert_eq!(before.p, traj.sample(0.0).p);
        assert_eq!((before.v.norm(), before.a.norm()), (0.0, 0.0));
        let mid = f.sample(10.0 + traj.duration() / 2.0, &traj).unwrap();
        assert!(mid.v.norm() > 0.1, "{}", mid.v);
        let after = f.sample(10.5 + traj.duration(), &traj).unwrap();
        assert_eq!(after.p, traj.sample(traj.duration()).p);
        assert_eq!(after.v.norm(), 0.0);
    }
}
