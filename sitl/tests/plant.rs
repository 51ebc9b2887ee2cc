//! Checks of the plant against physics: conservation laws, the paper's
//! reduced equations (12)–(17) with the library's independent Fm,q, hover,
//! payload momentum and ground contact.

use aeromanip::config::Config;
use aeromanip::kinematics::{arm_force_on_body, ArmMass, Q8};
use aeromanip::rotation::euler_zyx_to_matrix;
use aeromanip_sitl::plant::contact::Ground;
use aeromanip_sitl::plant::multibody::{BodyId, Vec8};
use aeromanip_sitl::plant::{body_rates, Plant, PlantParams};
use nalgebra::{Matrix3, Vector3};

fn params() -> PlantParams {
    PlantParams::from_config(&Config::embedded())
}

fn q(vals: [f64; 8]) -> Q8 {
    Q8::from(vals)
}

/// A tumbling, flexing state well away from hover.
fn lively() -> (Q8, Q8) {
    (
        q([0.3, -0.2, 5.0, 0.4, 0.2, -0.3, 1.1, 0.4]),
        q([0.5, -0.3, 0.2, 0.8, -1.2, 2.0, 3.0, -4.0]),
    )
}

#[test]
fn without_gravity_or_input_momentum_is_conserved() {
    let mut p = params();
    p.gravity = 0.0;
    p.rotors.inertia = 0.0;
    let (q0, qd0) = lively();
    let mut plant = Plant::new(p, &q0, &qd0);
    let (p0, l0) = plant.momentum();
    for _ in 0..10_000 {
        plant.step(1e-3, &[0.0; 6]);
    }
    let (p1, l1) = plant.momentum();
    assert!((p1 - p0).norm() < 1e-10 * (1.0 + p0.norm()), "{p0} -> {p1}");
    assert!((l1 - l0).norm() < 1e-8 * (1.0 + l0.norm()), "{l0} -> {l1}");
    // ... and the arm really moved: this is not a trivially still system.
    assert!((plant.q()[6] - q0[6]).abs() > 0.1);
}

#[test]
fn with_gravity_and_no_input_energy_is_conserved() {
    let (q0, qd0) = lively();
    let mut plant = Plant::new(params(), &q0, &qd0);
    let e = |pl: &Plant| {
        let (k, v) = pl.energy();
        (k + v, k)
    };
    let (e0, k0) = e(&plant);
    let mut worst: f64 = 0.0;
    for _ in 0..10_000 {
        plant.step(1e-3, &[0.0; 6]);
        worst = worst.max((e(&plant).0 - e0).abs());
    }
    // Relative to the energy in play (the kinetic energy and the fall).
    let scale = k0 + plant.energy().1.abs();
    let drift = worst / scale;
    assert!(drift < 1e-6, "relative energy drift {drift:e} over 10 s");
}

/// ν̇ affine in u: ν̇(u) = a0 + Σ uk·bk.
fn affine(plant: &mut Plant) -> (Vec8, [Vec8; 6]) {
    let a0 = plant.accelerations_for(&[0.0; 6]);
    let b = std::array::from_fn(|k| {
        let mut u = [0.0; 6];
        u[k] = 1.0;
        plant.accelerations_for(&u) - a0
    });
    (a0, b)
}

/// q̈ (Euler form) from ν̇ at the plant's state.
fn qdd_from(plant: &Plant, nud: &Vec8) -> Q8 {
    let qv = plant.q();
    let qd = plant.qd();
    let (th, ph) = (qv[4], qv[5]);
    let w_of = |th: f64, ph: f64, e: [f64; 3]| body_rates(th, ph, e);
    let eta_d = [qd[3], qd[4], qd[5]];
    let eps = 1e-6;
    // Ẇ·η̇ by a central difference along the motion.
    let wdot_etad = (w_of(th + eps * qd[4], ph + eps * qd[5], eta_d)
        - w_of(th - eps * qd[4], ph - eps * qd[5], eta_d))
        / (2.0 * eps);
    let wdot = Vector3::new(nud[3], nud[4], nud[5]) - wdot_etad;
    // Solve W η̈ = ω̇ − Ẇη̇ column by column.
    let cols: Vec<Vector3<f64>> = (0..3)
        .map(|k| {
            let mut e = [0.0; 3];
            e[k] = 1.0;
            w_of(th, ph, e)
        })
        .collect();
    let w = Matrix3::from_columns(&cols);
    let eta_dd = w.lu().solve(&wdot).unwrap();
    q([
        nud[0], nud[1], nud[2], eta_dd[0], eta_dd[1], eta_dd[2], nud[6], nud[7],
    ])
}

