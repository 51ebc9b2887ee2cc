//! The `aeromanip` binary as a user runs it: JSON lines, CSV, exit codes.

use serde_json::Value;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};

fn bin() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_aeromanip"));
    c.current_dir(env!("CARGO_MANIFEST_DIR"));
    c
}

fn run_with_stdin(args: &[&str], stdin: &str) -> Output {
    let mut child = bin()
        .args(args)
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    child
        .stdin
        .take()
        .unwrap()
        .write_all(stdin.as_bytes())
        .unwrap();
    child.wait_with_output().unwrap()
}

fn lines(o: &Output) -> Vec<Value> {
    String::from_utf8_lossy(&o.stdout)
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect()
}

fn trajectory(name: &str) -> String {
    format!("config/trajectories/{name}")
}

#[test]
fn fk_with_q_matches_the_shared_vector() {
    let o = bin()
        .args(["fk", "--q", "0,0,1,0,0,0,1.047197551197,0.35"])
        .output()
        .unwrap();
    assert!(o.status.success());
    let v: Value = serde_json::from_slice(&o.stdout).unwrap();
    let p: Vec<f64> = serde_json::from_value(v["p_e"].clone()).unwrap();
    let want = [
        0.029146313633713367,
        -0.07492334029601364,
        0.8402289679345318,
    ];
    for k in 0..3 {
        assert!((p[k] - want[k]).abs() < 1e-12);
    }
    assert_eq!(v["R_e"].as_array().unwrap().len(), 3);
    assert_eq!(v["euler_e_zyx"].as_array().unwrap().len(), 3);
}

#[test]
fn fk_stream_answers_every_line_and_flags_bad_ones() {
    let o = run_with_stdin(
        &["fk"],
        "{\"q\":[0,0,1,0,0,0,1.5,0]}\nnot json\n{\"q\":[1,2,3]}\n{\"q\":[0,0,1,0,0,0,1.0,0.2]}\n",
    );
    assert_eq!(o.status.code(), Some(2));
    let l = lines(&o);
    assert_eq!(l.len(), 4);
    assert!(l[0]["p_e"].is_array());
    assert!(l[1]["error"].as_str().unwrap().starts_with("line 2:"));
    assert!(l[2]["error"].as_str().unwrap().starts_with("line 3:"));
    assert!(l[3]["p_e"].is_array());
}

#[test]
fn ik_inverts_fk_and_reports_unreachable_targets() {
    let fk = bin()
        .args(["fk", "--q", "0.2,-0.1,1.1,0.4,0.05,-0.03,1.2,0.3"])
        .output()
        .unwrap();
    let v: Value = serde_json::from_slice(&fk.stdout).unwrap();
    let good =
        serde_json::json!({ "p_e": v["p_e"], "R_e": v["R_e"], "sigma": [0.05, -0.03] }).to_string();
    let by_euler = serde_json::json!({ "p_e": v["p_e"], "euler_e_zyx": v["euler_e_zyx"], "sigma": [0.05, -0.03] }).to_string();
    let unreachable = r#"{"p_e":[0,0,1],"R_e":[[1,0,0],[0,1,0],[0,0,1]],"sigma":[0.3,0.0]}"#;
    let not_rotation = r#"{"p_e":[0,0,1],"R_e":[[1,0,0],[0,2,0],[0,0,1]],"sigma":[0,0]}"#;
    let o = run_with_stdin(
        &["ik"],
        &format!("{good}\n{by_euler}\n{unreachable}\n{not_rotation}\n"),
    );
    let l = lines(&o);
    assert_eq!(l.len(), 4);
    for row in &l[..2] {
        let q: Vec<f64> = serde_json::from_value(row["q"].clone()).unwrap();
        let want = [0.2, -0.1, 1.1, 0.4, 0.05, -0.03, 1.2, 0.3];
        for k in 0..8 {
            assert!((q[k] - want[k]).abs() < 1e-9, "q[{k}] = {}", q[k]);
        }
        assert_eq!(row["case"], 1);
    }
    assert!(
        l[2]["error"]
            .as_str()
            .unwrap()
            .contains("orientation unreachable"),
        "{}",
        l[2]
    );
    assert!(
        l[3]["error"].as_str().unwrap().contains("not orthonormal"),
        "{}",
        l[3]
    );
    // The unreachable target is an answer; the non-rotation is bad input.
    assert_eq!(o.status.code(), Some(2));
}

