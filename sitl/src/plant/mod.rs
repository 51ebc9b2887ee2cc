//! The SITL's ground truth: the coupled quadrotor–arm dynamics (20), stepped
//! with classic RK4 and sub-steps.
//!
//! Written independently of the controller's nominal models: the multibody
//! ([`multibody`]) is general, the rotors ([`rotors`]) are the four different
//! ones of Table I, and the payload, the actuator loss and the ground live
//! here only.

pub mod contact;
pub mod multibody;
pub mod rotors;

use aeromanip::config::Config;
use aeromanip::kinematics::Q8;
use aeromanip::rotation::{euler_zyx_to_matrix, matrix_to_euler_zyx, matrix_to_quaternion};
use contact::Ground;
use multibody::{BodyId, Chain, Part, Pose, Speeds, Vec8, PAYLOAD};
use nalgebra::{Matrix3, SVector, Vector3};
use rotors::{RotorParams, RotorState};

/// Flat state: p (3), attitude quaternion [w, x, y, z] (4), θ (2), v (3),
/// ω body (3), θ̇ (2).
type State = SVector<f64, 17>;

#[derive(Debug, Clone, PartialEq)]
pub struct PlantParams {
    pub gravity: f64,
    pub chain: Chain,
    pub rotors: RotorParams,
    /// Joint torque limits, N·m.
    pub joint_torque_limit: [f64; 2],
    pub ground: Option<Ground>,
    /// RK4 steps per call of [`Plant::step`].
    pub substeps: usize,
    /// RK4 steps per call while no foot can reach the ground within the
    /// step (the contact's friction is the stiff part); `None`: `substeps`.
    pub air_substeps: Option<usize>,
}

impl PlantParams {
    /// The vehicle of a configuration, with no ground, no motor lag and one
    /// RK4 step per call: the paper's plant.
    pub fn from_config(c: &Config) -> Self {
        let a = &c.arm;
        let v = &c.vehicle;
        // Links are rods along −y of their frames; the file gives their
        // inertias as [along, across, across].
        let rod = |i: [f64; 3]| Matrix3::from_diagonal(&Vector3::new(i[1], i[0], i[2]));
        let parts = vec![
            Part {
                body: BodyId::Base,
                mass: v.mass,
                offset: Vector3::zeros(),
                inertia: Matrix3::from_diagonal(&Vector3::from(v.inertia)),
            },
            Part {
                body: BodyId::Base,
                mass: a.m0,
                offset: Vector3::new(0.0, 0.0, -a.l0),
                inertia: Matrix3::zeros(),
            },
            Part {
                body: BodyId::Link1,
                mass: a.m1,
                offset: Vector3::new(0.0, -a.link1_com_fraction * a.l1, 0.0),
                inertia: rod(a.link1_inertia),
            },
            Part {
                body: BodyId::Link2,
                mass: a.m2,
                offset: Vector3::new(0.0, -a.link2_com_fraction * a.l2, 0.0),
                inertia: rod(a.link2_inertia),
            },
            Part {
                body: BodyId::Link2,
                mass: 0.0,
                offset: Vector3::new(0.0, -a.l2, 0.0),
                inertia: Matrix3::zeros(),
            },
        ];
        debug_assert_eq!(parts[PAYLOAD].mass, 0.0);
        PlantParams {
            gravity: c.environment.gravity,
            chain: Chain {
                l0: a.l0,
                l1: a.l1,
                l2: a.l2,
                parts,
            },
            rotors: RotorParams {
                kf: v.kf,
                km: v.km,
                arm_length: v.arm_length,
                inertia: v.rotor_inertia,
                max_thrust: v.max_rotor_thrust,
                time_constant: 0.0,
                thrust_gain: [1.0; 4],
            },
            joint_torque_limit: c.limits.joint_torque,
            ground: None,
            substeps: 1,
            air_substeps: None,
        }
    }
}

/// The plant and its inputs as they stand.
#[derive(Debug, Clone)]
pub struct Plant {
    p: PlantParams,
    x: State,
    rotors: RotorState,
    joint_torque: [f64; 2],
    loss: f64,
    time: f64,
    accel: Vector3<f64>,
    contacts: usize,
}

