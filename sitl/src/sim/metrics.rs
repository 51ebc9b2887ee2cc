//! Scoring a run: end-effector error per phase, recovery after each event,
//! actuator peaks and time spent saturated.

use super::scenario::Event;
use serde::{Deserialize, Deserializer, Serialize};

/// The start transient the paper reports (about 4 s) is excluded up to here.
pub const TRANSIENT_END: f64 = 5.0;
/// Width of the centred moving RMS used for recovery times, s.
pub const RECOVERY_WINDOW: f64 = 0.1;
/// How long after an event a recovery is looked for, s: later excursions
/// belong to the trajectory, not the event.
pub const RECOVERY_HORIZON: f64 = 5.0;

/// Every tick's errors and actuator peaks.
#[derive(Debug, Clone, Default)]
pub struct Series {
    pub dt: f64,
    pub t: Vec<f64>,
    /// End-effector position error, m.
    pub pos: Vec<f64>,
    /// End-effector orientation error, rad.
    pub ori: Vec<f64>,
    pub max_rotor: f64,
    pub max_joint: [f64; 2],
    pub saturated_ticks: usize,
}

impl Series {
    pub fn with_capacity(n: usize, dt: f64) -> Self {
        Series {
            dt,
            t: Vec::with_capacity(n),
            pos: Vec::with_capacity(n),
            ori: Vec::with_capacity(n),
            ..Default::default()
        }
    }

    pub fn push(&mut self, t: f64, pos: f64, ori: f64, u: &[f64; 6], saturated: bool) {
        self.t.push(t);
        self.pos.push(pos);
        self.ori.push(ori);
        for f in &u[..4] {
            self.max_rotor = self.max_rotor.max(*f);
        }
        self.max_joint[0] = self.max_joint[0].max(u[4].abs());
        self.max_joint[1] = self.max_joint[1].max(u[5].abs());
        self.saturated_ticks += saturated as usize;
    }

    pub fn len(&self) -> usize {
        self.t.len()
    }

    pub fn is_empty(&self) -> bool {
        self.t.is_empty()
    }

    fn range(&self, from: f64, to: f64) -> std::ops::Range<usize> {
        let a = self.t.partition_point(|&t| t < from - 1e-9);
        let b = self.t.partition_point(|&t| t < to - 1e-9);
        a..b.max(a)
    }
}

/// serde_json writes a NaN or an infinity (a run that diverged) as null;
/// reading it back gives NaN, so that a sweep file round-trips.
pub fn f64_or_null<'de, D: Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
    Ok(Option::<f64>::deserialize(d)?.unwrap_or(f64::NAN))
}

/// [`f64_or_null`] for a pair.
pub fn f64_pair_or_null<'de, D: Deserializer<'de>>(d: D) -> Result<[f64; 2], D::Error> {
    let v = <[Option<f64>; 2]>::deserialize(d)?;
    Ok(v.map(|x| x.unwrap_or(f64::NAN)))
}

#[derive(Debug, Clone, Copy, Serialize, Deserialize, Default, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct ErrorStats {
    /// Ticks in the window (0: the run ended before it).
    pub samples: usize,
    #[serde(deserialize_with = "f64_or_null")]
    pub pos_rms_m: f64,
    #[serde(deserialize_with = "f64_or_null")]
    pub pos_peak_m: f64,
    #[serde(deserialize_with = "f64_or_null")]
    pub ori_rms_deg: f64,
    #[serde(deserialize_with = "f64_or_null")]
    pub ori_peak_deg: f64,
}