#[test]
fn ik_refuses_numbers_out_of_range_naming_the_field() {
    let cases = [
        (
            r#"{"p_e":[1e308,0,1],"euler_e_zyx":[0,0,0],"sigma":[0,0]}"#,
            "p_e[0] = 1e308: must be finite and within ±1e4 m",
        ),
        (
            r#"{"p_e":[0,0,1],"euler_e_zyx":[0,0,0],"sigma":[0,2.0]}"#,
            "sigma[1] = 2: must be finite and within ±π/2 rad",
        ),
        (
            r#"{"p_e":[0,0,1],"euler_e_zyx":[0,1e9,0],"sigma":[0,0]}"#,
            "euler_e_zyx[1] = 1e9:",
        ),
        (
            r#"{"p_e":[0,0,1],"euler_e_zyx":[0,0,0],"sigma":[0,0],"theta1_near":-1e20}"#,
            "theta1_near = -1e20:",
        ),
    ];
    for (input, want) in cases {
        let o = run_with_stdin(&["ik"], &format!("{input}\n"));
        assert_eq!(o.status.code(), Some(2), "{input}");
        let l = lines(&o);
        let e = l[0]["error"].as_str().unwrap();
        assert!(
            e.starts_with("line 1: ") && e.contains(want),
            "{input}: {e}"
        );
    }
}

fn ik_track(args: &[&str], dir: &Path) -> (Output, Value, PathBuf) {
    let csv = dir.join("out.csv");
    let mut all = vec!["ik-track"];
    all.extend_from_slice(args);
    all.extend_from_slice(&["--out", csv.to_str().unwrap()]);
    let o = bin().args(&all).output().unwrap();
    let v: Value = serde_json::from_slice(&o.stdout).unwrap_or(Value::Null);
    (o, v, csv)
}

#[test]
fn ik_track_helix_meets_the_fk_bounds_and_writes_the_csv() {
    let dir = tempfile::tempdir().unwrap();
    let (o, v, csv) = ik_track(&["--trajectory", &trajectory("helix.toml")], dir.path());
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(v["max_position_error_m"].as_f64().unwrap() < 1e-9);
    assert!(v["max_orientation_error_rad"].as_f64().unwrap() < 1e-9);
    assert!(v["max_constraint_residual"]["eq24"].as_f64().unwrap() < 1e-3);
    assert!(v["ns_per_step"].as_f64().unwrap() > 0.0);
    let text = std::fs::read_to_string(csv).unwrap();
    let mut rows = text.lines();
    let header: Vec<&str> = rows.next().unwrap().split(',').collect();
    assert_eq!(header.len(), 1 + 8 + 6 + 6 + 2);
    assert_eq!(header[0], "t");
    assert_eq!(*header.last().unwrap(), "res24");
    let body: Vec<&str> = rows.collect();
    assert_eq!(body.len(), 60_001);
    assert!(body.iter().all(|r| r.split(',').count() == header.len()));
}

#[test]
fn ik_track_ten_times_faster_by_flag_and_by_file_agree() {
    let dir = tempfile::tempdir().unwrap();
    let (o1, a, _) = ik_track(
        &["--trajectory", &trajectory("helix.toml"), "--speed", "10"],
        dir.path(),
    );
    let (o2, b, _) = ik_track(
        &["--trajectory", &trajectory("helix_fast.toml")],
        dir.path(),
    );
    assert!(o1.status.success() && o2.status.success());
    assert_eq!(a["steps"], 6001);
    assert_eq!(a["max_constraint_residual"], b["max_constraint_residual"]);
    assert!(a["max_position_error_m"].as_f64().unwrap() < 1e-9);
    assert!(a["max_orientation_error_rad"].as_f64().unwrap() < 1e-9);
}

#[test]
fn the_printed_method_is_reported_as_not_trackable() {
    let o = bin()
        .args([
            "dry-run",
            "--trajectory",
            &trajectory("helix.toml"),
            "--method",
            "paper",
        ])
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(1));
    let v: Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(v["ok"], false);
    assert!(v["failure"]["time"].as_f64().unwrap() < 0.02);
}

#[test]
fn bad_configuration_and_arguments_exit_2_with_the_reason() {
    let dir = tempfile::tempdir().unwrap();
    let bad = dir.path().join("bad.toml");
    let text = std::fs::read_to_string("config/pelican.toml")
        .unwrap()
        .replacen("l2 = 0.085", "l2 = -0.085", 1);
    std::fs::write(&bad, &text).unwrap();
    let line = text.lines().position(|l| l.starts_with("l2 =")).unwrap() + 1;
    let o = bin()
        .args([
            "--config",
            bad.to_str().unwrap(),
            "fk",
            "--q",
            "0,0,1,0,0,0,1,0",
        ])
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(2));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains(&format!(
            "bad.toml:{line}: arm.l2 = -0.085: must lie in (0, 5]"
        )),
        "{err}"
    );

    let o = bin()
        .args(["ik-track", "--trajectory", "nope.toml", "--out", "x.csv"])
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("nope.toml"));
    let o = bin().args(["fk", "--q", "1,2,3"]).output().unwrap();
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("8 comma-separated values, got 3"));
}