fn quat_to_matrix(q: &[f64; 4]) -> Matrix3<f64> {
    let n = (q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]).sqrt();
    let [w, x, y, z] = q.map(|v| v / n);
    Matrix3::new(
        1.0 - 2.0 * (y * y + z * z),
        2.0 * (x * y - w * z),
        2.0 * (x * z + w * y),
        2.0 * (x * y + w * z),
        1.0 - 2.0 * (x * x + z * z),
        2.0 * (y * z - w * x),
        2.0 * (x * z - w * y),
        2.0 * (y * z + w * x),
        1.0 - 2.0 * (x * x + y * y),
    )
}

fn unpack(x: &State) -> (Pose, Speeds) {
    let quat = [x[3], x[4], x[5], x[6]];
    (
        Pose {
            p: Vector3::new(x[0], x[1], x[2]),
            r: quat_to_matrix(&quat),
            th: [x[7], x[8]],
        },
        Speeds {
            v: Vector3::new(x[9], x[10], x[11]),
            w: Vector3::new(x[12], x[13], x[14]),
            thd: [x[15], x[16]],
        },
    )
}

/// ZYX Euler rates [ψ̇, θ̇, φ̇] from body rates.
pub fn euler_rates(theta: f64, phi: f64, w: &Vector3<f64>) -> [f64; 3] {
    let (sp, cp) = phi.sin_cos();
    let (st, ct) = theta.sin_cos();
    let k = w.y * sp + w.z * cp;
    [k / ct, w.y * cp - w.z * sp, w.x + k * st / ct]
}

/// Body rates from ZYX Euler rates [ψ̇, θ̇, φ̇].
pub fn body_rates(theta: f64, phi: f64, e: [f64; 3]) -> Vector3<f64> {
    let (sp, cp) = phi.sin_cos();
    let (st, ct) = theta.sin_cos();
    let [psid, thd, phid] = e;
    Vector3::new(
        phid - psid * st,
        thd * cp + psid * ct * sp,
        -thd * sp + psid * ct * cp,
    )
}

impl Plant {
    /// At configuration `q` with rates `qd` (paper q order, Euler rates).
    pub fn new(p: PlantParams, q: &Q8, qd: &Q8) -> Self {
        let r = euler_zyx_to_matrix(q[3], q[4], q[5]);
        let quat = matrix_to_quaternion(&r);
        let w = body_rates(q[4], q[5], [qd[3], qd[4], qd[5]]);
        let x = State::from_column_slice(&[
            q[0], q[1], q[2], quat[0], quat[1], quat[2], quat[3], q[6], q[7], qd[0], qd[1], qd[2],
            w.x, w.y, w.z, qd[6], qd[7],
        ]);
        Plant {
            p,
            x,
            rotors: RotorState::default(),
            joint_torque: [0.0; 2],
            loss: 1.0,
            time: 0.0,
            accel: Vector3::zeros(),
            contacts: 0,
        }
    }

    pub fn params(&self) -> &PlantParams {
        &self.p
    }

    /// Start with the rotors already at `thrust` (e.g. hover), past the lag.
    pub fn set_rotor_thrust(&mut self, thrust: [f64; 4]) {
        self.rotors = RotorState::settled(thrust.map(|f| f.clamp(0.0, self.p.rotors.max_thrust)));
    }

    pub fn time(&self) -> f64 {
        self.time
    }

    /// Actuator effectiveness: every column of N scaled by `factor`.
    /// The actuator factor in force (1: healthy).
    pub fn actuator_loss(&self) -> f64 {
        self.loss
    }

    pub fn set_actuator_loss(&mut self, factor: f64) {
        self.loss = factor;
    }

    pub fn payload(&self) -> f64 {
        self.p.chain.parts[PAYLOAD].mass
    }

    /// Grasp a payload at rest: generalised momentum M ν is conserved.
    pub fn pick(&mut self, mass: f64) {
        let (pose, speeds) = unpack(&self.x);
        let before = self.p.chain.mass_matrix(&pose) * speeds.to_vec();
        self.p.chain.parts[PAYLOAD].mass += mass;
        let m = self.p.chain.mass_matrix(&pose);
        let nu = m
            .cholesky()
            .expect("mass matrix is positive definite")
            .solve(&before);
        self.set_speeds(&nu);
    }

    /// Let go: the payload leaves with the end-effector's velocity, so the
    /// rest keeps its own (momentum is conserved with the payload counted).
    pub fn release(&mut self) {
        self.p.chain.parts[PAYLOAD].mass = 0.0;
    }

    fn set_speeds(&mut self, nu: &Vec8) {
        for i in 0..8 {
            self.x[9 + i] = nu[i];
        }
    }

