//! The run's pictures: pose against reference (the paper's Fig. 8), actuator
//! effort against limits (Fig. 9b) and the 3-D path (Fig. 9a), as PNG.
//!
//! The font is compiled in (DejaVu Sans Mono, assets/DejaVu-LICENSE), so the
//! plots need nothing from the machine.

use crate::sim::closed_loop::LogRow;
use anyhow::{anyhow, Result};
use plotters::prelude::*;
use std::path::Path;
use std::sync::Once;

static FONT: &[u8] = include_bytes!("../assets/DejaVuSansMono.ttf");
static REGISTER: Once = Once::new();

fn font() {
    REGISTER.call_once(|| {
        plotters::style::register_font("sans-serif", FontStyle::Normal, FONT)
            .map_err(|_| ())
            .expect("the bundled font parses");
    });
}

fn err(e: impl std::fmt::Display) -> anyhow::Error {
    anyhow!("plot: {e}")
}

fn range(vals: impl Iterator<Item = f64>) -> (f64, f64) {
    let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
    for v in vals.filter(|v| v.is_finite()) {
        lo = lo.min(v);
        hi = hi.max(v);
    }
    if !lo.is_finite() {
        return (-1.0, 1.0);
    }
    let pad = ((hi - lo) * 0.08).max(1e-3);
    (lo - pad, hi + pad)
}

const REF: RGBColor = RGBColor(40, 40, 40);
const ACT: RGBColor = RGBColor(30, 100, 220);
const EVENT: RGBColor = RGBColor(200, 200, 200);

/// Six panels: xe, ye, ze (m), φe, θe, ψe (deg), each against its reference.
pub fn pose(path: &Path, rows: &[LogRow], events: &[f64]) -> Result<()> {
    font();
    let root = BitMapBackend::new(path, (1500, 1000)).into_drawing_area();
    root.fill(&WHITE).map_err(err)?;
    let t_end = rows.last().map(|r| r.t).unwrap_or(1.0).max(1e-3);
    // Log columns [x, y, z, ψ, θ, φ]; the paper's order is x, y, z, φ, θ, ψ.
    let panels = [
        (0, "x_e (m)", 1.0),
        (1, "y_e (m)", 1.0),
        (2, "z_e (m)", 1.0),
        (5, "φ_e (deg)", 57.29577951308232),
        (4, "θ_e (deg)", 57.29577951308232),
        (3, "ψ_e (deg)", 57.29577951308232),
    ];
    for (area, (k, name, scale)) in root.split_evenly((3, 2)).iter().zip(panels) {
        let (lo, hi) = range(
            rows.iter()
                .flat_map(|r| [r.ee[k] * scale, r.ee_ref[k] * scale]),
        );
        let mut c = ChartBuilder::on(area)
            .margin(10)
            .x_label_area_size(35)
            .y_label_area_size(70)
            .caption(name, ("sans-serif", 20))
            .build_cartesian_2d(0.0..t_end, lo..hi)
            .map_err(err)?;
        c.configure_mesh()
            .x_desc("t (s)")
            .light_line_style(WHITE.mix(0.0))
            .draw()
            .map_err(err)?;
        for &e in events {
            c.draw_series(LineSeries::new([(e, lo), (e, hi)], EVENT.stroke_width(1)))
                .map_err(err)?;
        }
        c.draw_series(LineSeries::new(
            rows.iter().map(|r| (r.t, r.ee_ref[k] * scale)),
            REF.stroke_width(2),
        ))
        .map_err(err)?
        .label("reference")
        .legend(|(x, y)| PathElement::new([(x, y), (x + 20, y)], REF.stroke_width(2)));
        c.draw_series(LineSeries::new(
            rows.iter().map(|r| (r.t, r.ee[k] * scale)),
            ACT.stroke_width(1),
        ))
        .map_err(err)?
        .label("actual")
        .legend(|(x, y)| PathElement::new([(x, y), (x + 20, y)], ACT.stroke_width(2)));
        c.configure_series_labels()
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .draw()
            .map_err(err)?;
    }
    root.present().map_err(err)?;
    Ok(())
}

