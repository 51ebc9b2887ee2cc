//! The vehicle–arm multibody: a floating base carrying two revolute links,
//! by Kane's method.
//!
//! Configuration: base position p (world), base attitude R, joint angles θ1,
//! θ2. Generalised speeds ν = [v (world), ω (body), θ̇1, θ̇2]. Every mass is a
//! [`Part`] rigidly attached to one of the three bodies; for each part the
//! partial velocities Jc (of its centre) and Jω (of its body) give
//! M = Σ m Jcᵀ Jc + Jωᵀ I Jω, and the accelerations at ν̇ = 0 (a forward
//! recursion over the chain) give the bias h, so that M ν̇ + h = Q. Nothing
//! here is specific to the paper's reduced equations (12)–(17); the tests
//! check the plant against them instead.
//!
//! The joint chain (docs/kinematics.md): joint 1 at [0, 0, −L0] in the base,
//! axis +xb, link 1 frame R1 = R·Rx(θ1), running along −y1 for L1; joint 2
//! at the end of link 1, axis +z1, link 2 frame R2 = R1·Rz(θ2), running along
//! −y2 for L2 to the end-effector, whose frame is R2·Rz(−π/2).

use nalgebra::{Cholesky, Matrix3, SMatrix, SVector, Vector3};

pub type Mat8 = SMatrix<f64, 8, 8>;
pub type Vec8 = SVector<f64, 8>;
type Jac = SMatrix<f64, 3, 8>;

/// Which body a part rides on.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum BodyId {
    Base = 0,
    Link1 = 1,
    Link2 = 2,
}

/// A rigid mass: centre at `offset` in its body's frame, inertia about that
/// centre in the same frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Part {
    pub body: BodyId,
    pub mass: f64,
    pub offset: Vector3<f64>,
    pub inertia: Matrix3<f64>,
}

/// Geometry and masses of the chain. `parts[PAYLOAD]` is the held payload.
#[derive(Debug, Clone, PartialEq)]
pub struct Chain {
    pub l0: f64,
    pub l1: f64,
    pub l2: f64,
    pub parts: Vec<Part>,
}

/// Index of the payload in [`Chain::parts`].
pub const PAYLOAD: usize = 4;

/// Where the chain is.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pose {
    pub p: Vector3<f64>,
    pub r: Matrix3<f64>,
    pub th: [f64; 2],
}

/// How fast it moves: ν.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Speeds {
    pub v: Vector3<f64>,
    pub w: Vector3<f64>,
    pub thd: [f64; 2],
}

impl Speeds {
    pub fn to_vec(&self) -> Vec8 {
        Vec8::from([
            self.v.x,
            self.v.y,
            self.v.z,
            self.w.x,
            self.w.y,
            self.w.z,
            self.thd[0],
            self.thd[1],
        ])
    }
    pub fn from_vec(n: &Vec8) -> Self {
        Speeds {
            v: Vector3::new(n[0], n[1], n[2]),
            w: Vector3::new(n[3], n[4], n[5]),
            thd: [n[6], n[7]],
        }
    }
}

fn rx(a: f64) -> Matrix3<f64> {
    let (s, c) = a.sin_cos();
    Matrix3::new(1.0, 0.0, 0.0, 0.0, c, -s, 0.0, s, c)
}

fn rz(a: f64) -> Matrix3<f64> {
    let (s, c) = a.sin_cos();
    Matrix3::new(c, -s, 0.0, s, c, 0.0, 0.0, 0.0, 1.0)
}

/// Frames, velocities and ν̇ = 0 accelerations of the three bodies.
#[derive(Debug, Clone, Copy)]
pub struct Frames {
    /// Body rotations (world).
    pub r: [Matrix3<f64>; 3],
    /// Body origins: base centre, joint 1, joint 2 (world).
    pub o: [Vector3<f64>; 3],
    /// Joint axes (world).
    pub a1: Vector3<f64>,
    pub a2: Vector3<f64>,
    /// Angular velocities (world).
    pub w: [Vector3<f64>; 3],
    /// Angular accelerations at ν̇ = 0.
    pub alpha0: [Vector3<f64>; 3],
    /// Origin accelerations at ν̇ = 0.
    pub acc0: [Vector3<f64>; 3],
}

impl Chain {
    pub fn frames(&self, x: &Pose, n: &Speeds) -> Frames {
        let r0 = x.r;
        let w0 = r0 * n.w;
        let r01 = r0 * Vector3::new(0.0, 0.0, -self.l0);
        let o1 = x.p + r01;
        let a1 = r0.column(0).into_owned();
        let r1 = r0 * rx(x.th[0]);
        let w1 = w0 + a1 * n.thd[0];
        let alpha1 = w0.cross(&a1) * n.thd[0];
        let acc1 = w0.cross(&w0.cross(&r01));
        let r12 = r1 * Vector3::new(0.0, -self.l1, 0.0);
        let o2 = o1 + r12;
        let a2 = r1.column(2).into_owned();
        let r2 = r1 * rz(x.th[1]);
        let w2 = w1 + a2 * n.thd[1];
        let alpha2 = alpha1 + w1.cross(&a2) * n.thd[1];
        let acc2 = acc1 + alpha1.cross(&r12) + w1.cross(&w1.cross(&r12));
        Frames {
            r: [r0, r1, r2],
            o: [x.p, o1, o2],
            a1,
            a2,
            w: [w0, w1, w2],
            alpha0: [Vector3::zeros(), alpha1, alpha2],
            acc0: [Vector3::zeros(), acc1, acc2],
        }
    }

