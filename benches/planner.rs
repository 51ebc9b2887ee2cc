//! The exact planner on the 60 s helix at 1 kHz, at 1× and 10×. Divide by
//! the trajectory's 60 s for ms per second of trajectory.
//!
//! Run: `cargo bench --bench planner`. Figures go in docs/kinematics.md.

use aeromanip::config::Config;
use aeromanip::planner::{plan, PlanOptions};
use aeromanip::tracker::TrackerParams;
use aeromanip::trajectory::parse_trajectory;
use criterion::{black_box, criterion_group, criterion_main, Criterion};

fn planner(c: &mut Criterion) {
    let p = TrackerParams::from_config(&Config::embedded());
    let helix = parse_trajectory(
        include_str!("../config/trajectories/helix.toml"),
        "helix.toml",
    )
    .unwrap();
    let o = PlanOptions::default();
    for speed in [1.0, 10.0] {
        let traj = helix.clone().with_speed(speed);
        c.bench_function(&format!("plan_helix_{speed}x"), |b| {
            b.iter(|| plan(black_box(&traj), &p, &o).unwrap())
        });
    }
}

criterion_group! {
    name = benches;
    config = Criterion::default().sample_size(10).measurement_time(std::time::Duration::from_secs(10)).warm_up_time(std::time::Duration::from_secs(1));
    targets = planner
}
criterion_main!(benches);
