//! The emulated FCU's own flight control, PX4-like and deliberately plain:
//! an attitude P loop, a rate loop, a position/velocity loop for POSCTL and
//! AUTO.LAND, and a mixer that assumes four identical rotors (the vehicle's
//! are not). It knows only the bare quadrotor's inertia, not the arm.

use aeromanip::control::ThrustCurve;
use nalgebra::{Matrix3, Matrix4, UnitQuaternion, Vector3, Vector4};
use serde::Deserialize;

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FcuGains {
    /// Attitude P, rad/s per rad (roll, pitch, yaw).
    pub attitude_p: [f64; 3],
    /// Rate loop bandwidth, rad/s (roll, pitch, yaw): torque = J·k·(ωsp − ω).
    pub rate_k: [f64; 3],
    /// Rate loop integral, 1/s.
    pub rate_i: [f64; 3],
    /// Largest rate setpoint, rad/s.
    pub max_rate: [f64; 3],
    /// Position P (1/s) and velocity P (1/s), I (1/s²) for POSCTL and LAND.
    pub position_p: f64,
    pub velocity_p: f64,
    pub velocity_i: f64,
    pub max_velocity: f64,
    pub land_speed: f64,
    /// Throttle the FCU believes hovers the vehicle.
    pub hover_throttle: f64,
    /// Largest tilt the position loop asks for, rad (file: degrees).
    #[serde(rename = "max_tilt_deg")]
    pub max_tilt: f64,
}

/// What the vehicle looks like to the FCU's controller (its own estimate is
/// the truth plus the paper's noise).
#[derive(Debug, Clone, Copy)]
pub struct FcuState {
    pub p: Vector3<f64>,
    pub v: Vector3<f64>,
    pub r: Matrix3<f64>,
    /// Body rates, FLU.
    pub w: Vector3<f64>,
}

#[derive(Debug, Clone)]
pub struct FcuController {
    pub gains: FcuGains,
    pub inertia: Vector3<f64>,
    pub curve: ThrustCurve,
    alloc_inv: Matrix4<f64>,
    rate_int: Vector3<f64>,
    vel_int: Vector3<f64>,
}

impl FcuController {
    /// `arm_length` d and a mean drag ratio γ: the mixer's identical rotors.
    pub fn new(
        gains: FcuGains,
        inertia: Vector3<f64>,
        curve: ThrustCurve,
        arm_length: f64,
        gamma: f64,
    ) -> Self {
        let d = arm_length;
        let alloc = Matrix4::new(
            1.0, 1.0, 1.0, 1.0, //
            0.0, -d, 0.0, d, //
            -d, 0.0, d, 0.0, //
            gamma, -gamma, gamma, -gamma,
        );
        FcuController {
            gains,
            inertia,
            curve,
            alloc_inv: alloc.try_inverse().expect("plus allocation is invertible"),
            rate_int: Vector3::zeros(),
            vel_int: Vector3::zeros(),
        }
    }

    pub fn reset(&mut self) {
        self.rate_int = Vector3::zeros();
        self.vel_int = Vector3::zeros();
    }

    /// Rate loop and mixer: per-rotor force commands for a body-rate setpoint
    /// (FLU) and throttle.
    pub fn rates(&mut self, s: &FcuState, w_sp: Vector3<f64>, throttle: f64, dt: f64) -> [f64; 4] {
        let g = &self.gains;
        let w_sp = Vector3::from_fn(|i, _| w_sp[i].clamp(-g.max_rate[i], g.max_rate[i]));
        let e = w_sp - s.w;
        self.rate_int += e * dt;
        for i in 0..3 {
            self.rate_int[i] = self.rate_int[i].clamp(-0.3, 0.3);
        }
        let torque = Vector3::from_fn(|i, _| {
            self.inertia[i] * (g.rate_k[i] * e[i] + g.rate_i[i] * self.rate_int[i])
        }) + s
            .w
            .cross(&Vector3::from_fn(|i, _| self.inertia[i] * s.w[i]));
        let thrust = self.curve.thrust(throttle);
        let f = self.alloc_inv * Vector4::new(thrust, torque.x, torque.y, torque.z);
        [f[0], f[1], f[2], f[3]]
    }

    /// Attitude P: the rate setpoint that turns `s.r` towards `r_sp`, plus a
    /// yaw-rate feed-forward.
    pub fn attitude_rates(&self, s: &FcuState, r_sp: &Matrix3<f64>) -> Vector3<f64> {
        let q = UnitQuaternion::from_matrix(&s.r);
        let q_sp = UnitQuaternion::from_matrix(r_sp);
        let qe = q.inverse() * q_sp;
        let sgn = if qe.w < 0.0 { -1.0 } else { 1.0 };
        let e = Vector3::new(qe.i, qe.j, qe.k) * (2.0 * sgn);
        Vector3::from_fn(|i, _| self.gains.attitude_p[i] * e[i])
    }

    /// Position/velocity loop: attitude and throttle that hold `p_sp` (with
    /// an optional velocity setpoint override on z) at yaw `yaw_sp`.
    pub fn position(
        &mut self,
        s: &FcuState,
        p_sp: &Vector3<f64>,
        vz_override: Option<f64>,
        yaw_sp: f64,
        gravity: f64,
        dt: f64,
    ) -> (Matrix3<f64>, f64) {
        let g = &self.gains;
        let mut v_sp = (p_sp - s.p) * g.position_p;
        let n = v_sp.norm();
        if n > g.max_velocity {
            v_sp *= g.max_velocity / n;
        }
        if let Some(vz) = vz_override {
            v_sp.z = vz;
        }
        let ev = v_sp - s.v;
        self.vel_int += ev * dt;
        for i in 0..3 {
            self.vel_int[i] = self.vel_int[i].clamp(-3.0, 3.0);
        }
        let mut a = ev * g.velocity_p + self.vel_int * g.velocity_i;
        a.z += gravity;
        // Keep the tilt within limits: shorten the horizontal part.
        let horiz = (a.x * a.x + a.y * a.y).sqrt();
        let max_h = a.z.max(0.1) * g.max_tilt.tan();
        if horiz > max_h {
            a.x *= max_h / horiz;
            a.y *= max_h / horiz;
        }
        let hover_thrust = self.curve.thrust(g.hover_throttle);
        let thrust = hover_thrust * a.norm() / gravity;
        let b3 = a.normalize();
        let c1 = Vector3::new(yaw_sp.cos(), yaw_sp.sin(), 0.0);
        let b2 = b3.cross(&c1).normalize();
        let b1 = b2.cross(&b3);
        let r_sp = Matrix3::from_columns(&[b1, b2, b3]);
        let b3_now = s.r.column(2).into_owned();
        (r_sp, self.curve.throttle(thrust * b3.dot(&b3_now).max(0.3)))
    }
}

/// Yaw of a rotation (ZYX).
pub fn yaw_of(r: &Matrix3<f64>) -> f64 {
    r[(1, 0)].atan2(r[(0, 0)])
}
