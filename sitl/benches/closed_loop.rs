//! Per-tick costs of the loop: plant step (RK4), the whole control-loop
//! step (Fig. 7, as the daemon and `sim` fly it), and its parts (the
//! controller alone, the reference: IK tracker + IK at σb,r).

use aeromanip::config::Config;
use aeromanip::control::{
    ControlLoop, ControlLoopParams, Controller, Measurement, ReferenceGenerator, SigmaForm,
};
use aeromanip::kinematics::Q8;
use aeromanip::trajectory::parse_trajectory;
use aeromanip_sitl::plant::{Plant, PlantParams};
use criterion::{black_box, criterion_group, criterion_main, Criterion};
use nalgebra::Vector3;

fn bench(c: &mut Criterion) {
    let cfg = Config::embedded();
    let traj = parse_trajectory(
        include_str!("../../config/trajectories/helix_fixed.toml"),
        "helix_fixed.toml",
    )
    .unwrap();
    let paper = ControlLoopParams::paper(&cfg, cfg.control.clone(), 1000.0, SigmaForm::Exact, true);
    let (reference, q0) = ControlLoop::first_plan(&paper.tracker, &traj.sample(0.0)).unwrap();
    let mut plant = Plant::new(PlantParams::from_config(&cfg), &q0, &Q8::zeros());
    let hover = [2.93, 2.93, 2.93, 2.93, -0.07, 0.01];
    c.bench_function("plant step (RK4, 1 ms)", |b| {
        b.iter(|| plant.step(black_box(1e-3), black_box(&hover)))
    });
    let m = Measurement {
        q: q0,
        qd: Q8::zeros(),
        accel: Vector3::zeros(),
    };
    let mut ctl = Controller::new(paper.controller.clone());
    c.bench_function("controller step", |b| {
        b.iter(|| {
            ctl.step(1e-3, black_box(&m), black_box(&reference))
                .unwrap()
        })
    });
    let mut t = 0.0;
    let mut rg = ReferenceGenerator::new(paper.tracker.clone());
    c.bench_function("reference step (tracker + IK at σb,r)", |b| {
        b.iter(|| {
            t += 1e-3;
            if t > 59.0 {
                t = 0.0;
                rg = ReferenceGenerator::new(paper.tracker.clone());
            }
            rg.step(&traj.sample(t), Some([0.0, 0.0])).unwrap()
        })
    });
    for (name, params) in [
        ("control loop step (paper, rotor forces)", paper.clone()),
        (
            "control loop step (daemon, FCU rates)",
            ControlLoopParams::for_fcu(&cfg, 1000.0),
        ),
    ] {
        let mut t = 0.0;
        let mut lp = ControlLoop::new(params.clone());
        c.bench_function(name, |b| {
            b.iter(|| {
                t += 1e-3;
                if t > 59.0 {
                    t = 0.0;
                    lp = ControlLoop::new(params.clone());
                }
                lp.step(1e-3, &traj.sample(t), black_box(&m)).unwrap()
            })
        });
    }
}

criterion_group!(benches, bench);
criterion_main!(benches);
