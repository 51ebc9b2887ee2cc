//! The exact planner: σb = [θ, φ] over a whole trajectory at once, as a
//! boundary-value problem, so that the constraints (23)–(24) hold at every
//! sample, at any speed the rotors allow.
//!
//! The tracker of Fig. 4 takes σb one step behind and quasi-statically;
//! linearised, (24) is θ − (ℓ/g)θ̈ = u(t), whose only bounded solution is
//! non-causal (the body tilts before the end-effector moves), so no causal
//! step-by-step scheme satisfies it at speed. Here the unknowns are σ at
//! every sample; for each, the closed-form IK gives ζ; q̇ and q̈ are central
//! differences of q (forward ones make Newton diverge); the residual at a
//! sample is σ minus the σ that (23)–(24) give for that (q, q̇, q̈). Each
//! residual involves three neighbouring samples, so the Jacobian is block
//! tridiagonal (2×2 blocks): it is found by finite differences three
//! samples apart and solved by block elimination, O(N) per Newton step.
//! The trajectory is padded with rest at both ends, where σ is level.

use crate::dry_run::FlightLimits;
use crate::kinematics::{
    constraint_residuals, idx, sigma_jacobian, solve_ik, ConstraintError, IkError, IkHint, Q8,
};
use crate::tracker::{TrackPoint, TrackerParams};
use crate::trajectory::Trajectory;
use nalgebra::{Matrix2, Matrix2x3, Vector2, Vector3};

/// How the planner runs.
#[derive(Debug, Clone, PartialEq)]
pub struct PlanOptions {
    /// Rest added before and after the trajectory, s (several 1/λ ≈ 0.1 s).
    pub pad: f64,
    /// Newton stops when every residual is below this (rad).
    pub tol: f64,
    pub max_iterations: usize,
}

impl Default for PlanOptions {
    fn default() -> Self {
        PlanOptions {
            pad: 1.0,
            // The rounding floor of the second differences is ~5e-11.
            tol: 1e-10,
            max_iterations: 20,
        }
    }
}

/// A chord step that leaves more than this share of the residual asks
/// for a new Jacobian.
const CHORD_RATIO: f64 = 0.1;

/// Below this, a Newton step that no longer halves the residual means
/// rounding has been reached.
const FLOOR: f64 = 1e-8;

/// The plan: one point per sample of the padded trajectory.
#[derive(Debug, Clone)]
pub struct Plan {
    /// Trajectory time of each point (negative in the leading pad).
    pub t: Vec<f64>,
    pub points: Vec<TrackPoint>,
    pub iterations: usize,
    /// Largest residual of (23)–(24) as printed, over the samples.
    pub max_residual: f64,
}

impl Plan {
    /// Seconds the plan starts before the trajectory (its leading pad):
    /// the body tilts ahead of the end-effector, (24)'s only bounded
    /// solution being non-causal, so a planned flight begins this early.
    pub fn lead_in(&self) -> f64 {
        self.t.first().map_or(0.0, |t0| (-t0).max(0.0))
    }

    /// Seconds the plan goes on after a trajectory of `duration` ends.
    pub fn run_out(&self, duration: f64) -> f64 {
        self.t.last().map_or(0.0, |t1| (t1 - duration).max(0.0))
    }

    /// The point at trajectory time `t`, linear between samples (ψ's
    /// samples never wrap between neighbours: the IK continues its branch);
    /// before the first and after the last, the pads' rest.
    pub fn at(&self, t: f64) -> TrackPoint {
        let n = self.t.len();
        if n < 2 || !t.is_finite() {
            return self.points[0];
        }
        let dt = self.t[1] - self.t[0];
        let x = ((t - self.t[0]) / dt).clamp(0.0, (n - 1) as f64);
        let i = (x.floor() as usize).min(n - 2);
        let w = x - i as f64;
        let (a, b) = (&self.points[i], &self.points[i + 1]);
        let mix = |u: &Q8, v: &Q8| u * (1.0 - w) + v * w;
        TrackPoint {
            q: mix(&a.q, &b.q),
            qd: mix(&a.qd, &b.qd),
            qdd: mix(&a.qdd, &b.qdd),
            case: a.case,
            residual: [0, 1].map(|c| a.residual[c] * (1.0 - w) + b.residual[c] * w),
            specific_thrust: a.specific_thrust * (1.0 - w) + b.specific_thrust * w,
        }
    }
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PlanError {
    #[error("at t = {t:.3} s: inverse kinematics: {e}")]
    Ik { t: f64, e: IkError },
    #[error("at t = {t:.3} s: constraints (23)-(24): {e}")]
    Constraint { t: f64, e: ConstraintError },
    #[error(
        "Newton did not converge in {iterations} iterations (largest residual {residual:.3e} rad)"
    )]
    NoConvergence { iterations: usize, residual: f64 },
    #[error("the Jacobian is singular at t = {t:.3} s")]
    Singular { t: f64 },
}

