//! Robustness: the scenario flown N times against plants whose parameters are
//! each off by up to ±`spread` (uniform), with a different noise seed each,
//! in parallel on every core.

use super::closed_loop::{run, RunOptions};
use super::metrics::Metrics;
use super::noise::Rng;
use super::scenario::Event;
use super::scenario::Scenario;
use super::sweep_file::Shard;
use crate::plant::{Plant, PlantParams};
use aeromanip::control::ReferenceGenerator;
use aeromanip::kinematics::Q8;
use aeromanip::tracker::TrackerParams;
use serde::{Deserialize, Serialize};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Mutex;

/// Scale factors applied to one run's plant.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Perturbation {
    pub body_mass: f64,
    pub inertia: [f64; 3],
    pub arm_masses: [f64; 3],
    /// True/nominal thrust coefficient KFj, per rotor.
    pub kf: [f64; 4],
    /// True/nominal drag coefficient KMj, per rotor.
    pub km: [f64; 4],
    pub noise_seed: u64,
}

impl Perturbation {
    pub fn draw(run: u64, spread: f64, base_seed: u64) -> Self {
        let mut rng = Rng::new(0x5eed_0000 ^ run.wrapping_mul(0x9e37_79b9) ^ base_seed);
        let mut f = || 1.0 + spread * (2.0 * rng.uniform() - 1.0);
        Perturbation {
            body_mass: f(),
            inertia: [f(), f(), f()],
            arm_masses: [f(), f(), f()],
            kf: [f(), f(), f(), f()],
            km: [f(), f(), f(), f()],
            noise_seed: base_seed.wrapping_add(run),
        }
    }