    /// Generalised forces of the inputs as they stand, at state `x`.
    fn forces(&self, pose: &Pose, s: &Speeds) -> Vec8 {
        let (thrust, mut torque) = self.rotors.wrench(&self.p.rotors, &s.w, self.loss);
        let mut force = pose.r.column(2) * thrust;
        if let Some(g) = &self.p.ground {
            let (f, t, _) = g.wrench(&pose.p, &pose.r, &s.v, &s.w);
            force += f;
            torque += t;
        }
        let tau = self.joint_torque.map(|t| t * self.loss);
        Vec8::from([
            force.x, force.y, force.z, torque.x, torque.y, torque.z, tau[0], tau[1],
        ])
    }

    fn derivative(&self, x: &State) -> State {
        let (pose, s) = unpack(x);
        let g_vec = Vector3::new(0.0, 0.0, -self.p.gravity);
        let nud = self
            .p
            .chain
            .accelerations(&pose, &s, &g_vec, &self.forces(&pose, &s));
        let (qw, qx, qy, qz) = (x[3], x[4], x[5], x[6]);
        let w = s.w;
        let mut d = State::zeros();
        d[0] = s.v.x;
        d[1] = s.v.y;
        d[2] = s.v.z;
        d[3] = -0.5 * (qx * w.x + qy * w.y + qz * w.z);
        d[4] = 0.5 * (qw * w.x + qy * w.z - qz * w.y);
        d[5] = 0.5 * (qw * w.y + qz * w.x - qx * w.z);
        d[6] = 0.5 * (qw * w.z + qx * w.y - qy * w.x);
        d[7] = s.thd[0];
        d[8] = s.thd[1];
        for i in 0..8 {
            d[9 + i] = nud[i];
        }
        d
    }

    /// The RK4 steps for the next `dt`: the air's count only while every
    /// foot stays more than 1 cm above the ground at the present speed.
    fn substeps_for(&self, dt: f64) -> usize {
        let (Some(air), Some(g)) = (self.p.air_substeps, &self.p.ground) else {
            return self.p.air_substeps.unwrap_or(self.p.substeps);
        };
        let (pose, s) = unpack(&self.x);
        let w_world = pose.r * s.w;
        let clear = g.feet.iter().all(|f| {
            let arm = pose.r * Vector3::from(*f);
            let reach = (s.v + w_world.cross(&arm)).norm() * dt;
            (pose.p + arm).z > 0.01 + reach
        });
        if clear {
            air
        } else {
            self.p.substeps
        }
    }

    /// Advance by `dt` holding the inputs u = [F1..F4, τ1, τ2] (saturated
    /// here: the plant cannot exceed its actuators).
    pub fn step(&mut self, dt: f64, u: &[f64; 6]) {
        let v0 = Vector3::new(self.x[9], self.x[10], self.x[11]);
        let n = self.substeps_for(dt).max(1);
        let h = dt / n as f64;
        let cmd = [u[0], u[1], u[2], u[3]];
        for k in 0..2 {
            let lim = self.p.joint_torque_limit[k];
            self.joint_torque[k] = if u[4 + k].is_finite() {
                u[4 + k].clamp(-lim, lim)
            } else {
                0.0
            };
        }
        for _ in 0..n {
            self.rotors.advance(&self.p.rotors, &cmd, h);
            let x = self.x;
            let k1 = self.derivative(&x);
            let k2 = self.derivative(&(x + k1 * (0.5 * h)));
            let k3 = self.derivative(&(x + k2 * (0.5 * h)));
            let k4 = self.derivative(&(x + k3 * h));
            self.x = x + (k1 + k2 * 2.0 + k3 * 2.0 + k4) * (h / 6.0);
            let norm = (self.x[3] * self.x[3]
                + self.x[4] * self.x[4]
                + self.x[5] * self.x[5]
                + self.x[6] * self.x[6])
                .sqrt();
            for i in 3..7 {
                self.x[i] /= norm;
            }
        }
        if let Some(g) = &self.p.ground {
            let (pose, s) = unpack(&self.x);
            self.contacts = g.wrench(&pose.p, &pose.r, &s.v, &s.w).2;
        }
        self.time += dt;
        let v1 = Vector3::new(self.x[9], self.x[10], self.x[11]);
        // What an IMU integrates over the step.
        self.accel = (v1 - v0) / dt;
    }