fn stats(s: &Series, from: f64, to: f64) -> ErrorStats {
    let r = s.range(from, to);
    let n = r.len().max(1) as f64;
    let rms = |v: &[f64]| (v.iter().map(|x| x * x).sum::<f64>() / n).sqrt();
    let peak = |v: &[f64]| v.iter().cloned().fold(0.0, f64::max);
    let (p, o) = (&s.pos[r.clone()], &s.ori[r]);
    ErrorStats {
        samples: p.len(),
        pos_rms_m: rms(p),
        pos_peak_m: peak(p),
        ori_rms_deg: rms(o).to_degrees(),
        ori_peak_deg: peak(o).to_degrees(),
    }
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Phase {
    pub from: f64,
    pub to: f64,
    pub errors: ErrorStats,
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Recovery {
    pub event: String,
    pub at: f64,
    /// Seconds until the moving RMS stays within twice the steady RMS up to
    /// the next event or 5 s (None: it did not).
    pub pos_s: Option<f64>,
    pub ori_s: Option<f64>,
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Metrics {
    pub phases: Vec<Phase>,
    /// Everything after the start transient.
    pub tracking: ErrorStats,
    /// From the end of the transient to the first event: the reference for
    /// recovery.
    pub steady: ErrorStats,
    pub recovery: Vec<Recovery>,
    #[serde(deserialize_with = "f64_or_null")]
    pub max_rotor_force_n: f64,
    #[serde(deserialize_with = "f64_pair_or_null")]
    pub max_joint_torque_nm: [f64; 2],
    pub rotor_limit_n: f64,
    pub joint_limit_nm: [f64; 2],
    pub saturated_s: f64,
    pub completed: bool,
}

/// Centred moving RMS of `v` over `w` samples, by prefix sums.
fn moving_rms(v: &[f64], w: usize) -> Vec<f64> {
    let mut pre = Vec::with_capacity(v.len() + 1);
    pre.push(0.0);
    for x in v {
        pre.push(pre.last().unwrap() + x * x);
    }
    let h = w / 2;
    (0..v.len())
        .map(|i| {
            let a = i.saturating_sub(h);
            let b = (i + h + 1).min(v.len());
            ((pre[b] - pre[a]) / (b - a) as f64).sqrt()
        })
        .collect()
}

/// Time from `at` until `m` stays at or below `limit` up to index `end`.
fn recovery_time(s: &Series, m: &[f64], at: f64, end: usize, limit: f64) -> Option<f64> {
    let start = s.range(at, at).start;
    if start >= end {
        return None;
    }
    match (start..end).rev().find(|&i| m[i] > limit) {
        None => Some(0.0),
        Some(i) if i + 1 >= end => None,
        Some(i) => Some(s.t[i + 1] - at),
    }
}

impl Metrics {
    pub fn compute(
        s: &Series,
        events: &[Event],
        duration: f64,
        rotor_limit: f64,
        joint_limit: [f64; 2],
        stopped: bool,
    ) -> Metrics {
        let mut cuts = vec![0.0, TRANSIENT_END.min(duration)];
        cuts.extend(
            events
                .iter()
                .map(|e| e.at())
                .filter(|&t| t > TRANSIENT_END && t < duration),
        );
        cuts.push(duration);
        cuts.dedup_by(|a, b| (*a - *b).abs() < 1e-9);
        let phases = cuts
            .windows(2)
            .map(|w| Phase {
                from: w[0],
                to: w[1],
                errors: stats(s, w[0], w[1] + if w[1] >= duration { 1.0 } else { 0.0 }),
            })
            .collect();
        let first_event = events.iter().map(|e| e.at()).fold(duration, f64::min);
        let steady = stats(s, TRANSIENT_END, first_event.max(TRANSIENT_END + s.dt));
        let w = ((RECOVERY_WINDOW / s.dt).round() as usize).max(1);
        let pos_m = moving_rms(&s.pos, w);
        let ori_m = moving_rms(&s.ori, w);
        let recovery = events
            .iter()
            .enumerate()
            .map(|(i, e)| {
                let next = events
                    .get(i + 1)
                    .map(|n| n.at())
                    .unwrap_or(f64::INFINITY)
                    .min(e.at() + RECOVERY_HORIZON);
                // The centred window must not see the next event.
                let end = s.range(0.0, next - 0.5 * RECOVERY_WINDOW).end;
                Recovery {
                    event: e.label(),
                    at: e.at(),
                    pos_s: recovery_time(s, &pos_m, e.at(), end, 2.0 * steady.pos_rms_m),
                    ori_s: recovery_time(
                        s,
                        &ori_m,
                        e.at(),
                        end,
                        2.0 * steady.ori_rms_deg.to_radians(),
                    ),
                }
            })
            .collect();
        Metrics {
            phases,
            tracking: stats(s, TRANSIENT_END, duration + 1.0),
            steady,
            recovery,
            max_rotor_force_n: s.max_rotor,
            max_joint_torque_nm: s.max_joint,
            rotor_limit_n: rotor_limit,
            joint_limit_nm: joint_limit,
            saturated_s: s.saturated_ticks as f64 * s.dt,
            completed: !stopped,
        }
    }

    /// The table printed after a run.
    pub fn table(&self) -> String {
        let mut o = String::new();
        o.push_str("phase (s)      pos RMS (m)  pos peak (m)  ori RMS (deg)  ori peak (deg)\n");
        for p in &self.phases {
            let e = &p.errors;
            if e.samples == 0 {
                o.push_str(&format!("{:>5.1}–{:<5.1}   (not reached)\n", p.from, p.to));
                continue;
            }
            o.push_str(&format!(
                "{:>5.1}–{:<5.1}   {:>11.4}  {:>12.4}  {:>13.3}  {:>14.3}\n",
                p.from, p.to, e.pos_rms_m, e.pos_peak_m, e.ori_rms_deg, e.ori_peak_deg
            ));
        }
        let e = &self.tracking;
        o.push_str(&format!(
            "after {TRANSIENT_END:.0} s      {:>11.4}  {:>12.4}  {:>13.3}  {:>14.3}\n",
            e.pos_rms_m, e.pos_peak_m, e.ori_rms_deg, e.ori_peak_deg
        ));
        o.push_str("\nrecovery (moving RMS back within 2× the steady RMS)\n");
        let f = |v: Option<f64>| {
            v.map(|s| format!("{s:.3} s"))
                .unwrap_or_else(|| "not recovered".into())
        };
        for r in &self.recovery {
            o.push_str(&format!(
                "  {:>5.1} s  {:<22} position {:<14} orientation {}\n",
                r.at,
                r.event,
                f(r.pos_s),
                f(r.ori_s)
            ));
        }
        o.push_str(&format!(
            "\nlargest rotor force {:.3} N (limit {:.1}); joint torques {:.3} / {:.3} N·m (limits {:.1} / {:.1}); saturated {:.3} s\n",
            self.max_rotor_force_n,
            self.rotor_limit_n,
            self.max_joint_torque_nm[0],
            self.max_joint_torque_nm[1],
            self.joint_limit_nm[0],
            self.joint_limit_nm[1],
            self.saturated_s
        ));
        if !self.completed {
            o.push_str("the run stopped early (see above)\n");
        }
        o
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn phases_rms_and_recovery_of_a_synthetic_run() {
        let dt = 1e-3;
        let mut s = Series::with_capacity(30_001, dt);
        for k in 0..=30_000 {
            let t = k as f64 * dt;
            // 1 cm steady, a 10 cm step at 20 s decaying with τ = 0.2 s.
            let mut e = 0.01;
            if t >= 20.0 {
                e += 0.1 * (-(t - 20.0) / 0.2).exp();
            }
            s.push(t, e, 0.0, &[1.0, 2.0, 7.0, 3.0, -0.5, 0.1], t > 29.0);
        }
        let events = [Event::Pick {
            at: 20.0,
            mass: 0.2,
        }];
        let m = Metrics::compute(&s, &events, 30.0, 6.0, [0.7, 0.4], false);
        assert_eq!(m.phases.len(), 3);
        assert!((m.steady.pos_rms_m - 0.01).abs() < 1e-12);
        // Back under 2 cm when 0.1·e^(−t/0.2) < 0.01: t = 0.2·ln 10 ≈ 0.46 s
        // (the centred window adds a little).
        let r = m.recovery[0].pos_s.unwrap();
        assert!((r - 0.46).abs() < 0.06, "{r}");
        assert_eq!(m.max_rotor_force_n, 7.0);
        assert_eq!(m.max_joint_torque_nm, [0.5, 0.1]);
        assert!((m.saturated_s - 1.0).abs() < 2e-3);
        // A run that never settles is reported as not recovered.
        let mut s2 = s.clone();
        for (i, t) in s.t.iter().enumerate() {
            if *t >= 20.0 {
                s2.pos[i] = 0.5;
            }
        }
        let m2 = Metrics::compute(&s2, &events, 30.0, 6.0, [0.7, 0.4], false);
        assert_eq!(m2.recovery[0].pos_s, None);
    }
}
