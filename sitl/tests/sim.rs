//! The closed loop against the targets of the dynamics issue (section VII).

use aeromanip::config::GainsFile;
use aeromanip_sitl::sim::closed_loop::{run, RunOptions, RunResult};
use aeromanip_sitl::sim::sampling::{is_stable, quiet, with_loop_from};
use aeromanip_sitl::sim::scenario::{Orientation, Scenario};
use aeromanip_sitl::sim::sweep::{sweep, SweepOptions};
use std::path::{Path, PathBuf};

fn repo(p: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..").join(p)
}

fn scenario(o: Orientation) -> Scenario {
    Scenario::load(&repo("config/scenarios/paper.toml"), o, None).unwrap()
}

fn fly(s: &Scenario, o: &RunOptions) -> RunResult {
    let r = run(s, o, |_| {}).unwrap();
    assert!(r.stopped.is_none(), "stopped: {:?}", r.stopped);
    r
}

fn assert_meets_targets(r: &RunResult) {
    let m = &r.metrics;
    assert!(
        m.tracking.pos_rms_m < 0.02,
        "position RMS {}",
        m.tracking.pos_rms_m
    );
    assert!(
        m.tracking.ori_rms_deg < 2.0,
        "orientation RMS {}",
        m.tracking.ori_rms_deg
    );
    for rec in &m.recovery {
        for (what, v) in [("position", rec.pos_s), ("orientation", rec.ori_s)] {
            let v = v.unwrap_or(f64::INFINITY);
            assert!(
                v <= 1.5,
                "{} at {}: {what} recovered in {v} s",
                rec.event,
                rec.at
            );
        }
    }
    assert_eq!(m.saturated_s, 0.0, "an actuator limit was hit");
    assert!(m.max_rotor_force_n < m.rotor_limit_n);
    assert!(m.max_joint_torque_nm[0] < m.joint_limit_nm[0]);
    assert!(m.max_joint_torque_nm[1] < m.joint_limit_nm[1]);
}

#[test]
fn the_1khz_tuning_meets_the_targets_with_fixed_orientation() {
    let s = scenario(Orientation::Fixed);
    assert_eq!(s.gains.rate_hz, 1000.0);
    let r = fly(&s, &RunOptions::default());
    assert_eq!(r.ticks, 60_001);
    assert_meets_targets(&r);
}

#[test]
fn the_1khz_tuning_meets_the_targets_with_quintic_orientation() {
    let r = fly(&scenario(Orientation::Quintic), &RunOptions::default());
    assert_meets_targets(&r);
}

#[test]
fn without_observers_the_payload_phase_is_at_least_three_times_worse() {
    let s = scenario(Orientation::Fixed);
    let phase = |r: &RunResult| {
        r.metrics
            .phases
            .iter()
            .find(|p| p.from == 20.0)
            .expect("a phase starts at the pick")
            .errors
            .pos_rms_m
    };
    let with = phase(&fly(&s, &RunOptions::default()));
    let without = phase(&fly(
        &s,
        &RunOptions {
            no_dob: true,
            ..Default::default()
        },
    ));
    assert!(without >= 3.0 * with, "with {with}, without {without}");
}

#[test]
fn runs_repeat_exactly_for_a_seed_and_differ_across_seeds() {
    let mut s = scenario(Orientation::Fixed);
    s.file.duration = 3.0;
    let m = |seed| {
        let r = fly(
            &s,
            &RunOptions {
                seed: Some(seed),
                ..Default::default()
            },
        );
        (r.series.pos.clone(), r.metrics)
    };
    let (a, ma) = m(5);
    let (b, mb) = m(5);
    let (c, _) = m(6);
    assert_eq!(a, b);
    assert_eq!(ma, mb);
    assert_ne!(a, c);
}

fn table2() -> GainsFile {
    aeromanip_sitl::files::gains(&repo("config/gains/table2.toml")).unwrap()
}

#[test]
fn table_ii_is_unstable_at_1khz() {
    let s = scenario(Orientation::Fixed);
    let o = RunOptions {
        rate_hz: Some(1000.0),
        gains: Some(table2().control),
        duration: Some(5.0),
        ..Default::default()
    };
    let r = run(&s, &o, |_| {}).unwrap();
    // Either it leaves the path altogether or it rattles against the limits.
    let bad = r.stopped.is_some() || r.metrics.saturated_s > 1.0;
    assert!(
        bad,
        "Table II at 1 kHz looked stable: {:?}",
        r.metrics.tracking
    );
}