/// Rotor forces against their limit, joint torques against theirs.
pub fn effort(path: &Path, rows: &[LogRow], rotor_limit: f64, joint_limit: [f64; 2]) -> Result<()> {
    font();
    let root = BitMapBackend::new(path, (1400, 900)).into_drawing_area();
    root.fill(&WHITE).map_err(err)?;
    let t_end = rows.last().map(|r| r.t).unwrap_or(1.0).max(1e-3);
    let (top, bottom) = root.split_vertically(450);
    let colours = [
        RGBColor(220, 50, 50),
        RGBColor(30, 140, 60),
        RGBColor(30, 100, 220),
        RGBColor(200, 140, 0),
    ];
    let mut c = ChartBuilder::on(&top)
        .margin(10)
        .x_label_area_size(35)
        .y_label_area_size(60)
        .caption("rotor forces (N)", ("sans-serif", 20))
        .build_cartesian_2d(0.0..t_end, 0.0..rotor_limit * 1.1)
        .map_err(err)?;
    c.configure_mesh().x_desc("t (s)").draw().map_err(err)?;
    for (j, &col) in colours.iter().enumerate() {
        c.draw_series(LineSeries::new(
            rows.iter().map(|r| (r.t, r.u[j])),
            col.stroke_width(1),
        ))
        .map_err(err)?
        .label(format!("F{}", j + 1))
        .legend(move |(x, y)| PathElement::new([(x, y), (x + 20, y)], col.stroke_width(2)));
    }
    c.draw_series(LineSeries::new(
        [(0.0, rotor_limit), (t_end, rotor_limit)],
        BLACK.stroke_width(2),
    ))
    .map_err(err)?
    .label("limit")
    .legend(|(x, y)| PathElement::new([(x, y), (x + 20, y)], BLACK.stroke_width(2)));
    c.configure_series_labels()
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .draw()
        .map_err(err)?;

    let lim = joint_limit[0].max(joint_limit[1]) * 1.15;
    let mut c = ChartBuilder::on(&bottom)
        .margin(10)
        .x_label_area_size(35)
        .y_label_area_size(60)
        .caption("joint torques (N·m)", ("sans-serif", 20))
        .build_cartesian_2d(0.0..t_end, -lim..lim)
        .map_err(err)?;
    c.configure_mesh().x_desc("t (s)").draw().map_err(err)?;
    for k in 0..2 {
        let col = colours[k * 2];
        c.draw_series(LineSeries::new(
            rows.iter().map(|r| (r.t, r.u[4 + k])),
            col.stroke_width(1),
        ))
        .map_err(err)?
        .label(format!("τ{} (limit ±{})", k + 1, joint_limit[k]))
        .legend(move |(x, y)| PathElement::new([(x, y), (x + 20, y)], col.stroke_width(2)));
        for s in [-1.0, 1.0] {
            let l = s * joint_limit[k];
            c.draw_series(DashedLineSeries::new(
                [(0.0, l), (t_end, l)],
                8,
                6,
                col.stroke_width(2),
            ))
            .map_err(err)?;
        }
    }
    c.configure_series_labels()
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .draw()
        .map_err(err)?;
    root.present().map_err(err)?;
    Ok(())
}