/// Check (12)–(14): m p̈ = T·Rb·e3 − m g e3 + Fm,q, with Fm,q from the IK's
/// own Newton's-law code (written separately from this plant).
fn check_translation(plant: &Plant, u: &[f64; 6], nud: &Vec8) {
    let c = Config::embedded();
    let qv = plant.q();
    let qdd = qdd_from(plant, nud);
    let mass: ArmMass = aeromanip::tracker::TrackerParams::from_config(&c).arm_mass;
    let fm = arm_force_on_body(&c.arm_geometry(), &mass, &qv, &plant.qd(), &qdd, 9.81);
    let rb = euler_zyx_to_matrix(qv[3], qv[4], qv[5]);
    let thrust: f64 = u[..4].iter().sum();
    let rhs = rb.column(2) * thrust - Vector3::new(0.0, 0.0, c.vehicle.mass * 9.81) + fm;
    let lhs = Vector3::new(nud[0], nud[1], nud[2]) * c.vehicle.mass;
    assert!((lhs - rhs).norm() < 1e-9, "(12)-(14): {lhs} vs {rhs}");
}

/// Check (15)–(17) in their exact form, I ω̇ + ω × I ω = τa + τgyro + Mm,q
/// (τgyro with the physical sign),
/// with the arm's moment on the body from its links' motion.
fn check_rotation(plant: &Plant, u: &[f64; 6], nud: &Vec8) {
    let c = Config::embedded();
    let p = plant.params();
    let (pose, s) = plant.pose_and_speeds();
    let f = p.chain.frames(&pose, &s);
    let g_vec = Vector3::new(0.0, 0.0, -9.81);
    let mut m_arm = Vector3::zeros();
    for (k, part) in p.chain.parts.iter().enumerate() {
        if k == 0 {
            continue; // the quadrotor itself
        }
        let b = part.body as usize;
        let r_off = f.r[b] * part.offset;
        let centre = f.o[b] + r_off;
        // Absolute accelerations: bias plus the ν̇ part, by the chain rule.
        let mut alpha = f.alpha0[b] + pose.r * Vector3::new(nud[3], nud[4], nud[5]);
        let mut acc = Vector3::new(nud[0], nud[1], nud[2])
            + (pose.r * Vector3::new(nud[3], nud[4], nud[5])).cross(&(centre - pose.p));
        if b >= BodyId::Link1 as usize {
            alpha += f.a1 * nud[6];
            acc += (f.a1 * nud[6]).cross(&(centre - f.o[1]));
        }
        if b >= BodyId::Link2 as usize {
            alpha += f.a2 * nud[7];
            acc += (f.a2 * nud[7]).cross(&(centre - f.o[2]));
        }
        let w = f.w[b];
        acc += f.acc0[b] + f.alpha0[b].cross(&r_off) + w.cross(&w.cross(&r_off));
        let iw = f.r[b] * part.inertia * f.r[b].transpose();
        m_arm -=
            (centre - pose.p).cross(&((acc - g_vec) * part.mass)) + iw * alpha + w.cross(&(iw * w));
    }
    let m_body = pose.r.transpose() * m_arm;
    let i = Matrix3::from_diagonal(&Vector3::from(c.vehicle.inertia));
    let w = s.w;
    let om: [f64; 4] = std::array::from_fn(|j| (u[j] / c.vehicle.kf[j]).sqrt());
    let big_omega = om[0] - om[1] + om[2] - om[3];
    let d = c.vehicle.arm_length;
    let g: [f64; 4] = std::array::from_fn(|j| c.vehicle.km[j] / c.vehicle.kf[j]);
    let ta = Vector3::new(
        d * (u[3] - u[1]),
        d * (u[2] - u[0]),
        g[0] * u[0] - g[1] * u[1] + g[2] * u[2] - g[3] * u[3],
    );
    // Physical sign (rotors 1, 3 spinning about −z; see plant/rotors.rs).
    let gyro = Vector3::new(w.y, -w.x, 0.0) * (c.vehicle.rotor_inertia * big_omega);
    let lhs = i * Vector3::new(nud[3], nud[4], nud[5]) + w.cross(&(i * w));
    let rhs = ta + gyro + m_body;
    assert!((lhs - rhs).norm() < 1e-9, "(15)-(17): {lhs} vs {rhs}");
}