/// The end-effector poses at every sample, and the IK at given σ.
struct Problem<'a> {
    p: &'a TrackerParams,
    t: Vec<f64>,
    poses: Vec<(Vector3<f64>, nalgebra::Matrix3<f64>)>,
}

impl Problem<'_> {
    /// q at sample k for σ, the IK continuing from `near` (its branch).
    fn q_at(&self, k: usize, sigma: [f64; 2], near: &IkHint) -> Result<(Q8, IkHint), PlanError> {
        let p = self.p;
        let (pe, re) = &self.poses[k];
        let sol = solve_ik(
            &p.geometry,
            pe,
            re,
            sigma,
            near,
            // Newton's iterates may pass outside; the plan is checked.
            None,
            p.singular_tol,
        )
        .map_err(|e| PlanError::Ik { t: self.t[k], e })?;
        let z = sol.zeta;
        let q = Q8::from([z[0], z[1], z[2], z[3], sigma[0], sigma[1], z[4], z[5]]);
        Ok((q, IkHint::continuing(&z)))
    }

    /// (q̇, q̈) at an interior sample by central differences.
    fn rates(&self, prev: &Q8, q: &Q8, next: &Q8) -> (Q8, Q8) {
        let dt = self.p.dt;
        (
            (next - prev) / (2.0 * dt),
            (next - 2.0 * q + prev) / (dt * dt),
        )
    }

    /// The specific thrust and the σ that (23)–(24) give for (q, q̇, q̈).
    fn implied(
        &self,
        k: usize,
        q: &Q8,
        qd: &Q8,
        qdd: &Q8,
    ) -> Result<(Vector3<f64>, [f64; 2]), PlanError> {
        let (f, s) = self.p.implied_sigma(q, qd, qdd);
        let s = s.map_err(|e| PlanError::Constraint { t: self.t[k], e })?;
        Ok((f, s))
    }

    /// The specific thrust and implied σ at interior sample k.
    fn implied_at(&self, k: usize, qs: &[Q8]) -> Result<(Vector3<f64>, [f64; 2]), PlanError> {
        let (qd, qdd) = self.rates(&qs[k - 1], &qs[k], &qs[k + 1]);
        self.implied(k, &qs[k], &qd, &qdd)
    }

    /// Residuals at every sample for the q's: σ minus the implied σ
    /// inside, σ itself (level at rest) at the two ends.
    fn residuals(&self, qs: &[Q8]) -> Result<Vec<Vector2<f64>>, PlanError> {
        let n = qs.len();
        let mut r = vec![Vector2::zeros(); n];
        r[0] = Vector2::new(qs[0][idx::THETA], qs[0][idx::PHI]);
        r[n - 1] = Vector2::new(qs[n - 1][idx::THETA], qs[n - 1][idx::PHI]);
        for (k, rk) in r.iter_mut().enumerate().take(n - 1).skip(1) {
            *rk = self.residual_at(k, qs)?;
        }
        Ok(r)
    }

    fn residual_at(&self, k: usize, qs: &[Q8]) -> Result<Vector2<f64>, PlanError> {
        let (_, s) = self.implied_at(k, qs)?;
        Ok(Vector2::new(
            qs[k][idx::THETA] - s[0],
            qs[k][idx::PHI] - s[1],
        ))
    }
}

