//! Algebraic inverse kinematics (26)–(48): ζ = [x, y, z, ψ, θ1, θ2] from the
//! end-effector pose and σb = [θ, φ].
//!
//! With β = φ + θ1 the orientation equation (3) reads
//! Re = Rz(ψ) Ry(θ) Rx(β) Rz(θ2 − π/2). Hence
//! - r33 = Cθ·Cβ (26): two roots for β, the paper's half-angle formula (27);
//! - the third column [r13, r23] = Rz(ψ)·[Sθ·Cβ, −Sβ] gives ψ; this is (28)–(32),
//!   whose denominator −d2a2 + b2c2 = Sβ² + Sθ²Cβ² = r13² + r23²;
//! - with ψ known, Rz(θ2 − π/2) = Rx(−β) Ry(−θ) Rz(−ψ) Re gives θ2 exactly.
//!
//! ψ is undetermined when r13 = r23 = 0, i.e. when the end-effector z axis
//! (the joint-2 axis) is vertical: θ = 0 and β = 0 or π. The paper labels these
//! cases by θ1 = 0 and θ1 = π, which is the same thing only when φ = 0; we
//! test the geometric condition. There only ψ + θ2 (case 2) or θ2 − ψ (case 3)
//! is fixed; the paper sets ψ = 0, we hold ψ at the hint (which is 0 unless a
//! previous solution exists), so a trajectory through the singularity keeps
//! ψ continuous.

use super::fk::{arm_point, JointTrig};
use super::ArmGeometry;
use crate::rotation::unwrap_near;
use nalgebra::{Matrix3, Vector3};
use std::f64::consts::FRAC_PI_2;

/// Which of the paper's three orientation cases the solution came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum IkCase {
    /// ψ determined (the paper's case 1).
    Regular = 1,
    /// End-effector z axis up (β ≈ 0): only ψ + θ2 determined (case 2).
    SingularSum = 2,
    /// End-effector z axis down (β ≈ π): only θ2 − ψ determined (case 3).
    SingularDifference = 3,
}

/// Joint ranges, rad.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct JointLimits {
    pub theta1: [f64; 2],
    pub theta2: [f64; 2],
}

/// Where to look for the solution: the previous one, or the configured start.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct IkHint {
    pub theta1_near: f64,
    pub theta2_near: f64,
    pub psi_near: f64,
    /// May the other root of (27) be taken when the nearer one breaks a joint
    /// limit? Yes for a single pose; no while tracking, where switching roots
    /// would make ψ, θ1 and θ2 jump.
    pub allow_other_root: bool,
}

impl IkHint {
    /// ψ = 0 and θ2 = 0 as the paper assumes, θ1 near `theta1`; either root.
    pub fn start(theta1: f64) -> Self {
        IkHint {
            theta1_near: theta1,
            theta2_near: 0.0,
            psi_near: 0.0,
            allow_other_root: true,
        }
    }

