//! Seeded Gaussian measurement noise (xoshiro256** with a SplitMix64 seed,
//! Box–Muller): the same seed gives the same run on every machine.

#[derive(Debug, Clone)]
pub struct Rng {
    s: [u64; 4],
    spare: Option<f64>,
}

impl Rng {
    pub fn new(seed: u64) -> Self {
        let mut z = seed;
        let mut next = || {
            z = z.wrapping_add(0x9e37_79b9_7f4a_7c15);
            let mut x = z;
            x = (x ^ (x >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
            x = (x ^ (x >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
            x ^ (x >> 31)
        };
        Rng {
            s: [next(), next(), next(), next()],
            spare: None,
        }
    }

    pub fn next_u64(&mut self) -> u64 {
        let s = &mut self.s;
        let out = s[1].wrapping_mul(5).rotate_left(7).wrapping_mul(9);
        let t = s[1] << 17;
        s[2] ^= s[0];
        s[3] ^= s[1];
        s[1] ^= s[2];
        s[0] ^= s[3];
        s[2] ^= t;
        s[3] = s[3].rotate_left(45);
        out
    }

    /// Uniform in [0, 1).
    pub fn uniform(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
    }

    /// Standard normal.
    pub fn normal(&mut self) -> f64 {
        if let Some(v) = self.spare.take() {
            return v;
        }
        let u1 = 1.0 - self.uniform(); // (0, 1]
        let u2 = self.uniform();
        let r = (-2.0 * u1.ln()).sqrt();
        let (s, c) = (std::f64::consts::TAU * u2).sin_cos();
        self.spare = Some(r * s);
        r * c
    }
}

/// Additive Gaussian noise with a mean (the paper's 1e-3) and a deviation.
#[derive(Debug, Clone)]
pub struct Noise {
    pub mean: f64,
    pub std: f64,
    rng: Rng,
}

impl Noise {
    pub fn new(mean: f64, std: f64, seed: u64) -> Self {
        Noise {
            mean,
            std,
            rng: Rng::new(seed),
        }
    }

    pub fn corrupt(&mut self, x: f64) -> f64 {
        x + self.mean + self.std * self.rng.normal()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn moments_match_and_seeds_repeat() {
        let mut n = Noise::new(1e-3, 5e-3, 7);
        let xs: Vec<f64> = (0..200_000).map(|_| n.corrupt(0.0)).collect();
        let mean = xs.iter().sum::<f64>() / xs.len() as f64;
        let var = xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / xs.len() as f64;
        assert!((mean - 1e-3).abs() < 5e-5, "{mean}");
        assert!((var.sqrt() - 5e-3).abs() < 5e-5, "{}", var.sqrt());
        let mut a = Rng::new(42);
        let mut b = Rng::new(42);
        let mut c = Rng::new(43);
        let va: Vec<u64> = (0..8).map(|_| a.next_u64()).collect();
        assert_eq!(va, (0..8).map(|_| b.next_u64()).collect::<Vec<_>>());
        assert_ne!(va, (0..8).map(|_| c.next_u64()).collect::<Vec<_>>());
    }
}