/// Plan `traj` at the tracker's Δt with `p`'s model. Newton starts from
/// level (the helix converges so up to its tilt limit, 11×, in at most 6
/// steps); should that be too far from the answer (a full step asking for
/// an orientation the IK cannot reach), the same path is planned at 1×
/// first and sped up by steps of SPEED_STEP, each plan, rescaled, the next
/// one's start.
pub fn plan(traj: &Trajectory, p: &TrackerParams, o: &PlanOptions) -> Result<Plan, PlanError> {
    let direct = plan_from(traj, p, o, None);
    if direct.is_ok() || traj.speed <= 1.0 {
        return direct;
    }
    let mut speed = 1.0;
    let mut done = plan_from(&traj.clone().with_speed(speed), p, o, None)?;
    let mut iterations = done.iterations;
    while speed < traj.speed {
        let next = (speed * SPEED_STEP).min(traj.speed);
        let guess = Guess {
            plan: &done,
            ratio: next / speed,
        };
        done = plan_from(&traj.clone().with_speed(next), p, o, Some(guess))?;
        iterations += done.iterations;
        speed = next;
    }
    done.iterations = iterations;
    Ok(done)
}

/// The largest total thrust, N, of a plan for a body of `body_mass` kg.
pub fn max_thrust(plan: &Plan, body_mass: f64) -> f64 {
    plan.points
        .iter()
        .map(|x| body_mass * x.specific_thrust.norm())
        .fold(0.0, f64::max)
}

/// Whether a plan stays inside the tilt and thrust limits.
pub fn within(plan: &Plan, p: &TrackerParams, limits: &FlightLimits) -> bool {
    max_tilt(plan) <= limits.max_tilt && max_thrust(plan, p.body_mass) <= limits.max_thrust
}

/// The largest tilt, rad, of a plan.
pub fn max_tilt(plan: &Plan) -> f64 {
    plan.points
        .iter()
        .map(|x| {
            (x.q[idx::THETA].cos() * x.q[idx::PHI].cos())
                .clamp(-1.0, 1.0)
                .acos()
        })
        .fold(0.0, f64::max)
}

/// The highest speed factor of `traj`'s path with a plan inside the joint,
/// tilt and thrust limits: sped up from 1× by SPEED_STEP while plans come,
/// then bisected (four halvings) between the last that came and the first
/// that did not. None if even 1× has none. A failed plan is no proof that
/// none exists; on the helix the search ends at the tilt limit.
pub fn highest_speed(
    traj: &Trajectory,
    p: &TrackerParams,
    o: &PlanOptions,
    limits: &FlightLimits,
    up_to: f64,
) -> Option<(f64, Plan)> {
    let ok = |plan: Result<Plan, PlanError>| plan.ok().filter(|x| within(x, p, limits));
    let mut good = ok(plan_from(&traj.clone().with_speed(1.0), p, o, None)).map(|x| (1.0, x))?;
    let mut bad = None;
    while good.0 < up_to {
        let next = (good.0 * SPEED_STEP).min(up_to);
        let guess = Guess {
            plan: &good.1,
            ratio: next / good.0,
        };
        match ok(plan_from(&traj.clone().with_speed(next), p, o, Some(guess))) {
            Some(x) => good = (next, x),
            None => {
                bad = Some(next);
                break;
            }
        }
    }
    if let Some(mut hi) = bad {
        for _ in 0..4 {
            let mid = 0.5 * (good.0 + hi);
            let guess = Guess {
                plan: &good.1,
                ratio: mid / good.0,
            };
            match ok(plan_from(&traj.clone().with_speed(mid), p, o, Some(guess))) {
                Some(x) => good = (mid, x),
                None => hi = mid,
            }
        }
    }
    Some(good)
}

/// Each speed-up of the continuation.
const SPEED_STEP: f64 = 1.15;

/// A plan of the same path at `1/ratio` of the speed, as a start.
struct Guess<'a> {
    plan: &'a Plan,
    ratio: f64,
}

