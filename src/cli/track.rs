//! `ik-track` and `dry-run`.

use super::{TrackArgs, EXIT_NOT_FLYABLE};
use aeromanip::config::{Config, TrackerMethod};
use aeromanip::dry_run::{run_tracker, steps_for, FlightLimits, TrackSummary};
use aeromanip::kinematics::fk;
use aeromanip::rotation::matrix_to_euler_zyx;
use aeromanip::tracker::{TrackPoint, Tracker, TrackerParams};
use aeromanip::trajectory::{EeReference, Trajectory};
use anyhow::{bail, Context};
use serde_json::json;
use std::io::Write;
use std::path::Path;
use std::process::ExitCode;
use std::time::Instant;

const CSV_HEADER: &str = "t,x,y,z,psi,theta,phi,theta1,theta2,\
ref_xe,ref_ye,ref_ze,ref_psie,ref_thetae,ref_phie,\
fk_xe,fk_ye,fk_ze,fk_psie,fk_thetae,fk_phie,res23,res24";

pub fn ik_track(cfg: &Config, args: &TrackArgs, out: Option<&Path>) -> anyhow::Result<ExitCode> {
    let mut traj = crate::files::trajectory(&args.trajectory).context("trajectory refused")?;
    if let Some(k) = args.speed {
        if !(k.is_finite() && k > 0.0) {
            bail!("--speed {k}: must be a finite number greater than 0");
        }
        traj = traj.with_speed(k);
    }
    let mut params = TrackerParams::from_config(cfg);
    if let Some(m) = args.method.and_then(|m| m.tracker()) {
        params.method = m;
    }
    if let Some(dt) = args.dt {
        if !(dt.is_finite() && dt > 0.0 && dt <= 0.1) {
            bail!("--dt {dt}: must lie in (0, 0.1] s");
        }
        params.dt = dt;
    }
    let limits = FlightLimits {
        max_tilt: cfg.limits.max_tilt,
        max_thrust: 4.0 * cfg.vehicle.max_rotor_thrust,
    };
    if args.method == Some(super::MethodArg::Bvp) {
        return plan_bvp(&traj, &params, &limits, out);
    }

    let mut rows: Vec<(f64, EeReference, TrackPoint)> = Vec::new();
    let record = out.is_some();
    let summary = run_tracker(&traj, &params, &limits, |t, r, p| {
        if record {
            rows.push((t, *r, *p));
        }
    });
    let ns_per_step = time_steps(&traj, &params);

    if let Some(path) = out {
        write_csv(path, &params, &rows).with_context(|| format!("writing {}", path.display()))?;
    }
    print_summary(&traj, &params, &summary, ns_per_step, out);
    if !summary.ok() {
        return Ok(ExitCode::from(EXIT_NOT_FLYABLE));
    }
    Ok(ExitCode::SUCCESS)
}

/// `--method bvp`: the exact planner; without `--out` (dry-run) also the
/// highest speed factor with a plan inside the limits.
fn plan_bvp(
    traj: &Trajectory,
    params: &TrackerParams,
    limits: &FlightLimits,
    out: Option<&Path>,
) -> anyhow::Result<ExitCode> {
    use aeromanip::planner::PlanOptions;
    use aeromanip::planner::{highest_speed, max_thrust, max_tilt as tilt_of, plan, within};
    let o = PlanOptions::default();
    let start = Instant::now();
    let result = plan(traj, params, &o);
    let plan_s = start.elapsed().as_secs_f64();
    let (ok, summary) = match &result {
        Ok(p) => {
            let ok = within(p, params, limits);
            (
                ok,
                json!({
                    "ok": ok,
                    "samples": p.points.len(),
                    "newton_iterations": p.iterations,
                    "max_constraint_residual": p.max_residual,
                    "max_tilt_deg": tilt_of(p).to_degrees(),
                    "limit_tilt_deg": limits.max_tilt.to_degrees(),
                    "max_thrust_n": max_thrust(p, params.body_mass),
                    "limit_thrust_n": limits.max_thrust,
                    "plan_s": plan_s,
                    "ms_per_trajectory_second": plan_s * 1e3 / traj.duration(),
                }),
            )
        }
        Err(e) => (
            false,
            json!({ "ok": false, "failure": e.to_string(), "plan_s": plan_s }),
        ),
    };
    if let (Some(path), Ok(p)) = (out, &result) {
        let rows: Vec<(f64, EeReference, TrackPoint)> =
            p.t.iter()
                .zip(&p.points)
                .map(|(&t, x)| (t, traj.sample(t.clamp(0.0, traj.duration())), *x))
                .collect();
        write_csv(path, params, &rows).with_context(|| format!("writing {}", path.display()))?;
    }
    let highest = out.is_none().then(|| {
        highest_speed(traj, params, &o, limits, 20.0).map(|(s, p)| {
            json!({
                "speed": s,
                "max_tilt_deg": tilt_of(&p).to_degrees(),
                "max_thrust_n": max_thrust(&p, params.body_mass),
            })
        })
    });
    let v = json!({
        "trajectory": traj.name,
        "speed": traj.speed,
        "duration_s": traj.duration(),
        "method": "bvp",
        "dt_s": params.dt,
        "plan": summary,
        "highest_feasible_speed": highest,
        "csv": out.map(|p| p.display().to_string()),
    });
    let _ = writeln!(
        std::io::stdout(),
        "{}",
        serde_json::to_string_pretty(&v).expect("plain JSON")
    );
    Ok(if ok {
        ExitCode::SUCCESS
    } else {
        ExitCode::from(EXIT_NOT_FLYABLE)
    })
}

