//! A path to a streamed end-effector target. Each new target starts a
//! quintic per axis from the current reference's position, velocity and
//! acceleration (so the IK's derivatives see no step) to rest at the
//! target, long enough that speed and acceleration stay within limits.
//! Orientation moves the same way on the rotation vector from the current
//! orientation, starting from the current angular velocity and acceleration.
//! Once there the target is held until the next one.

use super::EeReference;
use crate::rotation::{skew, so3_exp, so3_log};
use nalgebra::{Matrix3, Vector3};

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TargetLimits {
    /// m/s, m/s².
    pub speed: f64,
    pub accel: f64,
    /// rad/s, rad/s².
    pub rate: f64,
    pub angular_accel: f64,
}

/// Coefficients of x(t) = Σ c_k t^k on [0, T] with given end conditions.
#[derive(Debug, Clone, Copy)]
struct Quintic {
    c: [f64; 6],
}

impl Quintic {
    fn new(x0: f64, v0: f64, a0: f64, x1: f64, t: f64) -> Self {
        let (t2, t3, t4, t5) = (t * t, t * t * t, t.powi(4), t.powi(5));
        let d = x1 - x0 - v0 * t - 0.5 * a0 * t2;
        let dv = -v0 - a0 * t;
        let da = -a0;
        // Solve for c3, c4, c5 from x(T) = x1, v(T) = 0, a(T) = 0.
        let c3 = (20.0 * d - 8.0 * dv * t + da * t2) / (2.0 * t3);
        let c4 = (-30.0 * d + 14.0 * dv * t - 2.0 * da * t2) / (2.0 * t4);
        let c5 = (12.0 * d - 6.0 * dv * t + da * t2) / (2.0 * t5);
        Quintic {
            c: [x0, v0, 0.5 * a0, c3, c4, c5],
        }
    }
    fn at(&self, t: f64) -> (f64, f64, f64) {
        let c = &self.c;
        let x = c[0] + t * (c[1] + t * (c[2] + t * (c[3] + t * (c[4] + t * c[5]))));
        let v = c[1] + t * (2.0 * c[2] + t * (3.0 * c[3] + t * (4.0 * c[4] + t * 5.0 * c[5])));
        let a = 2.0 * c[2] + t * (6.0 * c[3] + t * (12.0 * c[4] + t * 20.0 * c[5]));
        (x, v, a)
    }
}

#[derive(Debug, Clone)]
pub struct TargetPath {
    t0: f64,
    duration: f64,
    pos: [Quintic; 3],
    rot: [Quintic; 3],
    r0: Matrix3<f64>,
    pub target_p: Vector3<f64>,
    pub target_r: Matrix3<f64>,
}

/// dexp: the world angular velocity of exp([θ]×)·R0 is J(θ)·θ̇.
fn left_jacobian(th: &Vector3<f64>) -> Matrix3<f64> {
    let a = th.norm();
    let k = skew(th);
    if a < 1e-6 {
        return Matrix3::identity() + 0.5 * k;
    }
    Matrix3::identity() + (1.0 - a.cos()) / (a * a) * k + (a - a.sin()) / (a * a * a) * k * k
}

impl TargetPath {
    /// From the reference `from` at time `t0` to rest at (p, r).
    pub fn plan(
        t0: f64,
        from: &EeReference,
        p: Vector3<f64>,
        r: Matrix3<f64>,
        lim: &TargetLimits,
    ) -> Self {
        let theta = so3_log(&(r * from.r.transpose()));
        let build = |t: f64| -> ([Quintic; 3], [Quintic; 3]) {
            (
                std::array::from_fn(|i| Quintic::new(from.p[i], from.v[i], from.a[i], p[i], t)),
                std::array::from_fn(|i| Quintic::new(0.0, from.w[i], from.wd[i], theta[i], t)),
            )
        };
        // Rest-to-rest minimum-jerk durations, then stretch until every
        // sampled speed and acceleration is within its limit (or within
        // what the path starts with, which no duration can undo).
        let d = (p - from.p).norm();
        let ang = theta.norm();
        let mut t = (1.875 * d / lim.speed)
            .max((5.774 * d / lim.accel).sqrt())
            .max(1.875 * ang / lim.rate)
            .max((5.774 * ang / lim.angular_accel).sqrt())
            .max(0.2);
        let v_ok = lim.speed.max(from.v.norm()) * 1.001;
        let a_ok = lim.accel.max(from.a.norm()) * 1.001;
        let w_ok = lim.rate.max(from.w.norm()) * 1.001;
        let wd_ok = lim.angular_accel.max(from.wd.norm()) * 1.001;
        for _ in 0..60 {
            let (pos, rot) = build(t);
            let mut ok = true;
            for k in 0..=50 {
                let s = t * f64::from(k) / 50.0;
                let v = Vector3::from_fn(|i, _| pos[i].at(s).1);
                let a = Vector3::from_fn(|i, _| pos[i].at(s).2);
                let w = Vector3::from_fn(|i, _| rot[i].at(s).1);
                let wd = Vector3::from_fn(|i, _| rot[i].at(s).2);
                if v.norm() > v_ok || a.norm() > a_ok || w.norm() > w_ok || wd.norm() > wd_ok {
                    ok = false;
                    break;
                }
            }
            if ok {
                break;
            }
            t *= 1.15;
        }
        let (pos, rot) = build(t);
        TargetPath {
            t0,
            duration: t,
            pos,
            rot,
            r0: from.r,
            target_p: p,
            target_r: r,
        }
    }