    /// The perturbed plant. The paper's inputs are rotor forces, so a wrong
    /// KFj or KMj changes N (21) through γj = KMj/KFj and the gyroscopic
    /// term; with `thrust_errors` a wrong KFj also scales the force each
    /// command produces (a rotor commanded by speed from the nominal KFj).
    pub fn apply(&self, p: &PlantParams, thrust_errors: bool) -> PlantParams {
        let mut p = p.clone();
        let parts = &mut p.chain.parts;
        parts[0].mass *= self.body_mass;
        for k in 0..3 {
            parts[0].inertia[(k, k)] *= self.inertia[k];
        }
        // Arm parts 1..4: bracket, link 1, link 2; a link's inertia scales
        // with its mass.
        for (k, part) in parts[1..4].iter_mut().enumerate() {
            part.mass *= self.arm_masses[k];
            part.inertia *= self.arm_masses[k];
        }
        for j in 0..4 {
            if thrust_errors {
                p.rotors.thrust_gain[j] *= self.kf[j];
            }
            p.rotors.kf[j] *= self.kf[j];
            p.rotors.km[j] *= self.km[j];
        }
        p
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SweepRun {
    pub run: u64,
    pub perturbation: Perturbation,
    /// The force a level hover needs at the start pose, with the scenario's
    /// worst actuator factor and heaviest payload, from the rotor nearest
    /// its limit, N.
    #[serde(deserialize_with = "super::metrics::f64_or_null")]
    pub hover_need_n: f64,
    /// That rotor's limit, N: the command limit times its force per
    /// command, when that is below 1 (a rotor commanded by speed, at its
    /// top speed, gives KFj·Ωmax²), and never above the force limit.
    #[serde(deserialize_with = "super::metrics::f64_or_null")]
    pub hover_limit_n: f64,
    /// Whether that hover lies inside every actuator limit (rotors in
    /// [0, limit], joint torques within theirs). If not, no controller can
    /// hold this plant still; a failure to solve counts as "can hover", so
    /// that it is not excused.
    pub can_hover: bool,
    pub metrics: Metrics,
    pub stopped: Option<String>,
}

/// Run the variations of `shard` among `runs` on `threads` threads.
#[derive(Debug, Clone, Copy, Default)]
pub struct SweepOptions {
    pub runs: u64,
    pub shard: Shard,
    pub spread: f64,
    pub no_dob: bool,
    pub thrust_errors: bool,
    pub threads: usize,
    pub desaturation: Option<aeromanip::control::Desaturation>,
}

/// The runs in run order; `done` hears of each as it ends (from any thread).
pub fn sweep(s: &Scenario, so: &SweepOptions, done: &(dyn Fn(&SweepRun) + Sync)) -> Vec<SweepRun> {
    let spread = so.spread;
    let mine: Vec<u64> = so.shard.runs(so.runs).collect();
    let nominal = PlantParams::from_config(&s.config);
    let next = AtomicUsize::new(0);
    let out = Mutex::new(Vec::with_capacity(mine.len()));
    std::thread::scope(|scope| {
        for _ in 0..so.threads.max(1) {
            scope.spawn(|| {
                while let Some(&i) = mine.get(next.fetch_add(1, Ordering::Relaxed)) {
                    let pert = Perturbation::draw(i, spread, s.file.noise.seed);
                    let o = RunOptions {
                        no_dob: so.no_dob,
                        seed: Some(pert.noise_seed),
                        plant: Some(pert.apply(&nominal, so.thrust_errors)),
                        desaturation: so.desaturation,
                        ..Default::default()
                    };
                    let (hover_need_n, hover_limit_n, can_hover) =
                        hover_need(s, o.plant.as_ref().expect("set above"));
                    let r = match run(s, &o, |_| {}) {
                        Ok(r) => SweepRun {
                            run: i,
                            hover_need_n,
                            hover_limit_n,
                            can_hover,
                            perturbation: pert,
                            stopped: r.stopped.map(|(t, why)| format!("t = {t:.3} s: {why}")),
                            metrics: r.metrics,
                        },
                        Err(e) => panic!("run {i}: {e:#}"),
                    };
                    done(&r);
                    out.lock().unwrap().push(r);
                }
            });
        }
    });
    let mut v = out.into_inner().unwrap();
    v.sort_by_key(|r| r.run);
    v
}

/// See [`SweepRun::hover_need_n`] and [`SweepRun::can_hover`].
pub fn hover_need(s: &Scenario, p: &PlantParams) -> (f64, f64, bool) {
    let mut rg = ReferenceGenerator::new(TrackerParams::from_config(&s.config));
    let Ok((_, plan)) = rg.step(&s.trajectory.sample(0.0), None) else {
        return (f64::NAN, f64::NAN, true);
    };
    let mut q = plan.q;
    q[4] = 0.0;
    q[5] = 0.0;
    let mut plant = Plant::new(p.clone(), &q, &Q8::zeros());
    let mut factor: f64 = 1.0;
    let mut payload: f64 = 0.0;
    let mut held: f64 = 0.0;
    for e in &s.file.events {
        match *e {
            Event::ActuatorLoss { factor: f, .. } => factor = factor.min(f),
            Event::Pick { mass, .. } => {
                held += mass;
                payload = payload.max(held);
            }
            Event::Release { .. } => held = 0.0,
        }
    }
    plant.set_actuator_loss(factor);
    if payload > 0.0 {
        plant.pick(payload);
    }
    match plant.hover_inputs() {
        Some(u) => {
            let limit = |j: usize| p.rotors.max_thrust * p.rotors.thrust_gain[j].min(1.0);
            let busiest = (0..4)
                .max_by(|&a, &b| (u[a] / limit(a)).total_cmp(&(u[b] / limit(b))))
                .expect("four rotors");
            let rotors_ok = (0..4).all(|j| (0.0..=limit(j)).contains(&u[j]));
            let joints_ok = (0..2).all(|k| u[4 + k].abs() <= p.joint_torque_limit[k]);
            (u[busiest], limit(busiest), rotors_ok && joints_ok)
        }
        None => (f64::NAN, f64::NAN, true),
    }
}

/// Median and worst (largest) of a list.
pub fn median_worst(mut v: Vec<f64>) -> (f64, f64) {
    v.sort_by(f64::total_cmp);
    let n = v.len();
    if n == 0 {
        return (f64::NAN, f64::NAN);
    }
    let med = if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    };
    (med, v[n - 1])
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn perturbations_stay_in_the_spread_and_repeat() {
        let a = Perturbation::draw(3, 0.2, 1);
        let b = Perturbation::draw(3, 0.2, 1);
        let c = Perturbation::draw(4, 0.2, 1);
        assert_eq!(format!("{a:?}"), format!("{b:?}"));
        assert_ne!(format!("{a:?}"), format!("{c:?}"));
        let all: Vec<f64> = (0..200)
            .flat_map(|i| {
                let p = Perturbation::draw(i, 0.2, 1);
                let mut v = vec![p.body_mass];
                v.extend(p.inertia);
                v.extend(p.arm_masses);
                v.extend(p.kf);
                v.extend(p.km);
                v
            })
            .collect();
        assert!(all.iter().all(|f| (0.8..=1.2).contains(f)));
        // ... and they use the range, not a corner of it.
        assert!(all.iter().any(|&f| f < 0.82) && all.iter().any(|&f| f > 1.18));
    }

    #[test]
    fn median_and_worst() {
        assert_eq!(median_worst(vec![3.0, 1.0, 2.0]), (2.0, 3.0));
        assert_eq!(median_worst(vec![4.0, 1.0, 2.0, 3.0]), (2.5, 4.0));
    }
}