    /// Centre (world) and partial velocities of a part.
    fn part_jacobians(&self, f: &Frames, part: &Part) -> (Vector3<f64>, Vector3<f64>, Jac, Jac) {
        let b = part.body as usize;
        let r_off = f.r[b] * part.offset;
        let c = f.o[b] + r_off;
        let mut jc = Jac::zeros();
        let mut jw = Jac::zeros();
        let from_base = c - f.o[0];
        for k in 0..3 {
            jc[(k, k)] = 1.0;
            let axis = f.r[0].column(k).into_owned();
            jc.set_column(3 + k, &axis.cross(&from_base));
            jw.set_column(3 + k, &axis);
        }
        if b >= 1 {
            jc.set_column(6, &f.a1.cross(&(c - f.o[1])));
            jw.set_column(6, &f.a1);
        }
        if b >= 2 {
            jc.set_column(7, &f.a2.cross(&(c - f.o[2])));
            jw.set_column(7, &f.a2);
        }
        (c, r_off, jc, jw)
    }

    /// M(x) and h(x, ν) of M ν̇ + h = Q, with gravity `g_vec` in h.
    pub fn dynamics(&self, x: &Pose, n: &Speeds, g_vec: &Vector3<f64>) -> (Mat8, Vec8, Frames) {
        let f = self.frames(x, n);
        let mut m = Mat8::zeros();
        let mut h = Vec8::zeros();
        for part in &self.parts {
            if part.mass == 0.0 && part.inertia == Matrix3::zeros() {
                continue;
            }
            let b = part.body as usize;
            let (_, r_off, jc, jw) = self.part_jacobians(&f, part);
            let iw = f.r[b] * part.inertia * f.r[b].transpose();
            let w = f.w[b];
            let a0 = f.acc0[b] + f.alpha0[b].cross(&r_off) + w.cross(&w.cross(&r_off));
            m += jc.transpose() * jc * part.mass + jw.transpose() * iw * jw;
            h += jc.transpose() * ((a0 - g_vec) * part.mass)
                + jw.transpose() * (iw * f.alpha0[b] + w.cross(&(iw * w)));
        }
        (m, h, f)
    }

    /// ν̇ for generalised forces `q_gen`.
    pub fn accelerations(&self, x: &Pose, n: &Speeds, g_vec: &Vector3<f64>, q_gen: &Vec8) -> Vec8 {
        let (m, h, _) = self.dynamics(x, n, g_vec);
        let rhs = q_gen - h;
        match Cholesky::new(m) {
            Some(ch) => ch.solve(&rhs),
            None => m.lu().solve(&rhs).unwrap_or_else(Vec8::zeros),
        }
    }

    /// M at a configuration.
    pub fn mass_matrix(&self, x: &Pose) -> Mat8 {
        let zero = Speeds {
            v: Vector3::zeros(),
            w: Vector3::zeros(),
            thd: [0.0; 2],
        };
        self.dynamics(x, &zero, &Vector3::zeros()).0
    }

    /// Kinetic and potential energy (J), potential zero at z = 0.
    pub fn energy(&self, x: &Pose, n: &Speeds, g: f64) -> (f64, f64) {
        let f = self.frames(x, n);
        let nv = n.to_vec();
        let (mut ke, mut pe) = (0.0, 0.0);
        for part in &self.parts {
            let b = part.body as usize;
            let (c, _, jc, jw) = self.part_jacobians(&f, part);
            let v = jc * nv;
            let w = jw * nv;
            let iw = f.r[b] * part.inertia * f.r[b].transpose();
            ke += 0.5 * part.mass * v.norm_squared() + 0.5 * w.dot(&(iw * w));
            pe += part.mass * g * c.z;
        }
        (ke, pe)
    }

    /// Linear momentum and angular momentum about the world origin.
    pub fn momentum(&self, x: &Pose, n: &Speeds) -> (Vector3<f64>, Vector3<f64>) {
        let f = self.frames(x, n);
        let nv = n.to_vec();
        let (mut p, mut l) = (Vector3::zeros(), Vector3::zeros());
        for part in &self.parts {
            let b = part.body as usize;
            let (c, _, jc, jw) = self.part_jacobians(&f, part);
            let v = jc * nv * part.mass;
            let iw = f.r[b] * part.inertia * f.r[b].transpose();
            p += v;
            l += c.cross(&v) + iw * (jw * nv);
        }
        (p, l)
    }

    /// End-effector position and frame (world).
    pub fn end_effector(&self, x: &Pose) -> (Vector3<f64>, Matrix3<f64>) {
        let zero = Speeds {
            v: Vector3::zeros(),
            w: Vector3::zeros(),
            thd: [0.0; 2],
        };
        let f = self.frames(x, &zero);
        let p = f.o[2] + f.r[2] * Vector3::new(0.0, -self.l2, 0.0);
        (p, f.r[2] * rz(-std::f64::consts::FRAC_PI_2))
    }

    /// End-effector partial velocity Jc (for the payload's momentum).
    pub fn end_effector_jacobian(&self, x: &Pose) -> SMatrix<f64, 3, 8> {
        let zero = Speeds {
            v: Vector3::zeros(),
            w: Vector3::zeros(),
            thd: [0.0; 2],
        };
        let f = self.frames(x, &zero);
        let tip = Part {
            body: BodyId::Link2,
            mass: 0.0,
            offset: Vector3::new(0.0, -self.l2, 0.0),
            inertia: Matrix3::zeros(),
        };
        self.part_jacobians(&f, &tip).2
    }

    /// The centre of a point on the base (world) and its partial velocity.
    pub fn base_point(&self, x: &Pose, offset: &Vector3<f64>) -> Vector3<f64> {
        x.p + x.r * offset
    }
}