    pub fn duration(&self) -> f64 {
        self.duration
    }
    pub fn done(&self, t: f64) -> bool {
        t - self.t0 >= self.duration
    }

    pub fn sample(&self, t: f64) -> EeReference {
        let s = (t - self.t0).clamp(0.0, self.duration);
        let at = |q: &[Quintic; 3]| {
            let v: [(f64, f64, f64); 3] = std::array::from_fn(|i| q[i].at(s));
            (
                Vector3::new(v[0].0, v[1].0, v[2].0),
                Vector3::new(v[0].1, v[1].1, v[2].1),
                Vector3::new(v[0].2, v[1].2, v[2].2),
            )
        };
        let (p, v, a) = at(&self.pos);
        let (th, thd, thdd) = at(&self.rot);
        let w = left_jacobian(&th) * thd;
        // ẇ by a central difference of J(θ)θ̇ along the path (J varies slowly).
        let h = 1e-4;
        let wd = {
            let th2 = th + thd * h + 0.5 * thdd * h * h;
            let thd2 = thd + thdd * h;
            let th1 = th - thd * h + 0.5 * thdd * h * h;
            let thd1 = thd - thdd * h;
            (left_jacobian(&th2) * thd2 - left_jacobian(&th1) * thd1) / (2.0 * h)
        };
        EeReference {
            p,
            v,
            a,
            r: so3_exp(&th) * self.r0,
            w,
            wd,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rotation::{euler_zyx_to_matrix, rotation_angle_between};

    fn lim() -> TargetLimits {
        TargetLimits {
            speed: 0.3,
            accel: 0.5,
            rate: 0.5,
            angular_accel: 1.0,
        }
    }

    fn rest(p: Vector3<f64>, r: Matrix3<f64>) -> EeReference {
        EeReference {
            p,
            v: Vector3::zeros(),
            a: Vector3::zeros(),
            r,
            w: Vector3::zeros(),
            wd: Vector3::zeros(),
        }
    }

    #[test]
    fn a_path_ends_at_rest_on_the_target_within_the_limits() {
        let start = rest(Vector3::new(0.0, 0.0, 1.0), Matrix3::identity());
        let r1 = euler_zyx_to_matrix(0.6, 0.0, 0.0);
        let goal = Vector3::new(1.0, -0.5, 1.4);
        let path = TargetPath::plan(10.0, &start, goal, r1, &lim());
        let end = path.sample(10.0 + path.duration());
        assert!((end.p - goal).norm() < 1e-9);
        assert!(rotation_angle_between(&end.r, &r1) < 1e-9);
        assert!(end.v.norm() < 1e-9 && end.w.norm() < 1e-9);
        let first = path.sample(10.0);
        assert!((first.p - start.p).norm() < 1e-12 && first.v.norm() < 1e-12);
        let n = 400;
        for k in 0..=n {
            let s = path.sample(10.0 + path.duration() * f64::from(k) / f64::from(n));
            assert!(s.v.norm() <= 0.3 * 1.01, "speed {}", s.v.norm());
            assert!(s.a.norm() <= 0.5 * 1.01, "accel {}", s.a.norm());
            assert!(s.w.norm() <= 0.5 * 1.01, "rate {}", s.w.norm());
        }
        // Held after the end.
        assert_eq!(path.sample(1e6).p, end.p);
    }

    #[test]
    fn a_new_target_mid_path_continues_position_velocity_and_acceleration() {
        let start = rest(Vector3::new(0.0, 0.0, 1.0), Matrix3::identity());
        let a = TargetPath::plan(
            0.0,
            &start,
            Vector3::new(2.0, 0.0, 1.0),
            Matrix3::identity(),
            &lim(),
        );
        let mid = a.sample(a.duration() * 0.4);
        assert!(mid.v.norm() > 0.05 && mid.a.norm() > 1e-3);
        let r2 = euler_zyx_to_matrix(0.0, 0.0, 0.3);
        let b = TargetPath::plan(5.0, &mid, Vector3::new(0.0, 1.0, 1.2), r2, &lim());
        let s = b.sample(5.0);
        assert!((s.p - mid.p).norm() < 1e-12);
        assert!((s.v - mid.v).norm() < 1e-12);
        assert!((s.a - mid.a).norm() < 1e-12);
        // Velocity is continuous: the angular one too, numerically.
        let w_num = {
            let h = 1e-5;
            let r_a = b.sample(5.0 + b.duration() / 2.0 - h).r;
            let r_b = b.sample(5.0 + b.duration() / 2.0 + h).r;
            so3_log(&(r_b * r_a.transpose())) / (2.0 * h)
        };
        let w = b.sample(5.0 + b.duration() / 2.0).w;
        assert!((w - w_num).norm() < 1e-5, "{w} vs {w_num}");
        let end = b.sample(5.0 + b.duration());
        assert!((end.p - Vector3::new(0.0, 1.0, 1.2)).norm() < 1e-9);
    }
}
