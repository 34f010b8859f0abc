//! Standard normal draws: rand_distr's `StandardNormal` (the ziggurat of Marsaglia and Tsang
//! as rand_distr 0.6 writes it) reproduced bit for bit, with its common case inlined.
//!
//! rand_distr's sampler is a function call per draw that spills its registers; the ensembles
//! draw one number per trajectory step, so that call was a fifth of a batched qubit step. Here
//! the common case (a draw inside its layer, about 98.8% of draws) is a few inlined
//! instructions, and the rest (the layer's edge, the tail) is out of line. Every draw consumes
//! the generator's words exactly as rand_distr does and returns the same number, so every
//! noise stream, recording and figure stays what it was (`same_draws_as_rand_distr`, and the
//! distribution tests below).

mod tables;

use rand::distr::Open01;
use rand::{Rng, RngExt};
use tables::{ZIG_NORM_F, ZIG_NORM_R, ZIG_NORM_X};

/// One draw of `N(0, 1)` from `rng`: rand_distr's `StandardNormal`, bit for bit.
#[inline(always)]
pub fn standard_normal<R: Rng + ?Sized>(rng: &mut R) -> f64 {
    let bits = rng.next_u64();
    let i = (bits & 0xff) as usize;
    // The 52 high bits as a double in [2, 4), less 3: u in [-1, 1).
    let u = f64::from_bits((bits >> 12) | (1024u64 << 52)) - 3.0;
    let x = u * ZIG_NORM_X[i];
    if x.abs() < ZIG_NORM_X[i + 1] {
        return x;
    }
    outside_layer(rng, i, u, x)
}

/// The draws that fall outside their layer's rectangle: the tail below layer 0, or a point of
/// the layer's wedge accepted under the density, else a fresh draw.
#[cold]
#[inline(never)]
fn outside_layer<R: Rng + ?Sized>(rng: &mut R, i: usize, u: f64, x: f64) -> f64 {
    if i == 0 {
        return tail(rng, u);
    }
    let pdf = (-x * x / 2.0).exp();
    if ZIG_NORM_F[i + 1] + (ZIG_NORM_F[i] - ZIG_NORM_F[i + 1]) * rng.random::<f64>() < pdf {
        return x;
    }
    standard_normal(rng)
}

/// A draw from the tail `|x| > r` by Marsaglia's method, with the sign of `u`.
fn tail<R: Rng + ?Sized>(rng: &mut R, u: f64) -> f64 {
    let mut x = 1.0f64;
    let mut y = 0.0f64;
    while -2.0 * y < x * x {
        let x_: f64 = rng.sample(Open01);
        let y_: f64 = rng.sample(Open01);
        x = x_.ln() / ZIG_NORM_R;
        y = y_.ln();
    }
    if u < 0.0 {
        x - ZIG_NORM_R
    } else {
        ZIG_NORM_R - x
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;
    use rand_distr::StandardNormal;

    #[test]
    fn same_draws_as_rand_distr() {
        // 2e6 draws per stream: about 24 000 leave their layer and 10 reach the tail, so every
        // branch runs, and the two generators stay in step only if every draw consumed the same
        // words.
        for (seed, stream) in [(0u64, 0u64), (7, 3), (1_000_003, 12)] {
            let mut a = ChaCha8Rng::seed_from_u64(seed);
            a.set_stream(stream);
            let mut b = a.clone();
            for k in 0..2_000_000 {
                let ours = standard_normal(&mut a);
                let theirs: f64 = b.sample(StandardNormal);
                assert_eq!(
                    ours.to_bits(),
                    theirs.to_bits(),
                    "draw {k} of {seed}/{stream}"
                );
            }
        }
    }

    #[test]
    fn tails_and_moments_are_those_of_the_normal() {
        // 1e6 draws: the mean's s.e. is 1e-3, the variance's sqrt(2/n) = 1.4e-3, the fourth
        // moment's sqrt(96/n) = 9.8e-3; allow 5 s.e. The share beyond 3 is 2.70e-3 with s.e.
        // 5.2e-5; beyond r = 3.654 (the tail branch) 2.58e-4 with s.e. 1.6e-5.
        let mut rng = ChaCha8Rng::seed_from_u64(42);
        let n = 1_000_000;
        let (mut m1, mut m2, mut m4, mut beyond3, mut beyond_r) = (0.0, 0.0, 0.0, 0usize, 0usize);
        for _ in 0..n {
            let x = standard_normal(&mut rng);
            m1 += x;
            m2 += x * x;
            m4 += x * x * x * x;
            beyond3 += usize::from(x.abs() > 3.0);
            beyond_r += usize::from(x.abs() > ZIG_NORM_R);
        }
        let nf = n as f64;
        assert!((m1 / nf).abs() < 5e-3, "mean {}", m1 / nf);
        assert!((m2 / nf - 1.0).abs() < 7e-3, "variance {}", m2 / nf);
        assert!((m4 / nf - 3.0).abs() < 5e-2, "fourth moment {}", m4 / nf);
        let p3 = beyond3 as f64 / nf;
        assert!((p3 - 2.6998e-3).abs() < 2.6e-4, "P(|x| > 3) = {p3}");
        let pr = beyond_r as f64 / nf;
        assert!((pr - 2.58e-4).abs() < 8e-5, "P(|x| > r) = {pr}");
    }
}
