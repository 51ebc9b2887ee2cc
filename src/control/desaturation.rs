//! Meeting the rotor limits by priority, as PX4's sequential desaturation
//! does: roll and pitch first (losing them loses the vehicle), collective
//! thrust second (a sag in height is recoverable), yaw last.
//!
//! In rotor space, f = T·eT + s·rp + y·ez, where eT, ez are the rotor-force
//! directions that give one unit of thrust or of yaw torque and nothing
//! else (columns of N⁻¹) and rp gives the demanded roll and pitch torques.
//! Each rotor's limits 0 ≤ fⱼ ≤ max are linear in (T, s, y), so the
//! priorities are three small linear programs solved exactly by
//! elimination: the largest s ∈ [0, 1] for which some T and y fit; then the
//! T nearest the demand for which some y fits; then the y nearest the
//! demand. The cost is fixed (a few dozen pairs), whatever the demand.

use nalgebra::{Matrix4, Vector4};

/// How the mixer meets the rotor limits.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Deserialize, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Desaturation {
    /// Clip each rotor on its own (the paper's mixer: a clipped rotor also
    /// changes the torques).
    Clip,
    /// Roll and pitch, then thrust, then yaw.
    #[default]
    Prioritised,
}

/// What the prioritised desaturation gave up.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Compromise {
    /// Collective thrust delivered minus demanded, N.
    pub thrust_shift: f64,
    /// Share of the roll and pitch torque kept (their direction is kept).
    pub roll_pitch_scale: f64,
    /// Yaw torque delivered minus demanded, N·m.
    pub yaw_shift: f64,
}

impl Compromise {
    pub const NONE: Compromise = Compromise {
        thrust_shift: 0.0,
        roll_pitch_scale: 1.0,
        yaw_shift: 0.0,
    };
}

/// a·T + b·s ≤ c.
#[derive(Debug, Clone, Copy)]
struct Half {
    a: f64,
    b: f64,
    c: f64,
}

/// A bound on y, affine in (T, s): y ≥ or ≤ k + kt·T + ks·s.
#[derive(Debug, Clone, Copy)]
struct YBound {
    k: f64,
    kt: f64,
    ks: f64,
}

impl YBound {
    fn at(&self, t: f64, s: f64) -> f64 {
        self.k + self.kt * t + self.ks * s
    }
}

/// Rotor forces within [0, `max`] for the demand `[T, τx, τy, τz]` (body
/// axes), with `inv` = N⁻¹ of the plus-frame allocation.
pub fn prioritised(
    inv: &Matrix4<f64>,
    demand: Vector4<f64>,
    max: f64,
) -> (Vector4<f64>, Compromise) {
    let e_t: Vector4<f64> = inv.column(0).into();
    let e_z: Vector4<f64> = inv.column(3).into();
    let rp: Vector4<f64> = inv.column(1) * demand[1] + inv.column(2) * demand[2];
    let b = y_bounds(&e_t, &e_z, &rp, max);
    let halves = b.halves();
    let s = largest_scale(&halves);
    let t = nearest_thrust(&halves, s, demand[0]);
    let (y_lo, y_hi) = b.y_range(t, s);
    let y = demand[3].min(y_hi).max(y_lo);
    let f = (e_t * t + rp * s + e_z * y).map(|x| x.clamp(0.0, max));
    (
        f,
        Compromise {
            thrust_shift: t - demand[0],
            roll_pitch_scale: s,
            yaw_shift: y - demand[3],
        },
    )
}

/// The rotors' limits as bounds on y, in fixed arrays (the mixer runs
/// every tick, up to 200 kHz offline: no allocation).
struct Bounds {
    lo: [YBound; 4],
    hi: [YBound; 4],
    n_y: usize,
    /// Rotors yaw does not move bound (T, s) directly: two half-planes each.
    fixed: [Half; 8],
    n_fixed: usize,
}

/// At most 8 half-planes of fixed rotors, or 16 pairs of y bounds.
const MAX_HALVES: usize = 16;

/// The half-planes in (T, s), and how many there are.
type Halves = ([Half; MAX_HALVES], usize);

const NO_HALF: Half = Half {
    a: 0.0,
    b: 0.0,
    c: 0.0,
};

