//! FK, one IK solve, and one tracker step per method.
//!
//! Run: `cargo bench --bench kinematics`. Figures go in docs/performance.md.

use aeromanip::config::{Config, TrackerMethod};
use aeromanip::kinematics::{fk, solve_ik, ArmGeometry, IkHint, Q8};
use aeromanip::tracker::{Tracker, TrackerParams};
use aeromanip::trajectory::parse_trajectory;
use criterion::{black_box, criterion_group, criterion_main, BatchSize, Criterion};

fn kinematics(c: &mut Criterion) {
    let g = ArmGeometry::PELICAN;
    let q = Q8::from([0.5, -0.3, 1.2, 0.8, 0.05, -0.04, 1.1, -0.6]);
    c.bench_function("fk", |b| b.iter(|| fk(&g, black_box(&q))));

    let pose = fk(&g, &q);
    let hint = IkHint::start(1.0);
    c.bench_function("ik_single_pose", |b| {
        b.iter(|| {
            solve_ik(
                &g,
                black_box(&pose.p),
                black_box(&pose.r),
                [0.05, -0.04],
                &hint,
                None,
                1e-9,
            )
        })
    });

    let cfg = Config::embedded();
    let traj = parse_trajectory(
        include_str!("../config/trajectories/helix.toml"),
        "helix.toml",
    )
    .unwrap();
    for (name, method) in [
        ("tracker_step_paper", TrackerMethod::Paper),
        ("tracker_step_exact", TrackerMethod::Exact),
    ] {
        let mut p = TrackerParams::from_config(&cfg);
        p.method = method;
        // Three steps into a run from rest, so every difference has history;
        // the printed method is still finite there (it diverges after ~5).
        let t0 = 0.0;
        let mut warm = Tracker::new(p.clone());
        for i in 0..3 {
            warm.step(&traj.sample(t0 + i as f64 * p.dt)).unwrap();
        }
        let r = traj.sample(t0 + 3.0 * p.dt);
        c.bench_function(name, |b| {
            b.iter_batched_ref(
                || warm.clone(),
                |t| t.step(black_box(&r)),
                BatchSize::SmallInput,
            )
        });
    }
}

criterion_group! {
    name = benches;
    config = Criterion::default().measurement_time(std::time::Duration::from_secs(3)).warm_up_time(std::time::Duration::from_secs(1));
    targets = kinematics
}
criterion_main!(benches);
