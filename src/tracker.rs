//! The IK tracking algorithm of Fig. 4: from an end-effector reference to a
//! flyable (q, q̇, q̈) trajectory, one step of Δt at a time.
//!
//! The algebraic IK needs σb = [θ, φ]; σb is fixed by the nonholonomic
//! constraints (23)–(24), which need q̈. Each step therefore uses σb, σ̇b, σ̈b
//! from the previous step (a one-step lag), solves the IK for ζr, gets ζ̇r, ζ̈r,
//! and evaluates (23)–(24) for the σb of the next step. Two ways to get ζ̇r, ζ̈r:
//!
//! - [`TrackerMethod::Paper`]: backward differences of ζr, as printed;
//! - [`TrackerMethod::Exact`]: the velocity kinematics (7)–(9),
//!   ζ̇ = Jζ⁻¹(ve − Jσ σ̇) and ζ̈ = Jζ⁻¹(ae − J̇q̇ − Jσ σ̈), using the
//!   reference's analytic derivatives.
//!
//! In both, σ̇b and σ̈b are backward differences of σb. FK of every output q is
//! the reference to rounding (ζr is solved for the σb that is output with it).
//! The residuals of (23)–(24), reported per step, are the one-step lag plus,
//! for the exact method, the quasi-static term it neglects (≈ ℓσ̈b/g, not small
//! at high speed); docs/kinematics.md has the figures.

use crate::config::{Config, TrackerMethod};
use crate::kinematics::{
    arm_force_on_body, constraint_residuals, ee_motion, idx, jacobian, sigma_from_thrust_direction,
    solve_ik, specific_thrust, ArmGeometry, ArmMass, ConstraintError, IkCase, IkError, IkHint,
    JointLimits, Q8,
};
use crate::trajectory::EeReference;
use nalgebra::{Matrix3, Vector3};

/// Everything the tracker needs from the configuration.
#[derive(Debug, Clone, PartialEq)]
pub struct TrackerParams {
    pub method: TrackerMethod,
    pub dt: f64,
    pub geometry: ArmGeometry,
    pub arm_mass: ArmMass,
    /// Body mass without the arm, kg.
    pub body_mass: f64,
    pub gravity: f64,
    pub limits: Option<JointLimits>,
    pub singular_tol: f64,
    /// Joint-1 angle the first root is chosen near.
    pub initial_theta1: f64,
}

impl TrackerParams {
    /// The specific thrust of (23)–(24) for the motion (q, q̇, q̈), and the
    /// σb it implies.
    pub fn implied_sigma(
        &self,
        q: &Q8,
        qd: &Q8,
        qdd: &Q8,
    ) -> (Vector3<f64>, Result<[f64; 2], ConstraintError>) {
        let f_arm = arm_force_on_body(&self.geometry, &self.arm_mass, q, qd, qdd, self.gravity);
        let f = specific_thrust(
            &Vector3::new(qdd[0], qdd[1], qdd[2]),
            &f_arm,
            self.body_mass,
            self.gravity,
        );
        (f, sigma_from_thrust_direction(&f, q[idx::PSI]))
    }

    pub fn from_config(c: &Config) -> Self {
        TrackerParams {
            method: c.ik.method,
            dt: c.ik.dt,
            geometry: c.arm_geometry(),
            arm_mass: ArmMass {
                m0: c.arm.m0,
                m1: c.arm.m1,
                m2: c.arm.m2,
                f1: c.arm.link1_com_fraction,
                f2: c.arm.link2_com_fraction,
                payload: 0.0,
            },
            body_mass: c.vehicle.mass,
            gravity: c.environment.gravity,
            limits: Some(JointLimits {
                theta1: c.limits.theta1,
                theta2: c.limits.theta2,
            }),
            singular_tol: c.ik.singular_tol,
            initial_theta1: c.ik.initial_theta1,
        }
    }
}

