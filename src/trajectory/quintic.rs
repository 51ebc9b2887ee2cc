//! Rest-to-rest quintic segments in position and on SO(3).
//!
//! Each segment moves along s(u) = 10u³ − 15u⁴ + 6u⁵, u = (t − t0)/T, which
//! starts and ends with zero velocity and acceleration. Orientation moves along
//! the geodesic R(t) = Rk·exp(s·wk), wk = log(Rkᵀ Rk+1): about one fixed axis,
//! so ω = Rk·wk·ṡ and ω̇ = Rk·wk·s̈ in the world frame (Euler angles are never
//! interpolated).

use super::{OrientationSample, PositionSample};
use crate::rotation::{so3_exp, so3_log};
use nalgebra::{Matrix3, Vector3};

/// s, ṡ·T, s̈·T² of the quintic blend at u ∈ [0, 1].
#[inline]
pub fn quintic_blend(u: f64) -> (f64, f64, f64) {
    let u = u.clamp(0.0, 1.0);
    let u2 = u * u;
    let u3 = u2 * u;
    (
        u3 * (10.0 - 15.0 * u + 6.0 * u2),
        30.0 * u2 * (1.0 - 2.0 * u + u2),
        60.0 * u * (1.0 - 3.0 * u + 2.0 * u2),
    )
}

/// Find the segment containing t: (index, local u, duration), or None before
/// the first / after the last (hold).
fn locate(starts: &[f64], durations: &[f64], t: f64) -> Option<(usize, f64, f64)> {
    if durations.is_empty() || t <= starts[0] {
        return None;
    }
    let k = starts.partition_point(|s| *s <= t).saturating_sub(1);
    let (t0, d) = (starts[k], durations[k]);
    if t >= t0 + d {
        return None;
    }
    Some((k, (t - t0) / d, d))
}

fn start_times(t_start: f64, durations: &[f64]) -> Vec<f64> {
    let mut t = t_start;
    durations
        .iter()
        .map(|d| {
            let s = t;
            t += d;
            s
        })
        .collect()
}

/// Point-to-point position segments, holding at either end.
#[derive(Debug, Clone, PartialEq)]
pub struct PositionWaypoints {
    points: Vec<Vector3<f64>>,
    durations: Vec<f64>,
    starts: Vec<f64>,
}

impl PositionWaypoints {
    /// `points` has one more entry than `durations`; the first segment starts
    /// at `t_start`.
    pub fn new(points: Vec<Vector3<f64>>, durations: Vec<f64>, t_start: f64) -> Self {
        assert_eq!(
            points.len(),
            durations.len() + 1,
            "one duration per segment"
        );
        let starts = start_times(t_start, &durations);
        PositionWaypoints {
            points,
            durations,
            starts,
        }
    }

    pub fn sample(&self, t: f64) -> PositionSample {
        match locate(&self.starts, &self.durations, t) {
            Some((k, u, d)) => {
                let (s, sd, sdd) = quintic_blend(u);
                let delta = self.points[k + 1] - self.points[k];
                PositionSample {
                    p: self.points[k] + delta * s,
                    v: delta * (sd / d),
                    a: delta * (sdd / (d * d)),
                }
            }
            None => {
                let p = if t <= self.starts.first().copied().unwrap_or(0.0) {
                    self.points[0]
                } else {
                    *self.points.last().expect("at least one point")
                };
                PositionSample {
                    p,
                    v: Vector3::zeros(),
                    a: Vector3::zeros(),
                }
            }
        }
    }
}

/// Orientation segments along SO(3) geodesics, holding at either end.
#[derive(Debug, Clone, PartialEq)]
pub struct OrientationWaypoints {
    rotations: Vec<Matrix3<f64>>,
    /// log(Rkᵀ Rk+1) for each segment.
    axes: Vec<Vector3<f64>>,
    durations: Vec<f64>,
    starts: Vec<f64>,
}

