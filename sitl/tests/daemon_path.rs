//! The daemon's flight logic flying the SITL vehicle in memory on a
//! simulated clock: deterministic for a seed, and tracking as the demo does.

use aeromanip::config::Config;
use aeromanip::supervisor::State;
use aeromanip_sitl::files;
use aeromanip_sitl::live::SitlConfig;
use aeromanip_sitl::sim::daemon_path::{fly, rms_after, PathRun, Script};
use std::path::{Path, PathBuf};

fn repo(p: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..").join(p)
}

/// The demo's vehicle: the embedded config with its gains file applied.
fn setup() -> (SitlConfig, Config, Vec<aeromanip::trajectory::Trajectory>) {
    let (sitl, _) = SitlConfig::load(&repo("config/sitl.toml")).unwrap();
    let mut cfg = Config::embedded();
    cfg.control = files::gains(&repo("config").join(&cfg.daemon.gains))
        .unwrap()
        .control;
    let trajectories = std::iter::once(&cfg.daemon.trajectory)
        .chain(&cfg.daemon.trajectories)
        .map(|t| files::trajectory(&repo("config").join(t)).unwrap())
        .collect();
    (sitl, cfg, trajectories)
}

fn short(seed: u64) -> PathRun {
    let (sitl, cfg, tr) = setup();
    let script = Script {
        seed,
        track_for: Some(3.0),
        events: false,
        limit: 60.0,
    };
    fly(&sitl, &cfg, tr, &script).unwrap()
}

#[test]
fn two_flights_with_one_seed_write_byte_identical_daemon_csvs() {
    let a = short(7);
    let b = short(7);
    assert_eq!(
        a.states,
        vec![
            State::Idle,
            State::TakingOff,
            State::Hovering,
            State::Tracking,
            State::Landing,
            State::Idle
        ]
    );
    assert!(
        a.daemon_csv.lines().count() > 1000,
        "{} rows",
        a.daemon_csv.lines().count()
    );
    assert!(
        a.daemon_csv == b.daemon_csv,
        "the same seed flew differently"
    );
    // And the comparison can fail: another seed is another noise draw.
    let c = short(8);
    assert!(a.daemon_csv != c.daemon_csv);
}

/// The demo's whole flight in memory, once: it meets the demo's target, and
/// `sim` flying the same loop through the same FCU agrees with it.
#[test]
fn the_demo_flight_in_memory_meets_its_target_and_agrees_with_sim_through_the_fcu() {
    use aeromanip_sitl::sim::closed_loop::{run, FcuModel, RunOptions};
    use aeromanip_sitl::sim::scenario::{Orientation, Scenario};
    let (sitl, cfg, tr) = setup();
    let script = Script {
        seed: sitl.noise.seed,
        track_for: None,
        events: true,
        limit: 200.0,
    };
    let wall = std::time::Instant::now();
    let daemon = fly(&sitl, &cfg, tr, &script).unwrap();
    let wall = wall.elapsed().as_secs_f64();
    let (d_pos, d_ori) = rms_after(&daemon.errors, 5.0);
    eprintln!(
        "in memory: {:.1} s flown in {wall:.2} s wall",
        daemon.sim_seconds
    );
    // The demo's target (docs/performance.md): < 3 cm; it measures ~1.0 cm.
    assert!(d_pos < 0.03, "position RMS {d_pos}");
    assert!(
        d_ori.to_degrees() < 2.0,
        "orientation RMS {}",
        d_ori.to_degrees()
    );
    assert_eq!(daemon.states.last(), Some(&State::Idle));
    assert!(
        !daemon.states.contains(&State::Failsafe),
        "{:?}",
        daemon.states
    );
    // `sim` on the same helix with the same events, flying the same loop
    // through the same FCU and servo models (starting in hover).
    let mut s = Scenario::load(
        &repo("config/scenarios/paper.toml"),
        Orientation::Fixed,
        None,
    )
    .unwrap();
    s.gains.rate_hz = sitl.rate_hz;
    let opts = RunOptions {
        gains: Some(cfg.control.clone()),
        fcu: Some(FcuModel {
            fcu: sitl.fcu.clone(),
            servos: sitl.servos.clone(),
            daemon: cfg.daemon.clone(),
        }),
        ..Default::default()
    };
    let r = run(&s, &opts, |_| {}).unwrap();
    assert!(r.stopped.is_none(), "{:?}", r.stopped);
    let (s_pos, s_ori) = (
        r.metrics.tracking.pos_rms_m,
        r.metrics.tracking.ori_rms_deg.to_radians(),
    );
    eprintln!(
        "after 5 s: daemon path {:.2} cm {:.2}°, sim through the FCU {:.2} cm {:.2}°",
        d_pos * 100.0,
        d_ori.to_degrees(),
        s_pos * 100.0,
        s_ori.to_degrees()
    );
    // Within noise: the two differ in their start (take-off against hover),
    // the servo board's blending and the noise draws; and the daemon's
    // position arrives at 120 Hz, as PX4's EKF delivers it, where `sim`
    // measures every tick (orientation 0.67° → 0.69° with that).
    assert!((d_pos / s_pos - 1.0).abs() < 0.25, "{d_pos} vs {s_pos}");
    assert!((d_ori / s_ori - 1.0).abs() < 0.35, "{d_ori} vs {s_ori}");
}
