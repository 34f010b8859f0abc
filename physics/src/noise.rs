//! Deterministic seeded Wiener noise (ChaCha8, normal draws by [`crate::normal`]).
//!
//! Trajectory `k` of an ensemble with seed `s` draws from ChaCha8 seeded with `s` on stream `k`,
//! so every trajectory is reproducible on its own, whatever the thread count or order.

use crate::normal::standard_normal;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

/// A source of Wiener increments of variance `dt`.
#[derive(Clone, Debug)]
pub struct WienerNoise {
    rng: ChaCha8Rng,
    sqrt_dt: f64,
}

impl WienerNoise {
    /// Noise for trajectory `stream` of seed `seed` at time step `dt`.
    pub fn new(seed: u64, stream: u64, dt: f64) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        rng.set_stream(stream);
        Self {
            rng,
            sqrt_dt: dt.sqrt(),
        }
    }

    /// Fills `out` with independent increments `dW ~ N(0, dt)`.
    #[inline]
    pub fn fill(&mut self, out: &mut [f64]) {
        for o in out {
            *o = self.next_increment();
        }
    }

    /// The next increment `dW ~ N(0, dt)` (the next number [`WienerNoise::fill`] writes).
    #[inline(always)]
    pub fn next_increment(&mut self) -> f64 {
        standard_normal(&mut self.rng) * self.sqrt_dt
    }

    /// One standard normal sample `N(0, 1)`.
    #[inline]
    pub fn standard_normal(&mut self) -> f64 {
        standard_normal(&mut self.rng)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn same_seed_and_stream_repeat_and_streams_differ() {
        let draw = |seed, stream| {
            let mut n = WienerNoise::new(seed, stream, 0.01);
            let mut v = vec![0.0; 8];
            n.fill(&mut v);
            v
        };
        assert_eq!(draw(7, 3), draw(7, 3));
        assert_ne!(draw(7, 3), draw(7, 4));
        assert_ne!(draw(7, 3), draw(8, 3));
    }

    #[test]
    fn increments_have_variance_dt() {
        // 40000 samples: the sample variance of N(0, dt) has relative s.e. sqrt(2/40000) = 0.7%;
        // allow 5 s.e. (3.5%).
        let dt = 0.03;
        let mut n = WienerNoise::new(1, 0, dt);
        let mut v = vec![0.0; 40_000];
        n.fill(&mut v);
        let mean = v.iter().sum::<f64>() / v.len() as f64;
        let var = v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (v.len() - 1) as f64;
        assert!((var / dt - 1.0).abs() < 0.035, "variance {var} vs dt {dt}");
        assert!(mean.abs() < 5.0 * (dt / v.len() as f64).sqrt());
    }
}
