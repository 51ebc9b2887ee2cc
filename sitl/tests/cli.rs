//! The aeromanip-sitl binary: output formats, plots, refusals.

use std::path::{Path, PathBuf};
use std::process::Command;

/// Run the binary to completion with `args`.
fn run(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_aeromanip-sitl"))
        .args(args)
        .output()
        .unwrap()
}

fn repo(p: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..").join(p)
}

/// The paper scenario shortened to `duration` s, with absolute paths.
fn short_scenario(dir: &Path, duration: f64, extra: &str) -> PathBuf {
    let text = std::fs::read_to_string(repo("config/scenarios/paper.toml")).unwrap();
    let base = repo("config/scenarios");
    let text = text
        .replace("duration = 60.0", &format!("duration = {duration}"))
        .replace("\"../", &format!("\"{}/../", base.display()));
    let text = text
        .lines()
        .take_while(|l| !l.starts_with("[[events]]"))
        .collect::<Vec<_>>()
        .join("\n")
        + "\n"
        + extra;
    let p = dir.join("s.toml");
    std::fs::write(&p, text).unwrap();
    p
}

#[test]
fn sim_writes_the_log_the_plots_and_the_table() {
    let dir = tempfile::tempdir().unwrap();
    let s = short_scenario(
        dir.path(),
        6.0,
        "[[events]]\nkind = \"pick\"\nat = 5.5\nmass = 0.2\n",
    );
    let out = dir.path().join("run");
    let o = run(&[
        "sim",
        "--scenario",
        s.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(
        o.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&o.stderr)
    );
    for f in ["pose.png", "effort.png", "trajectory.png"] {
        let bytes = std::fs::read(out.join(f)).unwrap();
        assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n", "{f} is not a PNG");
        assert!(bytes.len() > 10_000, "{f} looks empty");
    }
    let log = std::fs::read_to_string(out.join("log.csv")).unwrap();
    let mut lines = log.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    assert_eq!(header[0], "t");
    assert!(header.contains(&"dob_z") && header.contains(&"tau2") && header.contains(&"pos_err"));
    let rows: Vec<&str> = lines.collect();
    assert_eq!(rows.len(), 601, "100 Hz over 6 s");
    assert!(rows.iter().all(|r| r.split(',').count() == header.len()));
    // The payload column shows the pick.
    let payload = header.iter().position(|h| *h == "payload").unwrap();
    let last: Vec<&str> = rows.last().unwrap().split(',').collect();
    assert_eq!(last[payload], "0.2");
    assert!(
        stdout.contains("pos RMS")
            && stdout.contains("pick 200 g")
            && stdout.contains("largest rotor force")
    );
    // No progress bar when stderr is not a terminal.
    assert!(!String::from_utf8_lossy(&o.stderr).contains('#'));
    let m: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("metrics.json")).unwrap()).unwrap();
    assert!(m["tracking"]["pos_rms_m"].as_f64().unwrap() < 0.02);
}

