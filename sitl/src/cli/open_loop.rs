//! `aeromanip-sitl open-loop`: the plant under tabulated inputs.
//!
//! Input rows `t,F1,F2,F3,F4,tau1,tau2` (a header line is allowed), held
//! from their time until the next row's; output rows `t`, q (8), q̇ (8).

use super::Failure;
use aeromanip::config::Config;
use aeromanip::kinematics::Q8;
use aeromanip_sitl::plant::{Plant, PlantParams};
use anyhow::{anyhow, bail, Context};
use std::io::Write;
use std::path::PathBuf;

#[derive(clap::Args)]
pub struct Args {
    #[arg(long)]
    inputs: PathBuf,
    #[arg(long)]
    out: PathBuf,
    /// Output (and integration) step, s.
    #[arg(long, default_value_t = 1e-3)]
    dt: f64,
    /// Initial q: x,y,z,psi,theta,phi,th1,th2 (at rest).
    #[arg(long, value_delimiter = ',', allow_negative_numbers = true)]
    q0: Option<Vec<f64>>,
    /// Vehicle configuration (default: the embedded config/pelican.toml).
    #[arg(long)]
    config: Option<PathBuf>,
    /// RK4 steps per output step.
    #[arg(long, default_value_t = 1)]
    substeps: usize,
}

/// Parse the input table; every refusal names the file, line and field.
pub fn parse_inputs(text: &str, file: &str) -> anyhow::Result<Vec<(f64, [f64; 6])>> {
    const FIELDS: [&str; 7] = ["t", "F1", "F2", "F3", "F4", "tau1", "tau2"];
    let mut rows: Vec<(f64, [f64; 6])> = Vec::new();
    for (i, line) in text.lines().enumerate() {
        let n = i + 1;
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let cells: Vec<&str> = line.split(',').map(str::trim).collect();
        if rows.is_empty() && cells.first() == Some(&"t") {
            continue; // header
        }
        if cells.len() != 7 {
            bail!(
                "{file}:{n}: expected 7 fields (t,F1,F2,F3,F4,tau1,tau2), found {}",
                cells.len()
            );
        }
        let mut v = [0.0; 7];
        for (k, c) in cells.iter().enumerate() {
            v[k] = c
                .parse::<f64>()
                .ok()
                .filter(|x| x.is_finite())
                .ok_or_else(|| {
                    anyhow!("{file}:{n}: {} = {c:?} is not a finite number", FIELDS[k])
                })?;
        }
        if let Some((prev, _)) = rows.last() {
            if v[0] <= *prev {
                bail!(
                    "{file}:{n}: t = {} does not increase (previous row t = {prev})",
                    v[0]
                );
            }
        } else if v[0] != 0.0 {
            bail!("{file}:{n}: the first row must be at t = 0, found {}", v[0]);
        }
        rows.push((v[0], [v[1], v[2], v[3], v[4], v[5], v[6]]));
    }
    if rows.is_empty() {
        bail!("{file}: no input rows");
    }
    Ok(rows)
}

pub fn run(a: Args) -> Result<(), Failure> {
    if !(a.dt > 0.0 && a.dt <= 0.1) {
        return Err(Failure::Input(anyhow!(
            "--dt {}: must lie in (0, 0.1] s",
            a.dt
        )));
    }
    if a.substeps == 0 || a.substeps > 1000 {
        return Err(Failure::Input(anyhow!(
            "--substeps {}: must lie in [1, 1000]",
            a.substeps
        )));
    }
    let cfg = match &a.config {
        Some(p) => aeromanip_sitl::files::config(p).map_err(Failure::Input)?,
        None => Config::embedded(),
    };
    let file = a.inputs.display().to_string();
    let text =
        std::fs::read_to_string(&a.inputs).with_context(|| format!("{file}: cannot read"))?;
    let rows = parse_inputs(&text, &file)?;
    let q0 = match &a.q0 {
        Some(v) => {
            if v.len() != 8 {
                return Err(Failure::Input(anyhow!(
                    "--q0: expected 8 values x,y,z,psi,theta,phi,th1,th2, got {}",
                    v.len()
                )));
            }
            if let Some(k) = v.iter().position(|x| !x.is_finite()) {
                return Err(Failure::Input(anyhow!("--q0: element {k} is not finite")));
            }
            Q8::from_column_slice(v)
        }
        None => Q8::zeros(),
    };
    let mut params = PlantParams::from_config(&cfg);
    params.substeps = a.substeps;
    let mut plant = Plant::new(params, &q0, &Q8::zeros());
    let end = rows.last().unwrap().0;
    let n = (end / a.dt).round() as usize;
    let out = std::fs::File::create(&a.out)
        .with_context(|| format!("{}: cannot create", a.out.display()))?;
    let mut w = std::io::BufWriter::new(out);
    let write =
        |w: &mut std::io::BufWriter<std::fs::File>, t: f64, p: &Plant| -> std::io::Result<()> {
            write!(w, "{t:.9}")?;
            for v in p.q().iter().chain(p.qd().iter()) {
                write!(w, ",{v:.12e}")?;
            }
            writeln!(w)
        };
    let ctx = || format!("{}: write failed", a.out.display());
    writeln!(
        w,
        "t,x,y,z,psi,theta,phi,th1,th2,xd,yd,zd,psid,thetad,phid,th1d,th2d"
    )
    .with_context(ctx)?;
    write(&mut w, 0.0, &plant).with_context(ctx)?;
    let mut row = 0;
    for k in 0..n {
        let t = k as f64 * a.dt;
        while row + 1 < rows.len() && rows[row + 1].0 <= t + 1e-12 {
            row += 1;
        }
        plant.step(a.dt, &rows[row].1);
        write(&mut w, (k + 1) as f64 * a.dt, &plant).with_context(ctx)?;
    }
    w.flush().with_context(ctx)?;
    eprintln!(
        "open-loop: {n} steps of {} s to t = {end} s written to {}",
        a.dt,
        a.out.display()
    );
    Ok(())
}
