//! End-effector references with analytic first and second derivatives.
//!
//! A trajectory is a position path and an orientation path on a common clock,
//! optionally replayed `speed` times faster. Files: [`file`].

pub mod file;
pub mod helix;
pub mod live_target;
pub mod quintic;

pub use file::{parse_trajectory, TrajectoryError, TrajectoryFile};
pub use helix::Helix;
pub use quintic::{OrientationWaypoints, PositionWaypoints};

use nalgebra::{Matrix3, Vector3};

/// The end-effector reference at one instant, world frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EeReference {
    pub p: Vector3<f64>,
    pub v: Vector3<f64>,
    pub a: Vector3<f64>,
    pub r: Matrix3<f64>,
    /// Angular velocity, world frame.
    pub w: Vector3<f64>,
    /// Angular acceleration, world frame.
    pub wd: Vector3<f64>,
}

impl EeReference {
    /// The same pose, at rest.
    pub fn at_rest(&self) -> EeReference {
        EeReference {
            p: self.p,
            v: Vector3::zeros(),
            a: Vector3::zeros(),
            r: self.r,
            w: Vector3::zeros(),
            wd: Vector3::zeros(),
        }
    }
}

/// Position, velocity and acceleration at one instant.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PositionSample {
    pub p: Vector3<f64>,
    pub v: Vector3<f64>,
    pub a: Vector3<f64>,
}

/// Orientation, angular velocity and acceleration (world frame) at one instant.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct OrientationSample {
    pub r: Matrix3<f64>,
    pub w: Vector3<f64>,
    pub wd: Vector3<f64>,
}

#[derive(Debug, Clone, PartialEq)]
pub enum PositionPath {
    Helix(Helix),
    Waypoints(PositionWaypoints),
}

#[derive(Debug, Clone, PartialEq)]
pub enum OrientationPath {
    Fixed(Matrix3<f64>),
    Waypoints(OrientationWaypoints),
}

impl PositionPath {
    pub fn sample(&self, t: f64) -> PositionSample {
        match self {
            PositionPath::Helix(h) => h.sample(t),
            PositionPath::Waypoints(w) => w.sample(t),
        }
    }
}

impl OrientationPath {
    pub fn sample(&self, t: f64) -> OrientationSample {
        match self {
            OrientationPath::Fixed(r) => OrientationSample {
                r: *r,
                w: Vector3::zeros(),
                wd: Vector3::zeros(),
            },
            OrientationPath::Waypoints(w) => w.sample(t),
        }
    }
}

/// A 6-DOF end-effector trajectory.
#[derive(Debug, Clone, PartialEq)]
pub struct Trajectory {
    pub name: String,
    /// Length at speed 1, s.
    pub base_duration: f64,
    pub position: PositionPath,
    pub orientation: OrientationPath,
    /// Time scaling: the path is run `speed` times faster.
    pub speed: f64,
}

impl Trajectory {
    /// Length at the current speed, s.
    pub fn duration(&self) -> f64 {
        self.base_duration / self.speed
    }

    /// The same path `k` times faster than the base (replaces any earlier factor).
    pub fn with_speed(mut self, k: f64) -> Self {
        self.speed = k;
        self
    }

    /// The reference at time t (clamped to [0, duration]).
    pub fn sample(&self, t: f64) -> EeReference {
        let k = self.speed;
        let tb = (t * k).clamp(0.0, self.base_duration);
        let p = self.position.sample(tb);
        let o = self.orientation.sample(tb);
        EeReference {
            p: p.p,
            v: p.v * k,
            a: p.a * (k * k),
            r: o.r,
            w: o.w * k,
            wd: o.wd * (k * k),
        }
    }
}

#[cfg(test)]
pub(crate) mod test_support {
    use super::*;
    use crate::rotation::so3_log;

    /// Central differences of a trajectory's position and orientation compared
    /// with its analytic derivatives, at `t`.
    pub fn check_derivatives(tr: &Trajectory, t: f64, tol: f64) {
        let h = 1e-5;
        let (m, z, p) = (tr.sample(t - h), tr.sample(t), tr.sample(t + h));
        let v = (p.p - m.p) / (2.0 * h);
        let a = (p.p - 2.0 * z.p + m.p) / (h * h);
        assert!((v - z.v).norm() < tol, "t={t}: v {v:?} vs {:?}", z.v);
        assert!(
            (a - z.a).norm() < tol * 100.0,
            "t={t}: a {a:?} vs {:?}",
            z.a
        );
        let w = so3_log(&(p.r * m.r.transpose())) / (2.0 * h);
        assert!((w - z.w).norm() < tol, "t={t}: w {w:?} vs {:?}", z.w);
        let wd = (p.w - m.w) / (2.0 * h);
        assert!(
            (wd - z.wd).norm() < tol * 100.0,
            "t={t}: wd {wd:?} vs {:?}",
            z.wd
        );
    }
}