impl Guess<'_> {
    /// σ at time t of the faster plan: the slower one's at the same point
    /// of the path, tilted by the square of the speed-up (σ follows the
    /// accelerations).
    fn sigma(&self, t: f64) -> [f64; 2] {
        let ts = &self.plan.t;
        if ts.len() < 2 {
            return [0.0; 2];
        }
        let at = (t * self.ratio).clamp(ts[0], ts[ts.len() - 1]);
        let dt = ts[1] - ts[0];
        let i = (((at - ts[0]) / dt).floor() as usize).min(ts.len() - 2);
        let w = (at - ts[i]) / dt;
        let q = |k: usize| self.plan.points[k].q;
        let k2 = self.ratio * self.ratio;
        [idx::THETA, idx::PHI].map(|c| ((1.0 - w) * q(i)[c] + w * q(i + 1)[c]) * k2)
    }
}

fn plan_from(
    traj: &Trajectory,
    p: &TrackerParams,
    o: &PlanOptions,
    guess: Option<Guess>,
) -> Result<Plan, PlanError> {
    let dt = p.dt;
    let pad = (o.pad / dt).ceil() as usize;
    let body = (traj.duration() / dt).round() as usize + 1;
    let n = body + 2 * pad;
    let t: Vec<f64> = (0..n).map(|k| (k as f64 - pad as f64) * dt).collect();
    let duration = traj.duration();
    let poses = t
        .iter()
        .map(|&tk| {
            let r = traj.sample(tk.clamp(0.0, duration));
            (r.p, r.r)
        })
        .collect();
    let prob = Problem { p, t, poses };
    let mut hints = vec![IkHint::start(p.initial_theta1); n];
    let mut iterations = 0;
    // From level (or the slower plan): with the Jacobian's σ(f, ψ) taken
    // analytically, Newton converges from there at every speed the tilt
    // limit allows, so no better start is needed.
    let mut sigma = match &guess {
        Some(g) => prob.t.iter().map(|&t| g.sigma(t)).collect(),
        None => vec![[0.0; 2]; n],
    };
    newton(&prob, &mut sigma, &mut hints, o, &mut iterations)?;
    let qs = solve_all(&prob, &sigma, &mut hints)?;
    finish(&prob, &qs, iterations)
}

/// Newton from `sigma` until the residuals are at `o.tol` or rounding.
fn newton(
    prob: &Problem,
    sigma: &mut Vec<[f64; 2]>,
    hints: &mut [IkHint],
    o: &PlanOptions,
    iterations: &mut usize,
) -> Result<(), PlanError> {
    let mut qs = solve_all(prob, sigma, hints)?;
    let mut r = prob.residuals(&qs)?;
    let mut last = f64::INFINITY;
    let mut own = 0;
    // The Jacobian is kept while it still divides the residual by three
    // or more per step (a chord step costs one IK pass; a new Jacobian, 7).
    let mut blocks: Option<Vec<[Matrix2<f64>; 3]>> = None;
    loop {
        let worst = r.iter().map(|v| v.amax()).fold(0.0, f64::max);
        // Done, or at the rounding floor of the second differences
        // (~1e-16/Δt² in q̈): no longer halving.
        if worst < o.tol || (worst < FLOOR && worst > 0.5 * last) {
            break;
        }
        if worst > CHORD_RATIO * last {
            blocks = None;
        }
        last = worst;
        if own == o.max_iterations {
            return Err(PlanError::NoConvergence {
                iterations: own,
                residual: worst,
            });
        }
        own += 1;
        *iterations += 1;
        if blocks.is_none() {
            blocks = Some(jacobian(prob, sigma, hints, &qs)?);
        }
        let a = blocks.as_ref().expect("set above");
        let step = solve_tridiagonal(a, &r).ok_or_else(|| PlanError::Singular { t: prob.t[0] })?;
        let (s, q, new_r) = match damped_step(prob, sigma, hints, &step, norm(&r)) {
            Ok(x) => x,
            // Rounding: no step helps any more.
            Err(_) if worst < FLOOR => break,
            Err(e) => return Err(e),
        };
        *sigma = s;
        qs = q;
        r = new_r;
        for k in 1..qs.len() {
            hints[k] = IkHint::continuing(&zeta_of(&qs[k - 1]));
        }
    }
    Ok(())
}