impl OrientationWaypoints {
    pub fn new(rotations: Vec<Matrix3<f64>>, durations: Vec<f64>, t_start: f64) -> Self {
        assert_eq!(
            rotations.len(),
            durations.len() + 1,
            "one duration per segment"
        );
        let axes = rotations
            .windows(2)
            .map(|w| so3_log(&(w[0].transpose() * w[1])))
            .collect();
        let starts = start_times(t_start, &durations);
        OrientationWaypoints {
            rotations,
            axes,
            durations,
            starts,
        }
    }

    pub fn sample(&self, t: f64) -> OrientationSample {
        match locate(&self.starts, &self.durations, t) {
            Some((k, u, d)) => {
                let (s, sd, sdd) = quintic_blend(u);
                let rk = self.rotations[k];
                let axis_world = rk * self.axes[k];
                OrientationSample {
                    r: rk * so3_exp(&(self.axes[k] * s)),
                    w: axis_world * (sd / d),
                    wd: axis_world * (sdd / (d * d)),
                }
            }
            None => {
                let r = if t <= self.starts.first().copied().unwrap_or(0.0) {
                    self.rotations[0]
                } else {
                    *self.rotations.last().expect("at least one rotation")
                };
                OrientationSample {
                    r,
                    w: Vector3::zeros(),
                    wd: Vector3::zeros(),
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rotation::{euler_zyx_to_matrix, rotation_angle_between};
    use crate::trajectory::{
        test_support::check_derivatives, OrientationPath, PositionPath, Trajectory,
    };
    use approx::assert_relative_eq;

    #[test]
    fn blend_is_rest_to_rest() {
        assert_eq!(quintic_blend(0.0), (0.0, 0.0, 0.0));
        let (s, sd, sdd) = quintic_blend(1.0);
        assert_relative_eq!(s, 1.0);
        assert_relative_eq!(sd, 0.0);
        assert_relative_eq!(sdd, 0.0, epsilon = 1e-12);
        assert_relative_eq!(quintic_blend(0.5).0, 0.5);
    }

    fn sample_trajectory() -> Trajectory {
        let pw = PositionWaypoints::new(
            vec![
                Vector3::new(0.0, 0.0, 1.0),
                Vector3::new(0.5, -0.2, 1.3),
                Vector3::new(0.1, 0.1, 1.0),
            ],
            vec![2.0, 3.0],
            0.5,
        );
        let r0 = euler_zyx_to_matrix(0.2, 0.7, -0.3);
        let r1 = euler_zyx_to_matrix(-0.9, 0.4, 0.5);
        let r2 = euler_zyx_to_matrix(2.5, -0.2, 0.1);
        let ow = OrientationWaypoints::new(vec![r0, r1, r2], vec![2.5, 2.0], 0.0);
        Trajectory {
            name: "t".into(),
            base_duration: 6.0,
            position: PositionPath::Waypoints(pw),
            orientation: OrientationPath::Waypoints(ow),
            speed: 1.0,
        }
    }

    #[test]
    fn derivatives_are_analytic_and_correct() {
        let tr = sample_trajectory();
        for t in [0.7, 1.3, 2.4, 2.6, 3.9, 4.4, 5.2] {
            check_derivatives(&tr, t, 1e-6);
        }
        let fast = sample_trajectory().with_speed(10.0);
        for t in [0.07, 0.13, 0.39] {
            check_derivatives(&fast, t, 1e-4);
        }
    }

    #[test]
    fn waypoints_are_reached_and_held() {
        let tr = sample_trajectory();
        assert_relative_eq!(tr.sample(0.0).p, Vector3::new(0.0, 0.0, 1.0));
        assert_relative_eq!(
            tr.sample(2.5).p,
            Vector3::new(0.5, -0.2, 1.3),
            epsilon = 1e-15
        );
        let end = tr.sample(6.0);
        assert_relative_eq!(end.p, Vector3::new(0.1, 0.1, 1.0), epsilon = 1e-15);
        assert_eq!(end.v, Vector3::zeros());
        assert!(
            rotation_angle_between(&tr.sample(2.5).r, &euler_zyx_to_matrix(-0.9, 0.4, 0.5)) < 1e-14
        );
        assert!(rotation_angle_between(&end.r, &euler_zyx_to_matrix(2.5, -0.2, 0.1)) < 1e-14);
    }
}
