//! `aeromanip-sitl score`: a live flight scored on the SITL's ground truth
//! against the daemon's logged references, with the offline run's metrics
//! and plots.

use super::Failure;
use aeromanip::rotation::{euler_zyx_to_matrix, rotation_angle_between};
use aeromanip_sitl::plot;
use aeromanip_sitl::sim::closed_loop::LogRow;
use aeromanip_sitl::sim::metrics::{Metrics, Series};
use aeromanip_sitl::sim::scenario::Event;
use anyhow::{anyhow, Context};
use std::collections::HashMap;
use std::path::PathBuf;

#[derive(clap::Args)]
pub struct Args {
    #[arg(long)]
    truth: PathBuf,
    #[arg(long)]
    daemon_log: PathBuf,
    #[arg(long)]
    out: PathBuf,
    /// Score without the paper's events (loss at 15 s, pick 20 s, release 40 s).
    #[arg(long)]
    no_events: bool,
}

fn read_csv(path: &PathBuf) -> anyhow::Result<(Vec<String>, Vec<Vec<String>>)> {
    let text = std::fs::read_to_string(path)
        .with_context(|| format!("{}: cannot read", path.display()))?;
    let mut lines = text.lines();
    let header: Vec<String> = lines
        .next()
        .ok_or_else(|| anyhow!("{}: empty", path.display()))?
        .split(',')
        .map(String::from)
        .collect();
    let rows = lines
        .map(|l| l.split(',').map(String::from).collect())
        .collect();
    Ok((header, rows))
}

pub fn run(a: Args) -> Result<(), Failure> {
    let (th, truth) = read_csv(&a.truth)?;
    let (dh, daemon) = read_csv(&a.daemon_log)?;
    let col = |h: &[String], name: &str| {
        h.iter()
            .position(|c| c == name)
            .ok_or_else(|| anyhow!("column {name} missing"))
    };
    let f = |r: &[String], i: usize| {
        r.get(i)
            .and_then(|v| v.parse::<f64>().ok())
            .unwrap_or(f64::NAN)
    };
    // Truth by 10 ms slot.
    let tt = col(&th, "t")?;
    let mut by_slot: HashMap<i64, usize> = HashMap::new();
    for (i, r) in truth.iter().enumerate() {
        by_slot.insert((f(r, tt) * 100.0).round() as i64, i);
    }
    let t_i = col(&dh, "t")?;
    let state_i = col(&dh, "state")?;
    let traj_i = col(&dh, "traj_t")?;
    let ref_i = col(&dh, "xe_ref")?;
    let ee_i = col(&th, "xe")?;
    let q_i = col(&th, "x")?;
    let f_i = col(&th, "F1")?;
    let tau_i = col(&th, "tau1")?;
    let pay_i = col(&th, "payload")?;
    let loss_i = col(&th, "actuator_factor")?;
    let zeta_i = col(&dh, "x_r")?;
    let mut rows = Vec::new();
    let mut series = Series::with_capacity(daemon.len(), 0.01);
    for r in &daemon {
        if r.get(state_i).map(String::as_str) != Some("TRACKING") {
            continue;
        }
        let traj_t = f(r, traj_i);
        // A plan's lead-in (the end-effector waiting at the start while the
        // body tilts ahead) is not the trajectory: scored from 0, as `sim`.
        if traj_t.is_nan() || traj_t < 0.0 {
            continue;
        }
        let Some(&k) = by_slot.get(&((f(r, t_i) * 100.0).round() as i64)) else {
            continue;
        };
        let tr = &truth[k];
        let er: [f64; 6] = std::array::from_fn(|j| f(r, ref_i + j));
        let ee: [f64; 6] = std::array::from_fn(|j| f(tr, ee_i + j));
        if er.iter().chain(&ee).any(|v| !v.is_finite()) {
            continue;
        }
        let pos_err =
            ((er[0] - ee[0]).powi(2) + (er[1] - ee[1]).powi(2) + (er[2] - ee[2]).powi(2)).sqrt();
        let ori_err = rotation_angle_between(
            &euler_zyx_to_matrix(er[3], er[4], er[5]),
            &euler_zyx_to_matrix(ee[3], ee[4], ee[5]),
        );
        let u: [f64; 6] = [
            f(tr, f_i),
            f(tr, f_i + 1),
            f(tr, f_i + 2),
            f(tr, f_i + 3),
            f(tr, tau_i),
            f(tr, tau_i + 1),
        ];
        let saturated = u[..4].iter().any(|&x| x >= 5.999);
        series.push(traj_t, pos_err, ori_err, &u, saturated);
        rows.push(LogRow {
            t: traj_t,
            ee_ref: er,
            ee,
            pos_err,
            ori_err,
            q: std::array::from_fn(|j| f(tr, q_i + j)),
            zeta_r: std::array::from_fn(|j| f(r, zeta_i + j)),
            sigma_r: [f(r, zeta_i + 6), f(r, zeta_i + 7)],
            u,
            dob: [0.0; 8],
            payload: f(tr, pay_i),
            loss: f(tr, loss_i),
        });
    }
    if series.len() < 100 {
        return Err(Failure::Run(anyhow!(
            "only {} tracking samples found: was a trajectory flown?",
            series.len()
        )));
    }
    let events = if a.no_events {
        vec![]
    } else {
        vec![
            Event::ActuatorLoss {
                at: 15.0,
                factor: 0.9,
            },
            Event::Pick {
                at: 20.0,
                mass: 0.2,
            },
            Event::Release { at: 40.0 },
        ]
    };
    let duration = series.t.last().copied().unwrap_or(0.0);
    let m = Metrics::compute(&series, &events, duration, 6.0, [0.7, 0.4], false);
    std::fs::create_dir_all(&a.out)
        .with_context(|| format!("{}: cannot create", a.out.display()))?;
    let at: Vec<f64> = events.iter().map(|e| e.at()).collect();
    plot::pose(&a.out.join("pose.png"), &rows, &at).map_err(Failure::Run)?;
    plot::effort(&a.out.join("effort.png"), &rows, 6.0, [0.7, 0.4]).map_err(Failure::Run)?;
    plot::trajectory(&a.out.join("trajectory.png"), &rows).map_err(Failure::Run)?;
    std::fs::write(
        a.out.join("metrics.json"),
        serde_json::to_string_pretty(&m).expect("serialises") + "\n",
    )
    .context("metrics.json")?;
    println!(
        "tracking scored on the SITL's ground truth ({} samples at 100 Hz)",
        series.len()
    );
    print!("{}", m.table());
    Ok(())
}