#[test]
fn table_ii_pitch_loop_needs_about_2khz() {
    // The sampling study's finding for θ (docs/control.md): unstable at
    // 1.5 kHz, stable at 3 kHz, against a pole near g·Mn/M ≈ 3400 rad/s.
    let s = quiet(&scenario(Orientation::Fixed));
    let g = with_loop_from(&s.gains.control, &table2().control, 4);
    assert!(!is_stable(&s, &g, 1500.0, 1.0));
    assert!(is_stable(&s, &g, 3000.0, 1.0));
    // The tuning it sits in is stable on its own at the lower rate.
    assert!(is_stable(&s, &s.gains.control, 1500.0, 1.0));
}

#[test]
fn the_sweep_at_20_percent_stays_bounded() {
    let s = scenario(Orientation::Fixed);
    let runs = sweep(
        &s,
        &SweepOptions {
            runs: 2,
            spread: 0.2,
            threads: 2,
            ..Default::default()
        },
        &|_| {},
    );
    assert_eq!(runs.len(), 2);
    for r in &runs {
        assert!(r.stopped.is_none(), "run {}: {:?}", r.run, r.stopped);
        assert!(
            r.metrics.tracking.pos_peak_m < 0.1,
            "run {}: {:?}",
            r.run,
            r.metrics.tracking
        );
    }
    assert_ne!(runs[0].metrics, runs[1].metrics);
}

/// Sweep run `i` (±20 %, thrust errors) flown with `mixer`.
fn sweep_run(s: &Scenario, i: u64, mixer: aeromanip::control::Desaturation) -> RunResult {
    use aeromanip_sitl::plant::PlantParams;
    use aeromanip_sitl::sim::sweep::Perturbation;
    let pert = Perturbation::draw(i, 0.2, s.file.noise.seed);
    let o = RunOptions {
        seed: Some(pert.noise_seed),
        plant: Some(pert.apply(&PlantParams::from_config(&s.config), true)),
        desaturation: Some(mixer),
        ..Default::default()
    };
    run(s, &o, |_| {}).unwrap()
}

#[test]
fn prioritised_desaturation_keeps_plants_that_clipping_loses_or_shakes() {
    use aeromanip::control::Desaturation::{Clip, Prioritised};
    let s = scenario(Orientation::Fixed);
    // Run 23 cannot hover with the payload (rotor 2 needs more than its
    // limit): clipping loses it; the priorities give up yaw and keep it.
    let clip = sweep_run(&s, 23, Clip);
    let prio = sweep_run(&s, 23, Prioritised);
    assert!(clip.stopped.is_some(), "{:?}", clip.metrics.tracking);
    assert!(prio.stopped.is_none(), "{:?}", prio.stopped);
    assert!(
        prio.metrics.tracking.pos_rms_m < 0.15,
        "{:?}",
        prio.metrics.tracking
    );
    // Run 353 can, at the edge: clipping tilts it about, the priorities
    // hold the position (measured 8.0 cm against 1.1 cm RMS).
    let clip = sweep_run(&s, 353, Clip);
    let prio = sweep_run(&s, 353, Prioritised);
    assert!(clip.stopped.is_none() && prio.stopped.is_none());
    let (c, p) = (
        clip.metrics.tracking.pos_rms_m,
        prio.metrics.tracking.pos_rms_m,
    );
    assert!(p < 0.3 * c, "position RMS {p} against {c} clipped");
}

#[test]
fn the_exact_planners_references_track_the_ten_times_helix_far_closer() {
    let s = Scenario::load(
        &repo("config/scenarios/helix_fast.toml"),
        Orientation::Quintic,
        None,
    )
    .unwrap();
    let tracker = fly(&s, &RunOptions::default());
    let planned = fly(
        &s,
        &RunOptions {
            planned: true,
            ..Default::default()
        },
    );
    let whole = |r: &RunResult| r.metrics.phases[0].errors;
    let (t, p) = (whole(&tracker), whole(&planned));
    // Measured: 8.2 cm / 9.7° against 0.49 cm / 1.5° RMS over 0–5 s, and
    // a position peak of 0.76 cm with the plan's lead-in flown (4.6 cm
    // when it started at t = 0, stepping to the plan's tilt).
    assert!(p.pos_rms_m < 0.1 * t.pos_rms_m, "{p:?} against {t:?}");
    assert!(p.pos_peak_m < 0.015, "{p:?}");
    assert!(p.ori_rms_deg < 0.3 * t.ori_rms_deg, "{p:?} against {t:?}");
    assert!(planned.metrics.saturated_s < tracker.metrics.saturated_s);
}