#[test]
fn with_the_arm_locked_the_plant_agrees_with_12_to_17() {
    // Locked: θ̇ = 0 and joint torques chosen so that θ̈ = 0.
    let (q0, mut qd0) = lively();
    qd0[6] = 0.0;
    qd0[7] = 0.0;
    let mut plant = Plant::new(params(), &q0, &qd0);
    let rotors = [3.1, 2.4, 3.6, 2.9];
    let mut base = [0.0; 6];
    base[..4].copy_from_slice(&rotors);
    let a_r = plant.accelerations_for(&base);
    let (_, b) = affine(&mut plant);
    let m = nalgebra::Matrix2::new(b[4][6], b[5][6], b[4][7], b[5][7]);
    let tau = m
        .lu()
        .solve(&nalgebra::Vector2::new(-a_r[6], -a_r[7]))
        .unwrap();
    let u = [rotors[0], rotors[1], rotors[2], rotors[3], tau[0], tau[1]];
    let nud = plant.accelerations_for(&u);
    assert!(nud[6].abs() < 1e-9 && nud[7].abs() < 1e-9);
    check_translation(&plant, &u, &nud);
    check_rotation(&plant, &u, &nud);
}

#[test]
fn with_the_arm_moving_the_plant_agrees_with_12_to_17() {
    let (q0, qd0) = lively();
    let mut plant = Plant::new(params(), &q0, &qd0);
    let u = [2.0, 3.5, 1.5, 4.0, 0.3, -0.2];
    let nud = plant.accelerations_for(&u);
    check_translation(&plant, &u, &nud);
    check_rotation(&plant, &u, &nud);
}

#[test]
fn static_hover_needs_exactly_the_total_weight() {
    // Body level, arm out at θ1 = 60°, θ2 = 20°: find u with ν̇ = 0.
    let q0 = q([
        0.0,
        0.0,
        2.0,
        0.3,
        0.0,
        0.0,
        60f64.to_radians(),
        20f64.to_radians(),
    ]);
    let mut plant = Plant::new(params(), &q0, &Q8::zeros());
    let (a0, b) = affine(&mut plant);
    // Rows z, ωx, ωy, ωz, θ̈1, θ̈2 (x and y cannot move with a level thrust).
    let rows = [2, 3, 4, 5, 6, 7];
    let m = nalgebra::Matrix6::from_fn(|i, k| b[k][rows[i]]);
    let rhs = nalgebra::Vector6::from_fn(|i, _| -a0[rows[i]]);
    let u = m.lu().solve(&rhs).unwrap();
    let u: [f64; 6] = std::array::from_fn(|k| u[k]);
    let nud = plant.accelerations_for(&u);
    assert!(nud.norm() < 1e-10, "not at rest: {nud}");
    let c = Config::embedded();
    let weight = 9.81 * (c.vehicle.mass + c.arm.m0 + c.arm.m1 + c.arm.m2);
    let thrust: f64 = u[..4].iter().sum();
    assert!(
        (thrust - weight).abs() < 1e-9,
        "thrust {thrust} vs weight {weight}"
    );
    // The arm's offset centre of mass needs a rolling moment from the rotors.
    assert!((u[3] - u[1]).abs() > 1e-3);
}

#[test]
fn picking_a_payload_at_rest_conserves_momentum_and_release_keeps_the_rest_moving() {
    let mut p = params();
    p.gravity = 0.0;
    let (q0, qd0) = lively();
    let mut plant = Plant::new(p, &q0, &qd0);
    let (p0, l0) = plant.momentum();
    plant.pick(0.2);
    let (p1, l1) = plant.momentum();
    assert!((p1 - p0).norm() < 1e-12 && (l1 - l0).norm() < 1e-12);
    assert!((plant.payload() - 0.2).abs() < 1e-15);
    for _ in 0..500 {
        plant.step(1e-3, &[0.0; 6]);
    }
    let (p2, _) = plant.momentum();
    let v_tip = plant.end_effector_velocity();
    plant.release();
    let (p3, _) = plant.momentum();
    // What the payload carries away is its mass times the tip velocity.
    assert!((p2 - (p3 + v_tip * 0.2)).norm() < 1e-12);
    assert_eq!(plant.payload(), 0.0);
}