    /// q = [x, y, z, ψ, θ, φ, θ1, θ2].
    pub fn q(&self) -> Q8 {
        let (pose, _) = unpack(&self.x);
        let [psi, theta, phi] = matrix_to_euler_zyx(&pose.r);
        Q8::from([
            pose.p.x, pose.p.y, pose.p.z, psi, theta, phi, pose.th[0], pose.th[1],
        ])
    }

    /// q̇ with Euler-angle rates.
    pub fn qd(&self) -> Q8 {
        let (pose, s) = unpack(&self.x);
        let [_, theta, phi] = matrix_to_euler_zyx(&pose.r);
        let e = euler_rates(theta, phi, &s.w);
        Q8::from([s.v.x, s.v.y, s.v.z, e[0], e[1], e[2], s.thd[0], s.thd[1]])
    }

    /// Body rates (FLU), rad/s.
    pub fn body_rates(&self) -> Vector3<f64> {
        Vector3::new(self.x[12], self.x[13], self.x[14])
    }

    /// Body attitude (world from body).
    pub fn attitude(&self) -> Matrix3<f64> {
        unpack(&self.x).0.r
    }

    /// Mean linear acceleration of the body over the last step, world frame.
    pub fn accel(&self) -> Vector3<f64> {
        self.accel
    }

    /// Feet on the ground after the last step.
    pub fn contacts(&self) -> usize {
        self.contacts
    }

    pub fn rotor_thrust(&self) -> [f64; 4] {
        self.rotors.thrust
    }

    pub fn joint_torque(&self) -> [f64; 2] {
        self.joint_torque
    }

    pub fn end_effector(&self) -> (Vector3<f64>, Matrix3<f64>) {
        self.p.chain.end_effector(&unpack(&self.x).0)
    }

    /// End-effector velocity, world frame.
    pub fn end_effector_velocity(&self) -> Vector3<f64> {
        let (pose, s) = unpack(&self.x);
        self.p.chain.end_effector_jacobian(&pose) * s.to_vec()
    }

    /// (kinetic, potential) energy, J.
    pub fn energy(&self) -> (f64, f64) {
        let (pose, s) = unpack(&self.x);
        self.p.chain.energy(&pose, &s, self.p.gravity)
    }

    /// Linear and angular (about the world origin) momentum.
    pub fn momentum(&self) -> (Vector3<f64>, Vector3<f64>) {
        let (pose, s) = unpack(&self.x);
        self.p.chain.momentum(&pose, &s)
    }

    /// ν̇ at the current state with inputs `u` (for checks against (12)–(17)).
    pub fn accelerations_for(&mut self, u: &[f64; 6]) -> Vec8 {
        self.rotors = RotorState::settled([u[0], u[1], u[2], u[3]]);
        self.joint_torque = [u[4], u[5]];
        let (pose, s) = unpack(&self.x);
        let g_vec = Vector3::new(0.0, 0.0, -self.p.gravity);
        self.p
            .chain
            .accelerations(&pose, &s, &g_vec, &self.forces(&pose, &s))
    }

    /// M of M ν̇ + h = Q at the current configuration (ν = [v, ω_body, θ̇]).
    pub fn mass_matrix(&self) -> multibody::Mat8 {
        self.p.chain.mass_matrix(&unpack(&self.x).0)
    }

    /// Inputs that hold the plant still where it is (it must be at rest with
    /// a level body): rotor forces as delivered (before the actuator
    /// factor) and joint torques, or None when no input does.
    pub fn hover_inputs(&mut self) -> Option<[f64; 6]> {
        let saved = (self.rotors, self.joint_torque);
        let a0 = self.accelerations_for(&[0.0; 6]);
        let cols: Vec<Vec8> = (0..6)
            .map(|k| {
                let mut u = [0.0; 6];
                u[k] = 1.0;
                self.accelerations_for(&u) - a0
            })
            .collect();
        (self.rotors, self.joint_torque) = saved;
        // Rows z, ωx, ωy, ωz, θ̈1, θ̈2; a level thrust cannot move x or y.
        let rows = [2, 3, 4, 5, 6, 7];
        let m = nalgebra::Matrix6::from_fn(|i, k| cols[k][rows[i]]);
        let rhs = nalgebra::Vector6::from_fn(|i, _| -a0[rows[i]]);
        let u = m.lu().solve(&rhs)?;
        Some(std::array::from_fn(|k| u[k]))
    }

    /// Base pose and speeds (for checks).
    pub fn pose_and_speeds(&self) -> (Pose, Speeds) {
        unpack(&self.x)
    }
}