fn norm(r: &[Vector2<f64>]) -> f64 {
    r.iter().map(|v| v.norm_squared()).sum::<f64>().sqrt()
}

fn zeta_of(q: &Q8) -> [f64; 6] {
    [
        q[idx::X],
        q[idx::Y],
        q[idx::Z],
        q[idx::PSI],
        q[idx::TH1],
        q[idx::TH2],
    ]
}

/// σ at every sample, its q's and its residuals.
type Iterate = (Vec<[f64; 2]>, Vec<Q8>, Vec<Vector2<f64>>);

/// The Newton step, halved until the residuals' norm falls and every
/// sample has an IK and an upward thrust (far from the solution, at high
/// speed, a full step can ask for neither).
fn damped_step(
    prob: &Problem,
    sigma: &[[f64; 2]],
    hints: &[IkHint],
    step: &[Vector2<f64>],
    before: f64,
) -> Result<Iterate, PlanError> {
    let mut alpha = 1.0;
    let mut last_err = None;
    for _ in 0..30 {
        let trial: Vec<[f64; 2]> = sigma
            .iter()
            .zip(step)
            .map(|(s, d)| [s[0] - alpha * d[0], s[1] - alpha * d[1]])
            .collect();
        let mut h = hints.to_vec();
        match solve_all(prob, &trial, &mut h).and_then(|qs| Ok((prob.residuals(&qs)?, qs))) {
            Ok((r, qs)) if norm(&r) < before => return Ok((trial, qs, r)),
            Ok(_) => {}
            Err(e) => last_err = Some(e),
        }
        alpha *= 0.5;
    }
    // No step along Newton's direction helps: stalled.
    Err(last_err.unwrap_or(PlanError::NoConvergence {
        iterations: 0,
        residual: before,
    }))
}

/// IK at every sample, each continuing from the previous one's branch.
fn solve_all(
    prob: &Problem,
    sigma: &[[f64; 2]],
    hints: &mut [IkHint],
) -> Result<Vec<Q8>, PlanError> {
    let mut qs = Vec::with_capacity(sigma.len());
    let mut near = hints[0];
    for (k, s) in sigma.iter().enumerate() {
        let (q, next) = prob.q_at(k, *s, &near)?;
        hints[k] = near;
        near = next;
        qs.push(q);
    }
    Ok(qs)
}

/// The Jacobian's blocks (below, on, above the diagonal) per row. σ is
/// moved at every third sample at once, so each residual sees exactly one
/// of its three samples move. Only the smooth parts of the residual
/// σ − σ(f, ψ) are differenced: f (affine in q̈) and ψ; σ(f, ψ) goes
/// through its analytic derivatives. Differencing the whole residual
/// instead, the atan2s' curvature times the h/Δt² that f moves by spoils
/// the blocks (Newton then stalls past 7× on the helix).
fn jacobian(
    prob: &Problem,
    sigma: &[[f64; 2]],
    hints: &[IkHint],
    qs: &[Q8],
) -> Result<Vec<[Matrix2<f64>; 3]>, PlanError> {
    const H: f64 = 1e-7;
    let n = qs.len();
    let mut base = vec![(Vector3::zeros(), Matrix2x3::zeros(), Vector2::zeros()); n];
    for k in 1..n - 1 {
        let (f, _) = prob.implied_at(k, qs)?;
        let (d_f, d_psi) = sigma_jacobian(&f, qs[k][idx::PSI]);
        base[k] = (f, d_f, d_psi);
    }
    let mut blocks = vec![[Matrix2::zeros(); 3]; n];
    blocks[0][1] = Matrix2::identity();
    blocks[n - 1][1] = Matrix2::identity();
    let mut moved = qs.to_vec();
    for colour in 0..3 {
        for c in 0..2 {
            for j in (colour..n).step_by(3) {
                let mut s = sigma[j];
                s[c] += H;
                moved[j] = prob.q_at(j, s, &hints[j])?.0;
            }
            for k in 1..n - 1 {
                // Which of k-1, k, k+1 moved: that block of the row.
                let which = if (k - 1) % 3 == colour {
                    0
                } else if k % 3 == colour {
                    1
                } else {
                    2
                };
                let (f0, d_f, d_psi) = &base[k];
                let (f, _) = prob.implied_at(k, &moved)?;
                let dq = (moved[k] - qs[k]) / H;
                let d = Vector2::new(dq[idx::THETA], dq[idx::PHI])
                    - d_f * ((f - f0) / H)
                    - d_psi * dq[idx::PSI];
                blocks[k][which].set_column(c, &d);
            }
            for j in (colour..n).step_by(3) {
                moved[j] = qs[j];
            }
        }
    }
    Ok(blocks)
}