/// Median over five passes of the bare tracker loop (no checks, no I/O), ns per step.
fn time_steps(traj: &Trajectory, params: &TrackerParams) -> Option<f64> {
    let n = steps_for(traj, params.dt);
    let refs: Vec<EeReference> = (0..n).map(|i| traj.sample(i as f64 * params.dt)).collect();
    let mut samples = Vec::new();
    for _ in 0..5 {
        let mut tr = Tracker::new(params.clone());
        let start = Instant::now();
        for r in &refs {
            if tr.step(r).is_err() {
                return None;
            }
        }
        samples.push(start.elapsed().as_nanos() as f64 / n as f64);
    }
    samples.sort_by(f64::total_cmp);
    Some(samples[2])
}

fn write_csv(
    path: &Path,
    params: &TrackerParams,
    rows: &[(f64, EeReference, TrackPoint)],
) -> anyhow::Result<()> {
    let mut w = std::io::BufWriter::new(std::fs::File::create(path)?);
    writeln!(w, "{CSV_HEADER}")?;
    for (t, r, p) in rows {
        let pose = fk(&params.geometry, &p.q);
        let er = matrix_to_euler_zyx(&r.r);
        let ef = matrix_to_euler_zyx(&pose.r);
        write!(w, "{t:.6}")?;
        for v in p.q.iter() {
            write!(w, ",{v:.12e}")?;
        }
        for v in [
            r.p.x, r.p.y, r.p.z, er[0], er[1], er[2], pose.p.x, pose.p.y, pose.p.z, ef[0], ef[1],
            ef[2],
        ] {
            write!(w, ",{v:.12e}")?;
        }
        writeln!(w, ",{:.6e},{:.6e}", p.residual[0], p.residual[1])?;
    }
    w.flush()?;
    Ok(())
}

fn print_summary(
    traj: &Trajectory,
    params: &TrackerParams,
    s: &TrackSummary,
    ns: Option<f64>,
    out: Option<&Path>,
) {
    let method = match params.method {
        TrackerMethod::Paper => "paper",
        TrackerMethod::Exact => "exact",
    };
    let v = json!({
        "trajectory": traj.name,
        "speed": traj.speed,
        "duration_s": traj.duration(),
        "method": method,
        "dt_s": params.dt,
        "steps": s.steps,
        "ok": s.ok(),
        "max_position_error_m": s.max_position_error,
        "max_orientation_error_rad": s.max_orientation_error,
        "max_constraint_residual": { "eq23": s.max_residual[0], "eq24": s.max_residual[1] },
        "rms_constraint_residual": { "eq23": s.rms_residual[0], "eq24": s.rms_residual[1] },
        "max_tilt_deg": s.max_tilt.to_degrees(),
        "max_thrust_n": s.max_thrust,
        "failure": s.failure,
        "first_violation": s.first_violation,
        "ns_per_step": ns,
        "csv": out.map(|p| p.display().to_string()),
    });
    // A closed pipe (`| head`) is the reader's choice, not an error.
    let _ = writeln!(
        std::io::stdout(),
        "{}",
        serde_json::to_string_pretty(&v).expect("plain JSON")
    );
}
