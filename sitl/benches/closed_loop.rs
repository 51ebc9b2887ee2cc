//! Per-tick costs of the offline loop: plant step (RK4), controller step,
//! reference (IK tracker + IK at σb,r).

use aeromanip::config::Config;
use aeromanip::control::{
    Controller, ControllerParams, Measurement, MixerParams, NominalModel, ReferenceGenerator,
    SigmaForm,
};
use aeromanip::kinematics::Q8;
use aeromanip::tracker::TrackerParams;
use aeromanip::trajectory::load_trajectory;
use aeromanip_sitl::plant::{Plant, PlantParams};
use criterion::{black_box, criterion_group, criterion_main, Criterion};
use nalgebra::Vector3;
use std::path::Path;

fn bench(c: &mut Criterion) {
    let cfg = Config::embedded();
    let traj = load_trajectory(
        &Path::new(env!("CARGO_MANIFEST_DIR")).join("../config/trajectories/helix_fixed.toml"),
    )
    .unwrap();
    let mut rg = ReferenceGenerator::new(TrackerParams::from_config(&cfg));
    let (reference, plan) = rg.step(&traj.sample(0.0), None).unwrap();
    let mut plant = Plant::new(PlantParams::from_config(&cfg), &plan.q, &Q8::zeros());
    let hover = [2.93, 2.93, 2.93, 2.93, -0.07, 0.01];
    c.bench_function("plant step (RK4, 1 ms)", |b| {
        b.iter(|| plant.step(black_box(1e-3), black_box(&hover)))
    });
    let mut ctl = Controller::new(ControllerParams {
        gains: cfg.control.clone(),
        sigma_form: SigmaForm::Exact,
        use_dob: true,
        nominal: NominalModel::from_config(&cfg),
        mixer: MixerParams::from_config(&cfg),
        actuation: aeromanip::control::Actuation::Paper,
    });
    let m = Measurement {
        q: plan.q,
        qd: Q8::zeros(),
        accel: Vector3::zeros(),
    };
    c.bench_function("controller step", |b| {
        b.iter(|| {
            ctl.step(1e-3, black_box(&m), black_box(&reference))
                .unwrap()
        })
    });
    let mut t = 0.0;
    let mut rg = ReferenceGenerator::new(TrackerParams::from_config(&cfg));
    c.bench_function("reference step (tracker + IK at σb,r)", |b| {
        b.iter(|| {
            t += 1e-3;
            if t > 59.0 {
                t = 0.0;
                rg = ReferenceGenerator::new(TrackerParams::from_config(&cfg));
            }
            rg.step(&traj.sample(t), Some([0.0, 0.0])).unwrap()
        })
    });
}

criterion_group!(benches, bench);
criterion_main!(benches);
