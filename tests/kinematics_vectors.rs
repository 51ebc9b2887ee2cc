//! The forward-kinematics vectors (tests/data, vendored from the design
//! notes' testdata), FK∘IK round trips over random poses and σb
//! (proptest), near-singular band included.

use aeromanip::kinematics::{fk, solve_ik, ArmGeometry, IkCase, IkHint, Q8};
use aeromanip::rotation::{euler_zyx_to_matrix, matrix_to_euler_zyx, rotation_angle_between};
use nalgebra::Matrix3;
use proptest::prelude::*;
use std::f64::consts::PI;

const G: ArmGeometry = ArmGeometry::PELICAN;
const SING_TOL: f64 = 1e-9;

/// In the repository, so a plain clone tests itself.
const VECTORS: &str = include_str!("data/kinematics_vectors.json");

#[derive(serde::Deserialize)]
struct Case {
    q: [f64; 8],
    p_e: [f64; 3],
    #[serde(rename = "R_e")]
    r_e: [[f64; 3]; 3],
    euler_e_zyx: [f64; 3],
}

#[derive(serde::Deserialize)]
struct Vectors {
    cases: Vec<Case>,
}

#[test]
fn shared_vectors_forward_and_inverse() {
    let v: Vectors = serde_json::from_str(VECTORS).unwrap();
    assert!(v.cases.len() >= 5);
    let mut paper_singular_labels = 0;
    for c in &v.cases {
        let q = Q8::from(c.q);
        let pose = fk(&G, &q);
        let r_ref = Matrix3::from_fn(|i, j| c.r_e[i][j]);
        assert!(
            (pose.p - nalgebra::Vector3::from(c.p_e)).norm() < 1e-12,
            "p_e for {:?}",
            c.q
        );
        assert!((pose.r - r_ref).abs().max() < 1e-12, "R_e for {:?}", c.q);
        // Euler angles are compared through the matrix they build: at the
        // arm's home pose the ZYX angles are gimbal-locked and not unique.
        let e = matrix_to_euler_zyx(&pose.r);
        assert!(rotation_angle_between(&euler_zyx_to_matrix(e[0], e[1], e[2]), &r_ref) < 1e-12);
        let e_ref = c.euler_e_zyx;
        assert!(
            rotation_angle_between(&euler_zyx_to_matrix(e_ref[0], e_ref[1], e_ref[2]), &r_ref)
                < 1e-9
        );
        if e[1].abs() < 1.5 {
            for k in 0..3 {
                assert!((e[k] - e_ref[k]).abs() < 1e-9, "euler {k} for {:?}", c.q);
            }
        }

        let sigma = [c.q[4], c.q[5]];
        let hint = IkHint {
            theta1_near: c.q[6],
            theta2_near: c.q[7],
            psi_near: 0.0,
            allow_other_root: true,
        };
        let sol = solve_ik(&G, &pose.p, &pose.r, sigma, &hint, None, SING_TOL).unwrap();
        let z = sol.zeta;
        let back = fk(
            &G,
            &Q8::from([z[0], z[1], z[2], z[3], sigma[0], sigma[1], z[4], z[5]]),
        );
        assert!((back.p - pose.p).norm() < 1e-12);
        assert!(rotation_angle_between(&back.r, &pose.r) < 1e-12);
        if sol.case == IkCase::Regular {
            let want = [c.q[0], c.q[1], c.q[2], c.q[3], c.q[6], c.q[7]];
            for k in 0..6 {
                let d = aeromanip::rotation::wrap_pi(z[k] - want[k]);
                assert!(
                    d.abs() < 1e-9,
                    "zeta[{k}] {} vs {} for {:?}",
                    z[k],
                    want[k],
                    c.q
                );
            }
        } else {
            assert_eq!(
                z[3], 0.0,
                "the paper's choice psi = 0 when nothing else is known"
            );
        }
        // θ1 = 0 or π is the paper's label for its cases 2 and 3; with σb ≠ 0
        // yaw is still determined, and the exact configuration comes back.
        if c.q[6].abs() < 1e-9 || (c.q[6] - PI).abs() < 1e-9 {
            paper_singular_labels += 1;
            assert_eq!(sol.case, IkCase::Regular, "{:?}", c.q);
        }
    }
    assert!(
        paper_singular_labels >= 2,
        "the vectors include theta1 = 0 and theta1 = pi"
    );
}

fn check_round_trip(q: [f64; 8]) -> Result<(), TestCaseError> {
    let pose = fk(&G, &Q8::from(q));
    let sigma = [q[4], q[5]];
    let hint = IkHint {
        theta1_near: q[6],
        theta2_near: q[7],
        psi_near: q[3],
        allow_other_root: true,
    };
    let sol = solve_ik(&G, &pose.p, &pose.r, sigma, &hint, None, SING_TOL)
        .map_err(|e| TestCaseError::fail(e.to_string()))?;
    let z = sol.zeta;
    let back = fk(
        &G,
        &Q8::from([z[0], z[1], z[2], z[3], sigma[0], sigma[1], z[4], z[5]]),
    );
    prop_assert!(
        (back.p - pose.p).norm() < 1e-12,
        "position {:?}",
        (back.p - pose.p)
    );
    let err = rotation_angle_between(&back.r, &pose.r);
    prop_assert!(err <= 2.0 * SING_TOL + 1e-12, "orientation error {err}");
    let h = pose.r[(0, 2)].hypot(pose.r[(1, 2)]);
    if sol.case == IkCase::Regular && h > 1e-4 {
        // Away from the band the hinted root is the original configuration;
        // yaw's conditioning degrades as 1/h² towards the band.
        for (k, want) in [q[0], q[1], q[2], q[3], q[6], q[7]].into_iter().enumerate() {
            let d = aeromanip::rotation::wrap_pi(z[k] - want).abs();
            prop_assert!(d < 1e-14 / (h * h) + 1e-10, "zeta[{k}] off by {d}, h = {h}");
        }
    }
    Ok(())
}

proptest! {
    #![proptest_config(ProptestConfig {
        cases: 4000,
        rng_seed: proptest::test_runner::RngSeed::Fixed(20_261_220),
        failure_persistence: None,
        ..ProptestConfig::default()
    })]

    #[test]
    fn fk_of_ik_is_the_identity(
        x in -2.0..2.0f64, y in -2.0..2.0f64, z in 0.2..3.0f64,
        psi in -PI..PI, theta in -0.8..0.8f64, phi in -0.8..0.8f64,
        th1 in -PI..PI, th2 in -PI..PI,
    ) {
        check_round_trip([x, y, z, psi, theta, phi, th1, th2])?;
    }

    /// The band where the end-effector z axis is within 1e-13…1e-5 rad of
    /// vertical: θ ≈ 0 and φ + θ1 ≈ 0 or π.
    #[test]
    fn fk_of_ik_near_the_singular_band(
        psi in -PI..PI, th2 in -PI..PI, flip in proptest::bool::ANY,
        log_eps in -13.0..-5.0f64, split in 0.0..1.0f64, phi in -0.5..0.5f64,
    ) {
        let eps = 10f64.powf(log_eps);
        let theta = eps * split;
        let th1 = if flip { PI } else { 0.0 } - phi + eps * (1.0 - split);
        check_round_trip([0.1, -0.2, 1.0, psi, theta, phi, th1, th2])?;
    }
}