/// One step's result.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrackPoint {
    pub q: Q8,
    pub qd: Q8,
    pub qdd: Q8,
    pub case: IkCase,
    /// Residuals of (23) and (24), as printed, for this (q, q̇, q̈).
    pub residual: [f64; 2],
    /// Specific thrust f of (23)–(24), m/s², world frame.
    pub specific_thrust: Vector3<f64>,
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum TrackError {
    #[error("inverse kinematics: {0}")]
    Ik(#[from] IkError),
    #[error("constraints (23)-(24): {0}")]
    Constraint(#[from] ConstraintError),
    #[error("velocity kinematics singular (|det J_zeta| = {det:.3e}): the joint-2 axis lies in the plane of yaw and joint 1")]
    SingularJacobian { det: f64 },
}

/// Last three values of a sequence, newest first, for backward differences.
#[derive(Debug, Clone, Copy, Default)]
struct History {
    v: [[f64; 2]; 3],
    len: usize,
}

impl History {
    fn push(&mut self, x: [f64; 2]) {
        self.v = [x, self.v[0], self.v[1]];
        self.len = (self.len + 1).min(3);
    }
    /// First and second backward differences (zero until there is history).
    fn rates(&self, dt: f64) -> ([f64; 2], [f64; 2]) {
        let d = |i: usize| -> [f64; 2] {
            std::array::from_fn(|k| (self.v[i][k] - self.v[i + 1][k]) / dt)
        };
        let first = if self.len >= 2 { d(0) } else { [0.0; 2] };
        let second = if self.len >= 3 {
            let older = d(1);
            std::array::from_fn(|k| (first[k] - older[k]) / dt)
        } else {
            [0.0; 2]
        };
        (first, second)
    }
}

/// The tracker's memory between steps.
#[derive(Debug, Clone)]
pub struct Tracker {
    p: TrackerParams,
    /// σb used with each step's ζr, newest first.
    sigma: History,
    /// Where the next IK solution is looked for.
    hint: IkHint,
    /// Paper method: previous ζr and ζ̇r, and how many ζr have been seen.
    prev_zeta: [f64; 6],
    prev_zeta_d: [f64; 6],
    zeta_seen: usize,
}

/// Assemble q from ζ = [x, y, z, ψ, θ1, θ2] and σ = [θ, φ].
#[inline]
fn assemble(zeta: &[f64; 6], sigma: &[f64; 2]) -> Q8 {
    Q8::from([
        zeta[0], zeta[1], zeta[2], zeta[3], sigma[0], sigma[1], zeta[4], zeta[5],
    ])
}

impl Tracker {
    /// Start at rest with σb = 0, as the paper does.
    pub fn new(p: TrackerParams) -> Self {
        Self::starting_from(p, [0.0, 0.0])
    }

    /// Start at rest with a measured σb.
    pub fn starting_from(p: TrackerParams, sigma0: [f64; 2]) -> Self {
        let mut sigma = History::default();
        sigma.push(sigma0);
        Tracker {
            hint: IkHint::start(p.initial_theta1),
            p,
            sigma,
            prev_zeta: [0.0; 6],
            prev_zeta_d: [0.0; 6],
            zeta_seen: 0,
        }
    }

    pub fn params(&self) -> &TrackerParams {
        &self.p
    }

    /// Set the payload held at the end-effector (kg); it enters Fm,q.
    pub fn set_payload(&mut self, kg: f64) {
        self.p.arm_mass.payload = kg;
    }

    /// σb implied by (23)–(24) for the motion (q, q̇, q̈), and the specific thrust.
    fn constraint(
        &self,
        q: &Q8,
        qd: &Q8,
        qdd: &Q8,
    ) -> (Vector3<f64>, Result<[f64; 2], ConstraintError>) {
        self.p.implied_sigma(q, qd, qdd)
    }

    /// Advance one step of Δt to the reference `r`.
    pub fn step(&mut self, r: &EeReference) -> Result<TrackPoint, TrackError> {
        let dt = self.p.dt;
        let sigma = self.sigma.v[0];
        let (sigma_d, sigma_dd) = self.sigma.rates(dt);
        let p = &self.p;
        let sol = solve_ik(
            &p.geometry,
            &r.p,
            &r.r,
            sigma,
            &self.hint,
            p.limits.as_ref(),
            p.singular_tol,
        )?;
        let zeta = sol.zeta;
        let q = assemble(&zeta, &sigma);
        let (qd, qdd, f, sigma_next) = match self.p.method {
            TrackerMethod::Paper => {
                // Backward differences need two (ζ̇) and three (ζ̈) samples;
                // until then they are zero (start from rest), not impulses.
                let n = self.zeta_seen;
                let zd: [f64; 6] = std::array::from_fn(|i| {
                    if n >= 1 {
                        (zeta[i] - self.prev_zeta[i]) / dt
                    } else {
                        0.0
                    }
                });
                let zdd: [f64; 6] = std::array::from_fn(|i| {
                    if n >= 2 {
                        (zd[i] - self.prev_zeta_d[i]) / dt
                    } else {
                        0.0
                    }
                });
                let (qd, qdd) = (assemble(&zd, &sigma_d), assemble(&zdd, &sigma_dd));
                let (f, next) = self.constraint(&q, &qd, &qdd);
                let next = next?;
                self.prev_zeta = zeta;
                self.prev_zeta_d = zd;
                self.zeta_seen += 1;
                (qd, qdd, f, next)
            }
            TrackerMethod::Exact => {
                // The new σb solves (23)–(24) with σ̇b = σ̈b = 0 (quasi-static in
                // σ only: ζ̇r, ζ̈r are exact). Feeding σ's own differences back,
                // as printed, closes a loop with gain ~ ℓ/(g·Δt²), ℓ ≥ L0 (the
                // pitch lever is larger, ≈ (L1 + L0·S1)/|Sβ|), which diverges
                // (docs/kinematics.md); the output's q̇, q̈ do carry σ̇b, σ̈b.
                if sol.case != IkCase::Regular {
                    // ψ is held by the IK there; the rates cannot split ψ̇ from θ̇2.
                    return Err(TrackError::SingularJacobian { det: 0.0 });
                }
                let kin = RateSolver::new(&self.p.geometry, &q)?;
                let (qd0, qdd0) = kin.rates(&q, &[0.0; 2], &[0.0; 2], r);
                let next = self.constraint(&q, &qd0, &qdd0).1?;
                let (qd, qdd) = kin.rates(&q, &sigma_d, &sigma_dd, r);
                let (f, output_sigma) = self.constraint(&q, &qd, &qdd);
                output_sigma?;
                (qd, qdd, f, next)
            }
        };
        let residual = constraint_residuals(&f, q[idx::PSI], q[idx::THETA], q[idx::PHI]);
        self.sigma.push(sigma_next);
        self.hint = IkHint::continuing(&zeta);
        Ok(TrackPoint {
            q,
            qd,
            qdd,
            case: sol.case,
            residual,
            specific_thrust: f,
        })
    }
}

/// ζ̇ and ζ̈ from the velocity kinematics for given σ̇, σ̈, at one q.
///
/// The angular rows of J involve only ψ, θ, φ, θ1, θ2, so the 6×6 solve splits
/// into a 3×3 one for (ψ, θ1, θ2) followed by the translation.
struct RateSolver<'g> {
    g: &'g ArmGeometry,
    j: nalgebra::SMatrix<f64, 6, 8>,
    lu: nalgebra::LU<f64, nalgebra::U3, nalgebra::U3>,
}

impl<'g> RateSolver<'g> {
    fn new(g: &'g ArmGeometry, q: &Q8) -> Result<Self, TrackError> {
        let j = jacobian(g, q);
        let cols = [idx::PSI, idx::TH1, idx::TH2];
        let a = Matrix3::from_fn(|row, c| j[(3 + row, cols[c])]);
        let lu = a.lu();
        let det = lu.determinant();
        if det.abs() < 1e-9 || !det.is_finite() {
            return Err(TrackError::SingularJacobian { det });
        }
        Ok(RateSolver { g, j, lu })
    }

    /// q with the σ entries of `base` kept and the ζ entries solved so that
    /// J·result equals (lin, ang) plus J·base's σ part.
    fn solve(&self, lin: Vector3<f64>, ang: Vector3<f64>, base: Q8) -> Q8 {
        let z = self.lu.solve(&ang).expect("determinant checked in new");
        let mut out = base;
        out[idx::PSI] = z[0];
        out[idx::TH1] = z[1];
        out[idx::TH2] = z[2];
        let rest = self.j.fixed_rows::<3>(0) * out;
        out[0] = lin.x - rest.x;
        out[1] = lin.y - rest.y;
        out[2] = lin.z - rest.z;
        out
    }

    fn rates(&self, q: &Q8, sigma_d: &[f64; 2], sigma_dd: &[f64; 2], r: &EeReference) -> (Q8, Q8) {
        let mut sig = Q8::zeros();
        sig[idx::THETA] = sigma_d[0];
        sig[idx::PHI] = sigma_d[1];
        let w_sigma = self.j.fixed_rows::<3>(3) * sig;
        let qd = self.solve(r.v, r.w - w_sigma, sig);

        // The end-effector acceleration with ζ̈ = 0 is the bias J̇q̇ + Jσσ̈;
        // ζ̈ supplies the rest.
        let mut sig_dd = Q8::zeros();
        sig_dd[idx::THETA] = sigma_dd[0];
        sig_dd[idx::PHI] = sigma_dd[1];
        let (_, bias) = ee_motion(self.g, q, &qd, &sig_dd);
        let lin = r.a - Vector3::new(bias[0], bias[1], bias[2]);
        let ang = r.wd - Vector3::new(bias[3], bias[4], bias[5]);
        let mut qdd = self.solve(lin, ang, Q8::zeros());
        qdd[idx::THETA] = sigma_dd[0];
        qdd[idx::PHI] = sigma_dd[1];
        (qd, qdd)
    }
}