impl Bounds {
    /// Some y fits for (T, s) when every lower bound is below every upper
    /// one. Coefficients that should cancel (rotors 1 and 3, or 2 and 4,
    /// share their yaw sign) are snapped to zero: left at rounding size,
    /// dividing by them would cap the thrust at an arbitrary value.
    fn halves(&self) -> Halves {
        let mut out = [NO_HALF; MAX_HALVES];
        let mut n = 0;
        for h in &self.fixed[..self.n_fixed] {
            out[n] = *h;
            n += 1;
        }
        for l in &self.lo[..self.n_y] {
            for h in &self.hi[..self.n_y] {
                if n < MAX_HALVES {
                    out[n] = Half {
                        a: l.kt - h.kt,
                        b: l.ks - h.ks,
                        c: h.k - l.k,
                    };
                    n += 1;
                }
            }
        }
        let scale = out[..n].iter().map(|h| h.a.abs()).fold(0.0, f64::max);
        for h in &mut out[..n] {
            if h.a.abs() <= 1e-12 * scale {
                h.a = 0.0;
            }
        }
        (out, n)
    }

    fn y_range(&self, t: f64, s: f64) -> (f64, f64) {
        let at = |b: &YBound| b.at(t, s);
        let lo = self.lo[..self.n_y]
            .iter()
            .map(at)
            .fold(f64::NEG_INFINITY, f64::max);
        let hi = self.hi[..self.n_y]
            .iter()
            .map(at)
            .fold(f64::INFINITY, f64::min);
        (lo, hi)
    }
}

/// Each rotor's 0 ≤ T·eTⱼ + s·rpⱼ + y·ezⱼ ≤ max as bounds on y (or, for a
/// rotor yaw does not move, directly on T and s).
fn y_bounds(e_t: &Vector4<f64>, e_z: &Vector4<f64>, rp: &Vector4<f64>, max: f64) -> Bounds {
    let zero = YBound {
        k: 0.0,
        kt: 0.0,
        ks: 0.0,
    };
    let mut b = Bounds {
        lo: [zero; 4],
        hi: [zero; 4],
        n_y: 0,
        fixed: [NO_HALF; 8],
        n_fixed: 0,
    };
    for j in 0..4 {
        let z = e_z[j];
        if z == 0.0 {
            b.fixed[b.n_fixed] = Half {
                a: -e_t[j],
                b: -rp[j],
                c: 0.0,
            };
            b.fixed[b.n_fixed + 1] = Half {
                a: e_t[j],
                b: rp[j],
                c: max,
            };
            b.n_fixed += 2;
            continue;
        }
        // y·z ≥ −g and y·z ≤ max − g, with g = T·eTⱼ + s·rpⱼ.
        let floor = YBound {
            k: 0.0,
            kt: -e_t[j] / z,
            ks: -rp[j] / z,
        };
        let ceiling = YBound {
            k: max / z,
            ..floor
        };
        let (l, h) = if z > 0.0 {
            (floor, ceiling)
        } else {
            (ceiling, floor)
        };
        b.lo[b.n_y] = l;
        b.hi[b.n_y] = h;
        b.n_y += 1;
    }
    b
}

/// The largest s ∈ [0, 1] for which some T meets every half-plane (T
/// eliminated pair by pair). s = 0 always fits: no torque, no thrust.
fn largest_scale((halves, n): &Halves) -> f64 {
    let halves = &halves[..*n];
    let mut s: f64 = 1.0;
    let mut cap = |b: f64, c: f64| {
        if b > 0.0 {
            s = s.min(c / b);
        }
    };
    for (i, p) in halves.iter().enumerate() {
        if p.a == 0.0 {
            cap(p.b, p.c);
        }
        for q in &halves[i + 1..] {
            if p.a > 0.0 && q.a < 0.0 || p.a < 0.0 && q.a > 0.0 {
                let (wp, wq) = (q.a.abs(), p.a.abs());
                cap(wp * p.b + wq * q.b, wp * p.c + wq * q.c);
            }
        }
    }
    s.max(0.0)
}