#[test]
fn on_the_ground_it_rests_and_with_enough_thrust_it_lifts_off() {
    let mut p = params();
    let h = 0.25;
    p.ground = Some(Ground {
        feet: vec![
            [0.15, 0.15, -h],
            [0.15, -0.15, -h],
            [-0.15, 0.15, -h],
            [-0.15, -0.15, -h],
        ],
        stiffness: 2000.0,
        damping: 60.0,
        friction: 0.8,
    });
    p.substeps = 4;
    let q0 = q([
        0.0,
        0.0,
        h + 0.01,
        0.0,
        0.0,
        0.0,
        60f64.to_radians(),
        20f64.to_radians(),
    ]);
    let mut plant = Plant::new(p, &q0, &Q8::zeros());
    // The joints hold the arm against gravity (nominal G(q) of the library).
    let g = aeromanip::control::NominalModel::from_config(&Config::embedded()).gravity_forces(&q0);
    let hold = [0.0, 0.0, 0.0, 0.0, g[6], g[7]];
    for _ in 0..3000 {
        plant.step(1e-3, &hold);
    }
    let z = plant.q()[2];
    let weight = 9.81 * 1.197;
    let sink = weight / (4.0 * 2000.0);
    assert_eq!(plant.contacts(), 4);
    assert!((z - (h - sink)).abs() < 5e-3, "rests at {z}");
    // (The joints are uncontrolled, so only the base is asked to be still.)
    let base_rate = plant.qd().rows(0, 6).norm();
    assert!(base_rate < 1e-2, "base still moving: {base_rate}");
    let lift = [4.0, 4.0, 4.0, 4.0, g[6], g[7]];
    for _ in 0..1000 {
        plant.step(1e-3, &lift);
    }
    assert!(plant.q()[2] > h + 0.2 && plant.contacts() == 0);
}

/// `air_substeps` applies only while every foot is clear of the ground:
/// on the ground the plant steps as with `substeps` alone, high up as with
/// the air's count, and across a lift-off it switches.
#[test]
fn air_substeps_apply_only_clear_of_the_ground() {
    let ground = Ground {
        feet: vec![
            [0.15, 0.15, -0.25],
            [0.15, -0.15, -0.25],
            [-0.15, 0.15, -0.25],
            [-0.15, -0.15, -0.25],
        ],
        stiffness: 2000.0,
        damping: 60.0,
        friction: 0.8,
    };
    let with = |substeps: usize, air: Option<usize>| {
        let mut p = params();
        p.ground = Some(ground.clone());
        p.substeps = substeps;
        p.air_substeps = air;
        p
    };
    let fly = |p: PlantParams, z: f64, u: [f64; 6], n: usize| {
        let q0 = q([0.0, 0.0, z, 0.0, 0.0, 0.0, 1.0, 0.3]);
        let mut plant = Plant::new(p, &q0, &Q8::zeros());
        for _ in 0..n {
            plant.step(1e-3, &u);
        }
        (plant.q(), plant.qd())
    };
    let hold = [1.0, 1.0, 1.0, 1.0, 0.0, 0.0];
    // Resting on its feet: the contact's count.
    let rest = fly(with(4, Some(1)), 0.249, hold, 200);
    assert_eq!(rest, fly(with(4, None), 0.249, hold, 200));
    assert_ne!(rest, fly(with(1, None), 0.249, hold, 200));
    // Two metres up: the air's.
    let high = fly(with(4, Some(1)), 2.0, hold, 200);
    assert_eq!(high, fly(with(1, None), 2.0, hold, 200));
    assert_ne!(high, fly(with(4, None), 2.0, hold, 200));
    // Lifting off: the contact's count first, the air's once clear.
    let lift = [5.0, 5.0, 5.0, 5.0, 0.0, 0.0];
    let mixed = fly(with(4, Some(1)), 0.249, lift, 400);
    assert!(mixed.0[2] > 0.3, "did not lift off: z = {}", mixed.0[2]);
    assert_ne!(mixed, fly(with(4, None), 0.249, lift, 400));
    assert_ne!(mixed, fly(with(1, None), 0.249, lift, 400));
}

#[test]
fn thrust_beyond_the_limit_is_clipped() {
    let q0 = q([
        0.0,
        0.0,
        5.0,
        0.0,
        0.0,
        0.0,
        std::f64::consts::FRAC_PI_2,
        0.0,
    ]);
    let mut plant = Plant::new(params(), &q0, &Q8::zeros());
    plant.step(1e-3, &[100.0, 100.0, 100.0, 100.0, 5.0, -5.0]);
    assert_eq!(plant.rotor_thrust(), [6.0; 4]);
    assert_eq!(plant.joint_torque(), [0.7, -0.4]);
}