#[test]
fn a_bad_scenario_is_refused_naming_the_file_line_and_key() {
    let dir = tempfile::tempdir().unwrap();
    let s = short_scenario(
        dir.path(),
        6.0,
        "[[events]]\nkind = \"actuator_loss\"\nat = 2.0\nfactor = 1.5\n",
    );
    let o = run(&[
        "sim",
        "--scenario",
        s.to_str().unwrap(),
        "--out",
        dir.path().join("x").to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(2));
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(
        e.contains("s.toml:") && e.contains("events[0].factor") && e.contains("1.5"),
        "{e}"
    );
    // An unknown key is refused too.
    let s = short_scenario(dir.path(), 6.0, "colour = \"red\"\n");
    let o = run(&[
        "sim",
        "--scenario",
        s.to_str().unwrap(),
        "--out",
        dir.path().join("x").to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("colour"));
}

#[test]
fn open_loop_keeps_its_format_and_free_fall_is_free_fall() {
    let dir = tempfile::tempdir().unwrap();
    let inputs = dir.path().join("in.csv");
    std::fs::write(
        &inputs,
        "t,F1,F2,F3,F4,tau1,tau2\n0,0,0,0,0,0,0\n0.5,0,0,0,0,0,0\n",
    )
    .unwrap();
    let out = dir.path().join("out.csv");
    let o = run(&[
        "open-loop",
        "--inputs",
        inputs.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--q0",
        "0,0,10,0,0,0,1.5707963267948966,0",
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let text = std::fs::read_to_string(&out).unwrap();
    let rows: Vec<Vec<f64>> = text
        .lines()
        .skip(1)
        .map(|l| l.split(',').map(|c| c.parse().unwrap()).collect())
        .collect();
    assert_eq!(rows.len(), 501);
    assert!(rows.iter().all(|r| r.len() == 17));
    let last = rows.last().unwrap();
    assert!((last[0] - 0.5).abs() < 1e-12);
    // z = 10 − g t²/2, ż = −g t, everything else still (arm hanging straight).
    assert!(
        (last[3] - (10.0 - 0.5 * 9.81 * 0.25)).abs() < 1e-9,
        "{}",
        last[3]
    );
    assert!((last[11] + 9.81 * 0.5).abs() < 1e-9);
    assert!((last[7] - std::f64::consts::FRAC_PI_2).abs() < 1e-9 && last[15].abs() < 1e-9);
}

#[test]
fn open_loop_refuses_bad_rows_by_line_and_field() {
    let dir = tempfile::tempdir().unwrap();
    let inputs = dir.path().join("in.csv");
    std::fs::write(&inputs, "0,1,1,1,1,0,0\n0.1,1,x,1,1,0,0\n").unwrap();
    let o = run(&[
        "open-loop",
        "--inputs",
        inputs.to_str().unwrap(),
        "--out",
        dir.path().join("o.csv").to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(2));
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(e.contains("in.csv:2") && e.contains("F2"), "{e}");
    std::fs::write(&inputs, "0,1,1,1,1,0,0\n0.0,1,1,1,1,0,0\n").unwrap();
    let o = run(&[
        "open-loop",
        "--inputs",
        inputs.to_str().unwrap(),
        "--out",
        dir.path().join("o.csv").to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("does not increase"));
}

/// `sweep` with `extra` arguments into `dir`; its sweep.json as text.
fn sweep_into(scenario: &Path, dir: &Path, extra: &[&str]) -> String {
    let mut args = vec![
        "sweep",
        "--scenario",
        scenario.to_str().unwrap(),
        "--runs",
        "5",
        "--threads",
        "2",
        "--out",
        dir.to_str().unwrap(),
    ];
    args.extend_from_slice(extra);
    let o = run(&args);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    // The progress bar is for terminals: nothing on a piped stderr.
    assert!(
        o.stderr.is_empty(),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    std::fs::read_to_string(dir.join("sweep.json")).unwrap()
}

#[test]
fn a_sharded_sweep_merges_into_the_whole_sweep_and_bad_shards_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let s = short_scenario(dir.path(), 3.0, "");
    let whole = sweep_into(&s, &dir.path().join("whole"), &[]);
    let shards: Vec<PathBuf> = (0..3)
        .map(|i| {
            let d = dir.path().join(format!("shard{i}"));
            let text = sweep_into(&s, &d, &["--shard", &format!("{i}/3")]);
            assert!(text.contains(&format!("\"index\": {i}")), "{text}");
            d.join("sweep.json")
        })
        .collect();
    // Shard 1/3 of 5 runs holds runs 1 and 4.
    let one: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&shards[1]).unwrap()).unwrap();
    let ids: Vec<u64> = one["runs"]
        .as_array()
        .unwrap()
        .iter()
        .map(|r| r["run"].as_u64().unwrap())
        .collect();
    assert_eq!(ids, [1, 4]);

    let merged = dir.path().join("merged");
    let p = |x: &PathBuf| x.to_str().unwrap().to_string();
    let o = run(&[
        "sweep-merge",
        &p(&shards[2]),
        &p(&shards[0]),
        &p(&shards[1]),
        "--out",
        merged.to_str().unwrap(),
    ]);
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(stdout.contains("merged 3 shard(s): 5 runs"), "{stdout}");
    assert!(stdout.contains("completed 5 of 5"), "{stdout}");
    let text = std::fs::read_to_string(merged.join("sweep.json")).unwrap();
    assert_eq!(text, whole, "the merge differs from the unsharded sweep");

    let refused = |files: &[&str], needle: &str| {
        let mut args = vec!["sweep-merge"];
        args.extend_from_slice(files);
        let o = run(&args);
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(2), "{err}");
        assert!(err.contains(needle), "{needle:?} not in {err}");
    };
    refused(&[&p(&shards[0]), &p(&shards[2])], "shard(s) 1 of 3 missing");
    refused(
        &[&p(&shards[0]), &p(&shards[1]), &p(&shards[1])],
        "shard 1/3 again",
    );
    // A shard from a sweep with another spread.
    let other = dir.path().join("other");
    sweep_into(&s, &other, &["--shard", "1/3", "--spread", "0.1"]);
    let other = other.join("sweep.json");
    refused(
        &[&p(&shards[0]), &p(&other), &p(&shards[2])],
        "spread is 0.1, but",
    );
    // A shard with a run taken out.
    let mut v = one.clone();
    v["runs"].as_array_mut().unwrap().pop();
    let cut = dir.path().join("cut.json");
    std::fs::write(&cut, v.to_string()).unwrap();
    refused(
        &[&p(&shards[0]), cut.to_str().unwrap(), &p(&shards[2])],
        "should hold runs [1, 4], holds run 1",
    );
    let o = run(&[
        "sweep",
        "--scenario",
        s.to_str().unwrap(),
        "--runs",
        "5",
        "--shard",
        "3/3",
    ]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(err.contains("I below N"), "{err}");
}

#[test]
fn plan_compare_prints_both_methods_residuals_and_draws_them() {
    let dir = tempfile::tempdir().unwrap();
    let traj = repo("config/trajectories/helix.toml");
    let o = run(&[
        "plan-compare",
        "--trajectory",
        traj.to_str().unwrap(),
        "--speed",
        "10",
        "--out",
        dir.path().to_str().unwrap(),
    ]);
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(
        o.status.success(),
        "{stdout}{}",
        String::from_utf8_lossy(&o.stderr)
    );
    let worst = |name: &str| -> [f64; 2] {
        let line = stdout.lines().find(|l| l.starts_with(name)).expect(name);
        let v: Vec<f64> = line[name.len()..]
            .split_whitespace()
            .map(|x| x.parse().unwrap())
            .collect();
        [v[0], v[1]]
    };
    // The tracker misses (24) by 0.45 at 10×; the plan holds to rounding.
    assert!(worst("quasi-static tracker")[1] > 0.1, "{stdout}");
    assert!(worst("exact planner").iter().all(|&r| r < 1e-8), "{stdout}");
    let png = std::fs::read(dir.path().join("methods.png")).unwrap();
    assert_eq!(&png[1..4], b"PNG");
    assert!(png.len() > 20_000, "{} bytes", png.len());
}