/// The T nearest `want` that meets every half-plane at `s`.
fn nearest_thrust((halves, n): &Halves, s: f64, want: f64) -> f64 {
    let (mut lo, mut hi) = (f64::NEG_INFINITY, f64::INFINITY);
    for h in &halves[..*n] {
        let rest = h.c - h.b * s;
        if h.a > 0.0 {
            hi = hi.min(rest / h.a);
        } else if h.a < 0.0 {
            lo = lo.max(rest / h.a);
        }
    }
    want.min(hi).max(lo)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::Config;
    use crate::control::MixerParams;

    const MAX: f64 = 6.0;

    fn inv() -> Matrix4<f64> {
        static INV: std::sync::OnceLock<Matrix4<f64>> = std::sync::OnceLock::new();
        *INV.get_or_init(|| {
            MixerParams::from_config(&Config::embedded())
                .allocation()
                .try_inverse()
                .unwrap()
        })
    }

    /// [T, τx, τy, τz] that rotor forces `f` give.
    fn delivered(f: &Vector4<f64>) -> Vector4<f64> {
        inv().try_inverse().unwrap() * f
    }

    fn within(f: &Vector4<f64>) -> bool {
        f.iter().all(|&x| (-1e-12..=MAX + 1e-12).contains(&x))
    }

    #[test]
    fn a_demand_inside_the_limits_is_untouched() {
        let d = Vector4::new(12.0, 0.05, -0.04, 0.01);
        let (f, c) = prioritised(&inv(), d, MAX);
        assert!((delivered(&f) - d).norm() < 1e-12);
        assert_eq!(c, Compromise::NONE);
    }

    #[test]
    fn yaw_goes_first_and_roll_pitch_and_thrust_are_kept() {
        // Near hover at 4 of 6 N per rotor, a yaw torque far beyond reach.
        let d = Vector4::new(16.0, 0.1, -0.1, 1.0);
        let (f, c) = prioritised(&inv(), d, MAX);
        let got = delivered(&f);
        assert!(within(&f), "{f}");
        assert!((got[0] - d[0]).abs() < 1e-9 && (got[1] - d[1]).abs() < 1e-12);
        assert!((got[2] - d[2]).abs() < 1e-12, "{got}");
        assert!(c.yaw_shift < 0.0 && c.yaw_shift > -d[3], "{c:?}");
        assert!((got[3] - (d[3] + c.yaw_shift)).abs() < 1e-12);
        // No larger yaw fits: one rotor sits on a limit.
        assert!(
            f.iter().any(|&x| x.abs() < 1e-9 || (x - MAX).abs() < 1e-9),
            "{f}"
        );
    }

    #[test]
    fn thrust_gives_way_before_roll_and_pitch() {
        // 23.5 N needs 5.9 N per rotor; the roll torque then needs rotor 4
        // beyond 6 N, and giving up yaw alone does not make room.
        let d = Vector4::new(23.5, 0.4, 0.0, 0.0);
        let (f, c) = prioritised(&inv(), d, MAX);
        let got = delivered(&f);
        assert!(within(&f), "{f}");
        assert_eq!(c.roll_pitch_scale, 1.0);
        assert!(
            (got[1] - 0.4).abs() < 1e-12 && got[2].abs() < 1e-12,
            "{got}"
        );
        assert!(c.thrust_shift < 0.0, "{c:?}");
        assert!((got[0] - (23.5 + c.thrust_shift)).abs() < 1e-9);
        // As little thrust as needed is given up: rotor 4 is at the limit.
        assert!((f.max() - MAX).abs() < 1e-9, "{f}");
        // Low thrust: thrust is raised to keep the torque (airmode).
        let (f, c) = prioritised(&inv(), Vector4::new(0.5, 0.4, 0.0, 0.0), MAX);
        assert!(within(&f) && c.thrust_shift > 0.0, "{f} {c:?}");
        assert!((delivered(&f)[1] - 0.4).abs() < 1e-12);
    }

    #[test]
    fn roll_and_pitch_beyond_reach_keep_their_direction() {
        let arm = MixerParams::from_config(&Config::embedded()).arm_length;
        // Most roll the rotors can give is arm·6 N; ask for twice that.
        let d = Vector4::new(20.0, 2.0 * arm * MAX, arm * MAX, 0.3);
        let (f, c) = prioritised(&inv(), d, MAX);
        let got = delivered(&f);
        assert!(within(&f), "{f}");
        // Roll alone allows half: F4 − F2 reaches 6 N at most (6 and 0).
        assert!((c.roll_pitch_scale - 0.5).abs() < 1e-12, "{c:?}");
        assert!((got[1] / got[2] - 2.0).abs() < 1e-9, "{got}");
        // Clipping instead turns the torque and loses it.
        let clipped = (inv() * d).map(|x| x.clamp(0.0, MAX));
        let g = delivered(&clipped);
        assert!((g[1] / g[2] - 2.0).abs() > 0.1, "{g}");
    }

    /// Whether some yaw fits thrust `t` and roll-pitch scale `s` for the
    /// demand `d`, rotor by rotor (the brute-force side of the LP).
    fn fits(t: f64, s: f64, d: &Vector4<f64>) -> bool {
        let m = inv();
        let base = m.column(0) * t + (m.column(1) * d[1] + m.column(2) * d[2]) * s;
        let ez = m.column(3);
        let (mut lo, mut hi) = (f64::NEG_INFINITY, f64::INFINITY);
        for j in 0..4 {
            let (a, b) = (-base[j] / ez[j], (MAX - base[j]) / ez[j]);
            lo = lo.max(a.min(b));
            hi = hi.min(a.max(b));
        }
        lo <= hi + 1e-9
    }

    /// Seeded uniform numbers in [−1, 1) (a 64-bit LCG's top 53 bits).
    fn signed_uniform(mut seed: u64) -> impl FnMut() -> f64 {
        move || {
            seed = seed
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (seed >> 11) as f64 / (1u64 << 53) as f64 * 2.0 - 1.0
        }
    }

    #[test]
    fn the_priorities_are_optimal_against_brute_force() {
        let mut r = signed_uniform(11);
        let mut scaled = 0;
        for _ in 0..200 {
            // Large torques, so that roll and pitch often must give.
            let d = Vector4::new(14.0 + 12.0 * r(), 2.5 * r(), 2.5 * r(), 0.5 * r());
            let (f, c) = prioritised(&inv(), d, MAX);
            let (s, t) = (c.roll_pitch_scale, d[0] + c.thrust_shift);
            assert!(fits(t, s, &d), "{d}: T {t}, s {s}");
            if s < 1.0 {
                scaled += 1;
                // No thrust fits a larger share of the roll and pitch.
                let more = s * (1.0 + 1e-4) + 1e-9;
                let any = (-10_000..=10_000).any(|k| fits(t + k as f64 * 1e-4, more, &d));
                assert!(!any, "{d}: s = {s} is not the largest");
            }
            // The thrust is the fitting one nearest the demand.
            if (t - d[0]).abs() > 1e-9 {
                let toward = t + 1e-6 * (d[0] - t).signum();
                assert!(
                    !fits(toward, s, &d),
                    "{d}: T {t} could move toward {}",
                    d[0]
                );
            }
            // The yaw is the fitting one nearest the demand: one more step
            // toward it leaves a rotor outside.
            if c.yaw_shift.abs() > 1e-9 {
                let step = inv().column(3) * (-1e-6 * c.yaw_shift.signum());
                let g = f + step;
                assert!(
                    g.iter().any(|&x| !(-1e-12..=MAX + 1e-12).contains(&x)),
                    "{d}: {c:?}"
                );
            }
        }
        assert!(scaled > 20, "only {scaled} demands scaled roll and pitch");
    }

    #[test]
    fn random_demands_always_land_inside_the_limits() {
        let mut r = signed_uniform(7);
        for _ in 0..10_000 {
            let d = Vector4::new(15.0 + 15.0 * r(), 2.0 * r(), 2.0 * r(), 2.0 * r());
            let (f, c) = prioritised(&inv(), d, MAX);
            assert!(within(&f), "{d} → {f}");
            assert!((0.0..=1.0).contains(&c.roll_pitch_scale), "{c:?}");
            let got = delivered(&f);
            // A demand the rotors can meet is met exactly.
            if within(&(inv() * d)) {
                assert!((got - d).norm() < 1e-9, "{d} → {got}");
            } else {
                assert!(c != Compromise::NONE, "{d}");
            }
            // Roll and pitch keep their direction whatever is given up.
            let cross = got[1] * d[2] - got[2] * d[1];
            assert!(cross.abs() < 1e-9, "{d} → {got}");
        }
    }
}