/// The end-effector's path in 3-D, actual against reference.
pub fn trajectory(path: &Path, rows: &[LogRow]) -> Result<()> {
    font();
    let root = BitMapBackend::new(path, (1000, 900)).into_drawing_area();
    root.fill(&WHITE).map_err(err)?;
    let rx = range(rows.iter().flat_map(|r| [r.ee[0], r.ee_ref[0]]));
    let ry = range(rows.iter().flat_map(|r| [r.ee[1], r.ee_ref[1]]));
    let rz = range(rows.iter().flat_map(|r| [r.ee[2], r.ee_ref[2]]));
    let mut c = ChartBuilder::on(&root)
        .margin(20)
        .caption("end-effector path (world NWU, m)", ("sans-serif", 22))
        .build_cartesian_3d(rx.0..rx.1, rz.0..rz.1, ry.0..ry.1)
        .map_err(err)?;
    c.with_projection(|mut p| {
        p.yaw = 0.6;
        p.pitch = 0.35;
        p.scale = 0.85;
        p.into_matrix()
    });
    c.configure_axes().draw().map_err(err)?;
    c.draw_series(LineSeries::new(
        rows.iter().map(|r| (r.ee_ref[0], r.ee_ref[2], r.ee_ref[1])),
        REF.stroke_width(2),
    ))
    .map_err(err)?
    .label("reference")
    .legend(|(x, y)| PathElement::new([(x, y), (x + 20, y)], REF.stroke_width(2)));
    c.draw_series(LineSeries::new(
        rows.iter().map(|r| (r.ee[0], r.ee[2], r.ee[1])),
        ACT.stroke_width(1),
    ))
    .map_err(err)?
    .label("actual")
    .legend(|(x, y)| PathElement::new([(x, y), (x + 20, y)], ACT.stroke_width(2)));
    c.configure_series_labels()
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .draw()
        .map_err(err)?;
    root.present().map_err(err)?;
    Ok(())
}

/// One sample of a method's plan: time, σb = [θ, φ] and |res (23)|, |res (24)|.
#[derive(Debug, Clone, Copy)]
pub struct MethodSample {
    pub t: f64,
    pub sigma: [f64; 2],
    pub residual: [f64; 2],
}

/// The quasi-static tracker against the exact planner: θ and φ, and the
/// residuals of (23) and (24) on a log scale.
pub fn methods(path: &Path, tracker: &[MethodSample], planner: &[MethodSample]) -> Result<()> {
    font();
    let root = BitMapBackend::new(path, (1500, 1000)).into_drawing_area();
    root.fill(&WHITE).map_err(err)?;
    let all = || tracker.iter().chain(planner);
    let (t0, t1) = range(all().map(|s| s.t));
    let areas = root.split_evenly((2, 2));
    for (c, name) in [(0, "θ (deg)"), (1, "φ (deg)")] {
        let (lo, hi) = range(all().map(|s| s.sigma[c].to_degrees()));
        let mut ch = ChartBuilder::on(&areas[c])
            .margin(10)
            .x_label_area_size(35)
            .y_label_area_size(70)
            .caption(name, ("sans-serif", 20))
            .build_cartesian_2d(t0..t1, lo..hi)
            .map_err(err)?;
        ch.configure_mesh().x_desc("t (s)").draw().map_err(err)?;
        for (series, colour, label) in [
            (tracker, REF, "quasi-static tracker"),
            (planner, ACT, "exact planner"),
        ] {
            ch.draw_series(LineSeries::new(
                series.iter().map(|s| (s.t, s.sigma[c].to_degrees())),
                colour.stroke_width(2),
            ))
            .map_err(err)?
            .label(label)
            .legend(move |(x, y)| PathElement::new([(x, y), (x + 20, y)], colour.stroke_width(2)));
        }
        ch.configure_series_labels()
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .draw()
            .map_err(err)?;
    }
    for (c, name) in [(0, "|residual (23)|"), (1, "|residual (24)|")] {
        let floor = 1e-14;
        let mut ch = ChartBuilder::on(&areas[2 + c])
            .margin(10)
            .x_label_area_size(35)
            .y_label_area_size(70)
            .caption(name, ("sans-serif", 20))
            .build_cartesian_2d(t0..t1, (floor..1.0).log_scale())
            .map_err(err)?;
        ch.configure_mesh()
            .x_desc("t (s)")
            .y_label_formatter(&|v| format!("{v:.0e}"))
            .draw()
            .map_err(err)?;
        for (series, colour) in [(tracker, REF), (planner, ACT)] {
            ch.draw_series(LineSeries::new(
                series
                    .iter()
                    .map(|s| (s.t, s.residual[c].abs().clamp(floor, 1.0))),
                colour.stroke_width(1),
            ))
            .map_err(err)?;
        }
    }
    root.present().map_err(err)?;
    Ok(())
}