#[test]
fn the_embedded_configuration_works_outside_the_repository() {
    // An installed binary: no config/ beside it.
    let dir = tempfile::tempdir().unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_aeromanip"))
        .current_dir(dir.path())
        .arg("params")
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let table = String::from_utf8_lossy(&out.stdout);
    assert!(table.contains("`ZETA_KP_X`") && table.contains("`TRAJ_INDEX`"));
    // A config file's paths are its own directory's: a copy elsewhere
    // without its gains file is refused, naming the file.
    std::fs::write(
        dir.path().join("v.toml"),
        include_str!("../config/pelican.toml"),
    )
    .unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_aeromanip"))
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .arg("--config")
        .arg(dir.path().join("v.toml"))
        .arg("params")
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("gains/rate_mode.toml: cannot read"), "{err}");
}

#[test]
fn run_refuses_out_of_range_rates_from_the_command_line_with_the_files_range() {
    for (args, want) in [
        (&["--rate", "1e-30"][..], "daemon.rate_hz = 1e-30: must lie in [50, 2000] (the range of parameter LOOP_RATE_HZ) (--rate)"),
        (&["--telemetry-hz", "-1"][..], "daemon.telemetry_hz = -1: must lie in [10, 1000] (the range of parameter TEL_FCU_HZ) (--telemetry-hz)"),
    ] {
        let o = bin().arg("run").args(args).output().unwrap();
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success(), "{args:?} started");
        assert!(err.contains(want), "{args:?}: {err}");
    }
}

#[test]
fn run_refuses_a_state_directory_it_cannot_write() {
    let o = bin()
        .args([
            "run",
            "--state-dir",
            "/proc/self",
            "--fcu",
            "udpin:127.0.0.1:0",
        ])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success(), "started: {err}");
    assert!(
        err.contains("daemon.state_dir /proc/self: not a directory this daemon can write"),
        "{err}"
    );
}

#[test]
fn the_exact_planner_writes_its_plan_and_dry_run_finds_the_highest_speed() {
    let dir = tempfile::tempdir().unwrap();
    let (o, v, csv) = ik_track(
        &[
            "--trajectory",
            &trajectory("helix.toml"),
            "--speed",
            "2",
            "--method",
            "bvp",
        ],
        dir.path(),
    );
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert_eq!(v["method"], "bvp");
    assert!(
        v["plan"]["max_constraint_residual"].as_f64().unwrap() < 1e-8,
        "{v}"
    );
    // 30 s with 1 s of rest at each end, at 1 ms.
    let rows = std::fs::read_to_string(csv).unwrap().lines().count();
    assert_eq!(rows, 1 + 32_001);
    let o = bin()
        .args([
            "dry-run",
            "--trajectory",
            &trajectory("helix.toml"),
            "--method",
            "bvp",
            "--speed",
            "3",
        ])
        .output()
        .unwrap();
    let v: Value = serde_json::from_slice(&o.stdout).unwrap();
    assert!(o.status.success(), "{v}");
    let highest = v["highest_feasible_speed"]["speed"].as_f64().unwrap();
    // Set by the 35° tilt limit (tests/planner.rs), not by --speed.
    assert!(highest > 10.0 && highest < 13.0, "{highest}");
    let tilt = v["highest_feasible_speed"]["max_tilt_deg"]
        .as_f64()
        .unwrap();
    assert!(tilt > 34.0 && tilt <= 35.0, "{tilt}");
}

#[test]
fn check_validates_the_files_and_names_a_failing_probe() {
    // The files alone: the embedded configuration passes.
    let o = bin().args(["check", "--offline"]).output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let l = lines(&o);
    let checks: Vec<&str> = l.iter().map(|v| v["check"].as_str().unwrap()).collect();
    assert_eq!(checks, ["config", "gains", "trajectories", "uploads"]);
    assert!(l.iter().all(|v| v["ok"] == true), "{l:?}");
    assert!(!l[2]["names"].as_array().unwrap().is_empty());
    // Nobody on the FCU port and no servo device: both fail, by name, exit 1.
    let port = std::net::UdpSocket::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    let fcu = format!("udpin:127.0.0.1:{port}");
    let o = bin()
        .args([
            "check",
            "--timeout",
            "0.5",
            "--fcu",
            &fcu,
            "--servo-port",
            "/nonexistent/tty",
        ])
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(1));
    let l = lines(&o);
    let fcu_line = l.iter().find(|v| v["check"] == "fcu").unwrap();
    assert_eq!(fcu_line["ok"], false);
    assert!(
        fcu_line["error"]
            .as_str()
            .unwrap()
            .contains("no autopilot heartbeat"),
        "{fcu_line}"
    );
    let servo = l.iter().find(|v| v["check"] == "servo").unwrap();
    assert_eq!(
        (servo["ok"].as_bool(), servo["port"].as_str()),
        (Some(false), Some("/nonexistent/tty"))
    );
    // A bad timeout is bad input.
    let o = bin().args(["check", "--timeout", "-1"]).output().unwrap();
    assert_eq!(
        o.status.code(),
        Some(2),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
}
