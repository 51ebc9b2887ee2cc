//! How fast must the loop run for a tuning to be stable?
//!
//! A velocity-based DOb whose nominal inertia Mn exceeds the true M closes an
//! inner loop with a pole near g·Mn/M (docs/control.md); sampled at Δt it is
//! stable only while that pole stays well inside the Nyquist rate. Here each
//! loop of the paper's Table II is put, alone, into an otherwise stable
//! tuning and the scenario's start is flown noise-free at a series of rates;
//! bisection on a log scale finds the rate below which it goes unstable.

use super::closed_loop::{run, RunOptions};
use super::scenario::Scenario;
use aeromanip::config::ControlGains;
use serde::Serialize;

pub const LOOP_NAMES: [&str; 8] = ["x", "y", "z", "psi", "theta", "phi", "theta1", "theta2"];

/// `base` with loop `i` (q order) taken from `paper`.
pub fn with_loop_from(base: &ControlGains, paper: &ControlGains, i: usize) -> ControlGains {
    let mut g = base.clone();
    g.dob_bandwidth[i] = paper.dob_bandwidth[i];
    match i {
        4 | 5 => {
            let k = i - 4;
            g.mn_sigma[k] = paper.mn_sigma[k];
            g.kp_sigma[k] = paper.kp_sigma[k];
            g.kd_sigma[k] = paper.kd_sigma[k];
        }
        _ => {
            let k = [0, 1, 2, 3, 9, 9, 4, 5][i];
            g.mn_zeta[k] = paper.mn_zeta[k];
            g.kp_zeta[k] = paper.kp_zeta[k];
            g.kd_zeta[k] = paper.kd_zeta[k];
        }
    }
    g
}

/// The scenario without noise or events, for a clean stability test.
pub fn quiet(s: &Scenario) -> Scenario {
    let mut q = s.clone();
    q.file.noise.mean = 0.0;
    q.file.noise.std = 0.0;
    q.file.events.clear();
    q
}

/// Stable: flies `seconds` without saturating or leaving a few cm / degrees.
pub fn is_stable(s: &Scenario, gains: &ControlGains, rate: f64, seconds: f64) -> bool {
    let o = RunOptions {
        rate_hz: Some(rate),
        gains: Some(gains.clone()),
        duration: Some(seconds),
        divergence_limit: Some(0.5),
        ..Default::default()
    };
    match run(s, &o, |_| {}) {
        Ok(r) => {
            let m = &r.metrics;
            r.stopped.is_none()
                && m.saturated_s == 0.0
                && r.series.pos.iter().all(|&e| e < 0.05)
                && r.series.ori.iter().all(|&e| e < 5f64.to_radians())
        }
        Err(_) => false,
    }
}

#[derive(Debug, Clone, Serialize)]
pub struct Threshold {
    pub name: &'static str,
    /// Highest rate found unstable and lowest found stable, Hz (None: the
    /// search range's end was never crossed).
    pub unstable_at: Option<f64>,
    pub stable_at: Option<f64>,
    /// The continuous-time estimate g·Mn/M of the observer's pole, rad/s, with
    /// M the plant's inertia in this coordinate at the start.
    pub predicted_pole: f64,
}

/// Bisect (on log rate) between `lo` and `hi` Hz to a ratio of `tol`.
pub fn threshold(
    s: &Scenario,
    gains: &ControlGains,
    lo: f64,
    hi: f64,
    tol: f64,
    seconds: f64,
) -> (Option<f64>, Option<f64>) {
    if !is_stable(s, gains, hi, seconds) {
        return (Some(hi), None);
    }
    if is_stable(s, gains, lo, seconds) {
        return (None, Some(lo));
    }
    let (mut bad, mut good) = (lo, hi);
    while good / bad > 1.0 + tol {
        let mid = (bad * good).sqrt();
        if is_stable(s, gains, mid, seconds) {
            good = mid;
        } else {
            bad = mid;
        }
    }
    (Some(bad), Some(good))
}