/// Solves the block-tridiagonal system A·x = r (blocks: [below, on,
/// above] per row) by block elimination.
fn solve_tridiagonal(a: &[[Matrix2<f64>; 3]], r: &[Vector2<f64>]) -> Option<Vec<Vector2<f64>>> {
    let n = a.len();
    let mut c = vec![Matrix2::zeros(); n];
    let mut d = vec![Vector2::zeros(); n];
    let inv = a[0][1].try_inverse()?;
    c[0] = inv * a[0][2];
    d[0] = inv * r[0];
    for k in 1..n {
        let m = a[k][1] - a[k][0] * c[k - 1];
        let inv = m.try_inverse()?;
        c[k] = inv * a[k][2];
        d[k] = inv * (r[k] - a[k][0] * d[k - 1]);
    }
    let mut x = d;
    for k in (0..n - 1).rev() {
        x[k] = x[k] - c[k] * x[k + 1];
    }
    Some(x)
}

/// The plan's points: q, q̇, q̈ (central differences, one-sided zeros at
/// the padded ends, which are at rest) and the residuals as printed.
fn finish(prob: &Problem, qs: &[Q8], iterations: usize) -> Result<Plan, PlanError> {
    let n = qs.len();
    let mut points = Vec::with_capacity(n);
    let mut max_residual: f64 = 0.0;
    for k in 0..n {
        if let Some(l) = &prob.p.limits {
            for (joint, i, [min, max]) in [(1u8, idx::TH1, l.theta1), (2u8, idx::TH2, l.theta2)] {
                let value = qs[k][i];
                if !(min..=max).contains(&value) {
                    let e = IkError::JointLimit {
                        joint,
                        value,
                        min,
                        max,
                    };
                    return Err(PlanError::Ik { t: prob.t[k], e });
                }
            }
        }
        let (qd, qdd) = if k == 0 || k == n - 1 {
            (Q8::zeros(), Q8::zeros())
        } else {
            prob.rates(&qs[k - 1], &qs[k], &qs[k + 1])
        };
        let (f, _) = prob.implied(k, &qs[k], &qd, &qdd)?;
        let residual =
            constraint_residuals(&f, qs[k][idx::PSI], qs[k][idx::THETA], qs[k][idx::PHI]);
        max_residual = max_residual.max(residual[0].abs()).max(residual[1].abs());
        points.push(TrackPoint {
            q: qs[k],
            qd,
            qdd,
            case: crate::kinematics::IkCase::Regular,
            residual,
            specific_thrust: f,
        });
    }
    Ok(Plan {
        t: prob.t.clone(),
        points,
        iterations,
        max_residual,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_tridiagonal_solve_inverts_its_matrix() {
        let n = 7;
        let a: Vec<[Matrix2<f64>; 3]> = (0..n)
            .map(|k| {
                let f = k as f64;
                [
                    Matrix2::new(0.1, 0.2, -0.1, 0.05 * f),
                    Matrix2::new(3.0 + f, 0.3, -0.2, 2.5),
                    Matrix2::new(-0.3, 0.1, 0.2, 0.4),
                ]
            })
            .collect();
        let x: Vec<Vector2<f64>> = (0..n)
            .map(|k| Vector2::new(k as f64, 1.0 - k as f64))
            .collect();
        let r: Vec<Vector2<f64>> = (0..n)
            .map(|k| {
                let mut v = a[k][1] * x[k];
                if k > 0 {
                    v += a[k][0] * x[k - 1];
                }
                if k + 1 < n {
                    v += a[k][2] * x[k + 1];
                }
                v
            })
            .collect();
        let got = solve_tridiagonal(&a, &r).unwrap();
        for (g, w) in got.iter().zip(&x) {
            assert!((g - w).amax() < 1e-12, "{g} vs {w}");
        }
    }
}

#[cfg(test)]
mod jacobian_check {
    use super::*;
    use crate::config::Config;

    #[test]
    fn the_jacobian_predicts_the_residuals_change() {
        let p = TrackerParams::from_config(&Config::embedded());
        let traj = crate::trajectory::parse_trajectory(
            include_str!("../config/trajectories/helix.toml"),
            "helix.toml",
        )
        .unwrap()
        .with_speed(10.0);
        let n = 300;
        let t: Vec<f64> = (0..n).map(|k| k as f64 * p.dt + 0.5).collect();
        let poses = t
            .iter()
            .map(|&tk| {
                let r = traj.sample(tk);
                (r.p, r.r)
            })
            .collect();
        let prob = Problem { p: &p, t, poses };
        // Tilted as at 10× (the FD error grew with the tilt).
        let sigma: Vec<[f64; 2]> = (0..n)
            .map(|k| [0.4 * (k as f64 * 0.02).sin(), 0.3])
            .collect();
        let mut hints = vec![IkHint::start(p.initial_theta1); n];
        let qs = solve_all(&prob, &sigma, &mut hints).unwrap();
        let r = prob.residuals(&qs).unwrap();
        let blocks = jacobian(&prob, &sigma, &hints, &qs).unwrap();
        // A rough perturbation (every sample its own), small enough to be
        // linear: the blocks one by one.
        let rough: Vec<Vector2<f64>> = (0..n)
            .map(|k| Vector2::new((k * 7 % 11) as f64 - 5.0, (k * 3 % 5) as f64 - 2.0) * 1e-9)
            .collect();
        check_prediction(&prob, &sigma, &hints, &r, &blocks, &rough);
        // A smooth one: the rows' sums, which are small (θ ≈ u at low
        // frequency) against blocks of ℓ/(gΔt²), and where Newton lives.
        let smooth: Vec<Vector2<f64>> = (0..n)
            .map(|k| {
                let x = k as f64;
                Vector2::new((x * 0.05).sin(), (x * 0.03).cos()) * 1e-6
            })
            .collect();
        check_prediction(&prob, &sigma, &hints, &r, &blocks, &smooth);
        // And one sample's σ moves only its own and its neighbours' rows.
        let mut one = sigma.clone();
        one[150][1] += 1e-6;
        let mut h3 = hints.clone();
        let r3 = prob
            .residuals(&solve_all(&prob, &one, &mut h3).unwrap())
            .unwrap();
        for (k, (a, b)) in r3.iter().zip(&r).enumerate() {
            let changed = (a - b).amax() > 1e-9;
            assert_eq!(changed, (149..=151).contains(&k), "row {k}");
        }
    }

    /// The residuals' change for σ moved by `d` against the blocks'
    /// prediction, within 1 % of the change.
    fn check_prediction(
        prob: &Problem,
        sigma: &[[f64; 2]],
        hints: &[IkHint],
        r: &[Vector2<f64>],
        blocks: &[[Matrix2<f64>; 3]],
        d: &[Vector2<f64>],
    ) {
        let n = sigma.len();
        let moved: Vec<[f64; 2]> = sigma
            .iter()
            .zip(d)
            .map(|(s, d)| [s[0] + d[0], s[1] + d[1]])
            .collect();
        let mut h2 = hints.to_vec();
        let r2 = prob
            .residuals(&solve_all(prob, &moved, &mut h2).unwrap())
            .unwrap();
        let (mut worst, mut scale) = (0.0f64, 0.0f64);
        for k in 1..n - 1 {
            let lin = blocks[k][0] * d[k - 1] + blocks[k][1] * d[k] + blocks[k][2] * d[k + 1];
            worst = worst.max((lin - (r2[k] - r[k])).amax());
            scale = scale.max((r2[k] - r[k]).amax());
        }
        assert!(worst < 1e-2 * scale, "{worst:.3e} of {scale:.3e}");
    }
}