    /// Continue from a previous solution [x, y, z, ψ, θ1, θ2], on its root.
    pub fn continuing(zeta: &[f64; 6]) -> Self {
        IkHint {
            theta1_near: zeta[4],
            theta2_near: zeta[5],
            psi_near: zeta[3],
            allow_other_root: false,
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct IkSolution {
    /// [x, y, z, ψ, θ1, θ2].
    pub zeta: [f64; 6],
    pub case: IkCase,
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum IkError {
    #[error("input is not finite: {0}")]
    NotFinite(&'static str),
    #[error("body pitch theta = {theta:.6} rad leaves the end-effector no orientation (|cos theta| = 0)")]
    PitchAtNinety { theta: f64 },
    #[error(
        "orientation unreachable with this roll and pitch: r33 = {r33:.6} needs |cos theta| >= |r33|, have {cos_theta:.6}"
    )]
    OrientationUnreachable { r33: f64, cos_theta: f64 },
    #[error("joint {joint} = {value:.6} rad ({:.2} deg) is outside its limits [{:.2}, {:.2}] deg", value.to_degrees(), min.to_degrees(), max.to_degrees())]
    JointLimit {
        joint: u8,
        value: f64,
        min: f64,
        max: f64,
    },
}

/// Largest |r33|/|cos θ| beyond 1 accepted as rounding rather than unreachable.
const REACH_ROUNDING: f64 = 1e-12;

/// Solve (26)–(48). `singular_tol` is the value of √(r13² + r23²) (the sine of
/// the angle between the end-effector z axis and the vertical) below which ψ
/// is taken as undetermined; within that band the returned pose matches the
/// target to within 2·singular_tol rad in orientation.
pub fn solve_ik(
    g: &ArmGeometry,
    p_e: &Vector3<f64>,
    r_e: &Matrix3<f64>,
    sigma: [f64; 2],
    hint: &IkHint,
    limits: Option<&JointLimits>,
    singular_tol: f64,
) -> Result<IkSolution, IkError> {
    let [theta, phi] = sigma;
    if !(theta.is_finite() && phi.is_finite()) {
        return Err(IkError::NotFinite("sigma"));
    }
    if !(p_e.iter().all(|v| v.is_finite()) && r_e.iter().all(|v| v.is_finite())) {
        return Err(IkError::NotFinite("end-effector pose"));
    }
    let (sth, cth) = theta.sin_cos();
    if cth.abs() < 1e-12 {
        return Err(IkError::PitchAtNinety { theta });
    }
    let r33 = r_e[(2, 2)];
    let cb = r33 / cth;
    if cb.abs() > 1.0 + REACH_ROUNDING {
        return Err(IkError::OrientationUnreachable {
            r33,
            cos_theta: cth,
        });
    }
    // |Sβ| from the third column rather than acos(Cβ), which loses half the
    // digits near Cβ = ±1: r13² + r23² = Sθ²Cβ² + Sβ², so
    // Sβ² = (h² − Sθ²)/Cθ² with h = |[r13, r23]|.
    let h = r_e[(0, 2)].hypot(r_e[(1, 2)]);
    let sb_abs = ((h - sth.abs()) * (h + sth.abs())).max(0.0).sqrt() / cth.abs();
    let beta0 = sb_abs.atan2(cb);

    // The two roots of (27), each taken at the representative nearest the hint.
    let candidates = [beta0 - phi, -beta0 - phi].map(|t1| unwrap_near(t1, hint.theta1_near));
    let order =
        if (candidates[0] - hint.theta1_near).abs() <= (candidates[1] - hint.theta1_near).abs() {
            [0, 1]
        } else {
            [1, 0]
        };
    let mut first_err = None;
    let tries = if hint.allow_other_root { 2 } else { 1 };
    for k in order.into_iter().take(tries) {
        let th1 = candidates[k];
        let sol = solve_branch(g, p_e, r_e, sth, cth, phi, th1, hint, singular_tol);
        match limits.map(|l| check_limits(&sol, l)).unwrap_or(Ok(())) {
            Ok(()) => return Ok(sol),
            Err(e) => {
                first_err.get_or_insert(e);
            }
        }
    }
    Err(first_err.expect("two candidates were tried"))
}

fn check_limits(sol: &IkSolution, l: &JointLimits) -> Result<(), IkError> {
    for (joint, value, [min, max]) in [(1u8, sol.zeta[4], l.theta1), (2u8, sol.zeta[5], l.theta2)] {
        if !(min..=max).contains(&value) {
            return Err(IkError::JointLimit {
                joint,
                value,
                min,
                max,
            });
        }
    }
    Ok(())
}

#[allow(clippy::too_many_arguments)]
#[inline]
fn solve_branch(
    g: &ArmGeometry,
    p_e: &Vector3<f64>,
    r_e: &Matrix3<f64>,
    sth: f64,
    cth: f64,
    phi: f64,
    th1: f64,
    hint: &IkHint,
    singular_tol: f64,
) -> IkSolution {
    let beta = phi + th1;
    let (sb, cb) = beta.sin_cos();
    let (r13, r23) = (r_e[(0, 2)], r_e[(1, 2)]);
    let (psi, case) = if r13.hypot(r23) > singular_tol {
        // (28)–(32): [r13, r23] is [Sθ·Cβ, −Sβ] turned by ψ about the vertical.
        (
            unwrap_near(r23.atan2(r13) - (-sb).atan2(sth * cb), hint.psi_near),
            IkCase::Regular,
        )
    } else if cb > 0.0 {
        (hint.psi_near, IkCase::SingularSum)
    } else {
        (hint.psi_near, IkCase::SingularDifference)
    };

    // First column of Rx(−β) Ry(−θ) Rz(−ψ) Re is [cos α, sin α, 0], α = θ2 − π/2.
    let (sps, cps) = psi.sin_cos();
    let c0 = r_e.column(0);
    let (u, v, w) = (cps * c0.x + sps * c0.y, -sps * c0.x + cps * c0.y, c0.z);
    let (u, w) = (cth * u - sth * w, sth * u + cth * w);
    let v = cb * v + sb * w;
    let th2 = unwrap_near(v.atan2(u) + FRAC_PI_2, hint.theta2_near);

    // (48): pb = pe − Rb p_eb^b.
    let rb = crate::rotation::euler_zyx_to_matrix(psi, sth.atan2(cth), phi);
    let c = arm_point(g.l0, g.l1, g.l2, &JointTrig::new(th1, th2))[0];
    let pb = p_e - rb * c;
    IkSolution {
        zeta: [pb.x, pb.y, pb.z, psi, th1, th2],
        case,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kinematics::{fk, Q8};
    use crate::rotation::rotation_angle_between;
    use approx::assert_relative_eq;
    use std::f64::consts::PI;

    const G: ArmGeometry = ArmGeometry::PELICAN;
    const TOL: f64 = 1e-9;

    fn round_trip(qv: [f64; 8], hint: IkHint) -> (IkSolution, Q8) {
        let q = Q8::from(qv);
        let pose = fk(&G, &q);
        let sol = solve_ik(&G, &pose.p, &pose.r, [qv[4], qv[5]], &hint, None, TOL).unwrap();
        let z = sol.zeta;
        let q2 = Q8::from([z[0], z[1], z[2], z[3], qv[4], qv[5], z[4], z[5]]);
        let back = fk(&G, &q2);
        assert_relative_eq!(back.p, pose.p, epsilon = 1e-13);
        assert!(rotation_angle_between(&back.r, &pose.r) < 1e-13);
        (sol, q2)
    }

    #[test]
    fn regular_case_recovers_q() {
        let qv = [0.5, -0.3, 1.2, 0.8, 0.05, -0.04, 1.1, -0.6];
        let (sol, q2) = round_trip(qv, IkHint::start(1.0));
        assert_eq!(sol.case, IkCase::Regular);
        assert_relative_eq!(q2, Q8::from(qv), epsilon = 1e-12);
    }

    #[test]
    fn the_other_root_is_chosen_by_the_hint() {
        let qv = [0.0, 0.0, 1.0, 0.3, 0.1, 0.2, 1.0, 0.4];
        let (_, q_near) = round_trip(qv, IkHint::start(1.0));
        assert_relative_eq!(q_near[6], 1.0, epsilon = 1e-12);
        // The mirror root: β → −β, θ1 = −β − φ = −1.4.
        let (_, q_far) = round_trip(qv, IkHint::start(-1.4));
        assert_relative_eq!(q_far[6], -1.4, epsilon = 1e-12);
    }

    #[test]
    fn singular_cases_hold_psi_and_reproduce_the_pose() {
        // θ = 0, φ = 0, θ1 = 0: end-effector z up, case 2; θ1 = π: case 3.
        for (t1, case) in [(0.0, IkCase::SingularSum), (PI, IkCase::SingularDifference)] {
            let qv = [0.3, -0.2, 1.0, 0.6, 0.0, 0.0, t1, 0.7];
            let hint = IkHint {
                theta1_near: t1,
                theta2_near: 0.0,
                psi_near: 0.25,
                allow_other_root: true,
            };
            let (sol, q2) = round_trip(qv, hint);
            assert_eq!(sol.case, case);
            assert_eq!(q2[3], 0.25);
            // Only the sum (case 2) or difference (case 3) is determined.
            if case == IkCase::SingularSum {
                assert_relative_eq!(q2[3] + q2[7], 0.6 + 0.7, epsilon = 1e-12);
            } else {
                assert_relative_eq!(q2[7] - q2[3], 0.7 - 0.6, epsilon = 1e-12);
            }
        }
        // θ1 = 0 with φ ≠ 0 is not singular (the paper's label is not the condition).
        let (sol, q2) = round_trip([0.0, 0.0, 1.0, 0.6, 0.0, 0.3, 0.0, 0.7], IkHint::start(0.0));
        assert_eq!(sol.case, IkCase::Regular);
        assert_relative_eq!(q2[3], 0.6, epsilon = 1e-12);
    }

    #[test]
    fn near_singular_band_is_bounded_by_the_tolerance() {
        for eps in [1e-13, 1e-11, 5e-10, 2e-9, 1e-7, 1e-5] {
            let qv = [0.0, 0.0, 1.0, 1.2, eps, 0.0, 0.0, 0.3];
            let q = Q8::from(qv);
            let pose = fk(&G, &q);
            let sol = solve_ik(
                &G,
                &pose.p,
                &pose.r,
                [eps, 0.0],
                &IkHint::start(0.0),
                None,
                TOL,
            )
            .unwrap();
            let z = sol.zeta;
            let back = fk(
                &G,
                &Q8::from([z[0], z[1], z[2], z[3], eps, 0.0, z[4], z[5]]),
            );
            let err = rotation_angle_between(&back.r, &pose.r);
            assert!(
                err <= 2.0 * TOL + 1e-14,
                "eps {eps}: orientation error {err}"
            );
            assert!((back.p - pose.p).norm() <= 2.0 * TOL * 0.2 + 1e-14);
            assert_eq!(sol.case == IkCase::Regular, eps > TOL);
        }
    }

    #[test]
    fn unreachable_orientation_is_an_error_not_nan() {
        // r33 = 1 (end-effector z up) with the body pitched 0.3 rad.
        let err = solve_ik(
            &G,
            &Vector3::zeros(),
            &Matrix3::identity(),
            [0.3, 0.0],
            &IkHint::start(1.0),
            None,
            TOL,
        )
        .unwrap_err();
        assert!(
            matches!(err, IkError::OrientationUnreachable { .. }),
            "{err}"
        );
        let err = solve_ik(
            &G,
            &Vector3::new(f64::NAN, 0.0, 0.0),
            &Matrix3::identity(),
            [0.0, 0.0],
            &IkHint::start(1.0),
            None,
            TOL,
        )
        .unwrap_err();
        assert_eq!(err, IkError::NotFinite("end-effector pose"));
    }

    #[test]
    fn joint_limits_reject_and_name_the_joint() {
        let lim = JointLimits {
            theta1: [0.2, 2.9],
            theta2: [-1.4, 1.4],
        };
        let q = Q8::from([0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0, 1.5]);
        let pose = fk(&G, &q);
        let err = solve_ik(
            &G,
            &pose.p,
            &pose.r,
            [0.0, 0.0],
            &IkHint::start(1.0),
            Some(&lim),
            TOL,
        )
        .unwrap_err();
        assert!(matches!(err, IkError::JointLimit { joint: 2, .. }), "{err}");
        assert!(err.to_string().contains("joint 2 = 1.500000 rad"), "{err}");
        // Within limits, the root outside (θ1 = −1) is not chosen even when hinted.
        let q = Q8::from([0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0, 0.5]);
        let pose = fk(&G, &q);
        let sol = solve_ik(
            &G,
            &pose.p,
            &pose.r,
            [0.0, 0.0],
            &IkHint::start(-1.0),
            Some(&lim),
            TOL,
        )
        .unwrap();
        assert_relative_eq!(sol.zeta[4], 1.0, epsilon = 1e-12);
        // While tracking on the θ1 = −1 branch, the other root is not a way out.
        let tracking = IkHint {
            allow_other_root: false,
            ..IkHint::start(-1.0)
        };
        let err =
            solve_ik(&G, &pose.p, &pose.r, [0.0, 0.0], &tracking, Some(&lim), TOL).unwrap_err();
        assert!(matches!(err, IkError::JointLimit { joint: 1, .. }), "{err}");
    }

    /// The paper's own case-1 formulas (27), (30)–(32), (35)–(37) give the same angles.
    #[test]
    fn agrees_with_the_papers_formulas() {
        let qv = [0.1, 0.2, 1.1, -0.7, 0.12, -0.08, 1.3, 0.45];
        let q = Q8::from(qv);
        let r = fk(&G, &q).r;
        let (th, ph) = (qv[4], qv[5]);
        let (sth, cth, sph, cph) = (th.sin(), th.cos(), ph.sin(), ph.cos());
        let (a1, b1) = (cph * cth, -sph * cth);
        let r33 = r[(2, 2)];
        let disc = (2.0 * b1).powi(2) - 4.0 * (-a1 - r33) * (a1 - r33);
        let roots = [1.0, -1.0].map(|s| {
            unwrap_near(
                2.0 * (-2.0 * b1 + s * disc.sqrt()).atan2(2.0 * (-a1 - r33)),
                1.3,
            )
        });
        let th1 = roots
            .into_iter()
            .min_by(|x, y| (x - 1.3).abs().total_cmp(&(y - 1.3).abs()))
            .unwrap();
        let (s1, c1) = th1.sin_cos();
        let a2 = cph * s1 + sph * c1;
        let b2 = cph * sth * c1 - sph * sth * s1;
        let (c2, d2) = (b2, -a2);
        let spsi = (r[(1, 2)] * b2 - r[(0, 2)] * d2) / (-d2 * a2 + b2 * c2);
        let cpsi = (r[(1, 2)] * a2 - r[(0, 2)] * c2) / (d2 * a2 - b2 * c2);
        let a3 = cph * cth * s1 + cth * sph * c1;
        let b3 = -sth;
        let (c3, d3) = (b3, -a3);
        let st2 = (r[(2, 0)] * b3 - r[(2, 1)] * d3) / (-d3 * a3 + b3 * c3);
        let ct2 = (r[(2, 0)] * a3 - r[(2, 1)] * c3) / (d3 * a3 - b3 * c3);
        let sol = solve_ik(
            &G,
            &fk(&G, &q).p,
            &r,
            [th, ph],
            &IkHint::start(1.3),
            None,
            TOL,
        )
        .unwrap();
        assert_relative_eq!(th1, sol.zeta[4], epsilon = 1e-12);
        assert_relative_eq!(spsi.atan2(cpsi), sol.zeta[3], epsilon = 1e-12);
        assert_relative_eq!(st2.atan2(ct2), sol.zeta[5], epsilon = 1e-12);
    }
}
