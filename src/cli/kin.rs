//! `fk` and `ik`: one pose at a time, JSON lines in and out.

use super::EXIT_BAD_INPUT;
use aeromanip::config::Config;
use aeromanip::kinematics::{fk as forward, solve_ik, IkHint, JointLimits, Q8};
use aeromanip::rotation::{euler_zyx_to_matrix, matrix_to_euler_zyx};
use anyhow::{bail, Context};
use nalgebra::{Matrix3, Vector3};
use serde::{Deserialize, Serialize};
use serde_json::json;
use std::io::{BufRead, Write};
use std::process::ExitCode;

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct FkIn {
    q: [f64; 8],
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct IkIn {
    p_e: [f64; 3],
    #[serde(rename = "R_e")]
    r_e: Option<[[f64; 3]; 3]>,
    euler_e_zyx: Option<[f64; 3]>,
    sigma: [f64; 2],
    theta1_near: Option<f64>,
}

#[derive(Serialize)]
struct FkOut {
    p_e: [f64; 3],
    #[serde(rename = "R_e")]
    r_e: [[f64; 3]; 3],
    euler_e_zyx: [f64; 3],
}

/// How far from the world origin a pose may be, m: further, f64 has no
/// millimetres left to solve in (and no vehicle flies there).
const MAX_POSITION: f64 = 1e4;

/// Each number of an IK request finite and in its range, else which is not.
fn check_ik_input(i: &IkIn) -> Result<(), String> {
    use std::f64::consts::{FRAC_PI_2, TAU};
    let mut fields: Vec<(String, f64, f64, &str)> = Vec::new();
    fields.extend((0..3).map(|k| (format!("p_e[{k}]"), i.p_e[k], MAX_POSITION, "1e4 m")));
    if let Some(e) = i.euler_e_zyx {
        fields.extend((0..3).map(|k| (format!("euler_e_zyx[{k}]"), e[k], TAU, "2π rad")));
    }
    // σ is (θ, φ): ZYX Euler angles are singular at ±90°.
    fields.extend((0..2).map(|k| (format!("sigma[{k}]"), i.sigma[k], FRAC_PI_2, "π/2 rad")));
    if let Some(t) = i.theta1_near {
        fields.push(("theta1_near".into(), t, TAU, "2π rad"));
    }
    for (name, v, limit, text) in fields {
        if !(v.is_finite() && v.abs() < limit) {
            let v = if v.is_finite() && v.abs() >= 1e6 {
                format!("{v:e}")
            } else {
                format!("{v}")
            };
            return Err(format!("{name} = {v}: must be finite and within ±{text}"));
        }
    }
    Ok(())
}

fn rows(m: &Matrix3<f64>) -> [[f64; 3]; 3] {
    std::array::from_fn(|i| std::array::from_fn(|j| m[(i, j)]))
}

fn fk_json(cfg: &Config, q: [f64; 8]) -> anyhow::Result<String> {
    if let Some(i) = q.iter().position(|v| !v.is_finite()) {
        bail!("q[{i}] = {} is not a finite number", q[i]);
    }
    let pose = forward(&cfg.arm_geometry(), &Q8::from(q));
    let out = FkOut {
        p_e: pose.p.into(),
        r_e: rows(&pose.r),
        euler_e_zyx: matrix_to_euler_zyx(&pose.r),
    };
    Ok(serde_json::to_string(&out)?)
}

/// Apply `answer` to every stdin line; bad lines get {"error": …} and the
/// stream goes on. Exit 2 at the end if any line was bad input.
fn stream(
    mut answer: impl FnMut(&str) -> Result<String, (bool, String)>,
) -> anyhow::Result<ExitCode> {
    // Our own buffer, so that we can see when the next read would wait:
    // the answers are flushed then (a pipe's writer sees them at once) and
    // at the end, not after every line.
    let mut input = std::io::BufReader::with_capacity(1 << 16, std::io::stdin());
    let stdout = std::io::stdout();
    let mut out = std::io::BufWriter::with_capacity(1 << 16, stdout.lock());
    let mut bad = 0usize;
    let mut line = String::new();
    for n in 0usize.. {
        line.clear();
        if input.read_line(&mut line).context("reading stdin")? == 0 {
            break;
        }
        let text = line.trim_end_matches(['\n', '\r']);
        if !text.trim().is_empty() {
            match answer(text) {
                Ok(s) => writeln!(out, "{s}")?,
                Err((bad_input, msg)) => {
                    bad += usize::from(bad_input);
                    writeln!(
                        out,
                        "{}",
                        json!({ "error": format!("line {}: {msg}", n + 1) })
                    )?;
                }
            }
        }
        if input.buffer().is_empty() {
            out.flush()?;
        }
    }
    out.flush()?;
    if bad > 0 {
        eprintln!("aeromanip: {bad} input line(s) were malformed");
        return Ok(ExitCode::from(EXIT_BAD_INPUT));
    }
    Ok(ExitCode::SUCCESS)
}

pub fn fk(cfg: &Config, q: Option<&str>) -> anyhow::Result<ExitCode> {
    if let Some(q) = q {
        let vals: Vec<f64> = q
            .split(',')
            .map(|s| {
                s.trim()
                    .parse::<f64>()
                    .with_context(|| format!("--q: `{s}` is not a number"))
            })
            .collect::<anyhow::Result<_>>()?;
        let q: [f64; 8] = vals.try_into().map_err(|v: Vec<f64>| {
            anyhow::anyhow!("--q needs 8 comma-separated values, got {}", v.len())
        })?;
        println!("{}", fk_json(cfg, q)?);
        return Ok(ExitCode::SUCCESS);
    }
    stream(|line| {
        let input: FkIn = serde_json::from_str(line).map_err(|e| (true, e.to_string()))?;
        fk_json(cfg, input.q).map_err(|e| (true, e.to_string()))
    })
}

/// Refuse a matrix that is not a rotation (RᵀR = I, det R = +1, to 1e-6).
fn check_rotation(r: &Matrix3<f64>) -> Result<(), String> {
    let err = (r.transpose() * r - Matrix3::identity()).abs().max();
    if !err.is_finite() || err > 1e-6 {
        return Err(format!(
            "R_e is not orthonormal (max |RᵀR − I| = {err:.3e}, limit 1e-6)"
        ));
    }
    if r.determinant() < 0.0 {
        return Err("R_e is a reflection (det = −1), not a rotation".into());
    }
    Ok(())
}

pub fn ik(cfg: &Config) -> anyhow::Result<ExitCode> {
    let g = cfg.arm_geometry();
    let limits = JointLimits {
        theta1: cfg.limits.theta1,
        theta2: cfg.limits.theta2,
    };
    stream(|line| {
        let input: IkIn = serde_json::from_str(line).map_err(|e| (true, e.to_string()))?;
        check_ik_input(&input).map_err(|e| (true, e))?;
        let r = match (input.r_e, input.euler_e_zyx) {
            (Some(m), None) => {
                let r = Matrix3::from_fn(|i, j| m[i][j]);
                check_rotation(&r).map_err(|e| (true, e))?;
                r
            }
            (None, Some(e)) => euler_zyx_to_matrix(e[0], e[1], e[2]),
            _ => return Err((true, "give exactly one of R_e or euler_e_zyx".into())),
        };
        let hint = IkHint::start(input.theta1_near.unwrap_or(cfg.ik.initial_theta1));
        let p = Vector3::from(input.p_e);
        match solve_ik(
            &g,
            &p,
            &r,
            input.sigma,
            &hint,
            Some(&limits),
            cfg.ik.singular_tol,
        ) {
            Ok(sol) => {
                let z = sol.zeta;
                let q = [
                    z[0],
                    z[1],
                    z[2],
                    z[3],
                    input.sigma[0],
                    input.sigma[1],
                    z[4],
                    z[5],
                ];
                Ok(json!({ "q": q, "case": sol.case as u8 }).to_string())
            }
            // A well-formed request without a solution is an answer, not bad input.
            Err(e) => Err((false, e.to_string())),
        }
    })
}
