//! The f32 building blocks of the incremental inference path ([`crate::FastNet`]): linear
//! layers with transposed weights, layer norm, a vectorisable `exp`, and the choice between a
//! portable and an AVX2 + FMA instruction set ([`Simd`]).
//!
//! Every kernel is generic over `const FMA: bool` and `#[inline(always)]`, so that the one
//! body compiles twice: as portable code, and inlined into a `#[target_feature(enable =
//! "avx2,fma")]` entry point where LLVM widens the loops to eight lanes and `FMA` turns each
//! `a * b + c` into one fused multiply-add. The loops are written so that no floating-point
//! reduction needs reassociation (which LLVM will not do): outputs are accumulated in blocks of
//! independent lanes, never summed along a vector. The two paths differ by rounding only
//! (fused vs separate multiply-add); both match the candle forward pass within 1e-5 (tested).

/// The instruction set of the incremental path.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Simd {
    /// Plain Rust, vectorised to the target's baseline (SSE2 on x86-64).
    Portable,
    /// AVX2 with fused multiply-add, chosen at run time when the CPU has both.
    Avx2Fma,
}

impl Simd {
    /// The fastest set this CPU supports.
    pub fn detect() -> Self {
        #[cfg(target_arch = "x86_64")]
        {
            if std::arch::is_x86_feature_detected!("avx2")
                && std::arch::is_x86_feature_detected!("fma")
            {
                return Simd::Avx2Fma;
            }
        }
        Simd::Portable
    }

    /// Whether this CPU can run `self`.
    pub fn available(self) -> bool {
        self == Simd::Portable || Self::detect() == Simd::Avx2Fma
    }
}

/// `a * b + c`, fused when `FMA`.
#[inline(always)]
pub(crate) fn madd<const FMA: bool>(a: f32, b: f32, c: f32) -> f32 {
    if FMA { a.mul_add(b, c) } else { a * b + c }
}

/// `y += a x`.
#[inline(always)]
pub(crate) fn axpy<const FMA: bool>(a: f32, x: &[f32], y: &mut [f32]) {
    for (yi, xi) in y.iter_mut().zip(x) {
        *yi = madd::<FMA>(a, *xi, *yi);
    }
}

/// `sum x_i` with eight independent partial sums.
#[inline(always)]
pub(crate) fn sum8(x: &[f32]) -> f32 {
    let chunks = x.chunks_exact(8);
    let rest = chunks.remainder();
    let mut acc = [0.0f32; 8];
    for c in chunks {
        for i in 0..8 {
            acc[i] += c[i];
        }
    }
    let mut s = ((acc[0] + acc[4]) + (acc[1] + acc[5])) + ((acc[2] + acc[6]) + (acc[3] + acc[7]));
    for v in rest {
        s += v;
    }
    s
}

/// `max x_i` (of a non-empty slice without NaN) with eight independent partial maxima.
#[inline(always)]
pub(crate) fn max8(x: &[f32]) -> f32 {
    let chunks = x.chunks_exact(8);
    let rest = chunks.remainder();
    let mut acc = [f32::NEG_INFINITY; 8];
    for c in chunks {
        for i in 0..8 {
            acc[i] = if c[i] > acc[i] { c[i] } else { acc[i] };
        }
    }
    let mut m = acc
        .iter()
        .fold(f32::NEG_INFINITY, |m, &v| if v > m { v } else { m });
    for &v in rest {
        m = if v > m { v } else { m };
    }
    m
}

/// `exp(x)` for `x` in about `[-87, 88]` (clamped there), by the Cephes `expf` method:
/// `x = n ln2 + r`, a degree-6 polynomial in `r`, and `2^n` built from its bits. Relative
/// error about 2e-7; branch-free, so loops over it vectorise.
#[inline(always)]
pub(crate) fn exp<const FMA: bool>(x: f32) -> f32 {
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    const LN2_HI: f32 = 0.693_359_4;
    const LN2_LO: f32 = -2.121_944_4e-4;
    // 1.5 * 2^23: adding and subtracting it rounds to the nearest integer.
    const ROUND: f32 = 12_582_912.0;
    let x = x.clamp(-87.0, 88.0);
    let n = (x * LOG2E + ROUND) - ROUND;
    let r = madd::<FMA>(-n, LN2_LO, madd::<FMA>(-n, LN2_HI, x));
    let mut p = 1.987_569_1e-4f32;
    p = madd::<FMA>(p, r, 1.398_199_9e-3);
    p = madd::<FMA>(p, r, 8.333_452e-3);
    p = madd::<FMA>(p, r, 4.166_579_6e-2);
    p = madd::<FMA>(p, r, 1.666_666_5e-1);
    p = madd::<FMA>(p, r, 0.5);
    let e = madd::<FMA>(p, r * r, r) + 1.0;
    e * f32::from_bits(((n as i32 + 127) as u32) << 23)
}

/// candle's tanh-form GELU, `0.5 v (1 + tanh(u))` with `u = sqrt(2/pi) v (1 + 0.044715 v^2)`,
/// evaluated as the equal `v / (1 + exp(-2u))`.
#[inline(always)]
pub(crate) fn gelu<const FMA: bool>(v: f32) -> f32 {
    const SQRT_TWO_OVER_PI: f32 = 0.797_884_6;
    let u = SQRT_TWO_OVER_PI * v * madd::<FMA>(0.044715 * v, v, 1.0);
    v / (1.0 + exp::<FMA>(-2.0 * u))
}

/// A linear layer `y = W x + b`, with `W` stored transposed (`[n_in][n_out]`), so that the
/// product is a sum of scaled columns accumulated in registers.
#[derive(Clone, Debug)]
pub(crate) struct Lin {
    wt: Vec<f32>,
    b: Vec<f32>,
}

impl Lin {
    /// From candle's row-major weight `[n_out, n_in]` and bias `[n_out]`.
    pub(crate) fn from_row_major(w: &[f32], b: Vec<f32>, n_in: usize) -> Self {
        let n_out = b.len();
        debug_assert_eq!(w.len(), n_in * n_out);
        let mut wt = vec![0.0f32; w.len()];
        for o in 0..n_out {
            for i in 0..n_in {
                wt[i * n_out + o] = w[o * n_in + i];
            }
        }
        Self { wt, b }
    }

    /// Outputs `o..o + B` of `W x + b`.
    #[inline(always)]
    fn block<const FMA: bool, const B: usize>(&self, x: &[f32], o: usize, y: &mut [f32]) {
        let n_out = self.b.len();
        let mut acc = [0.0f32; B];
        acc.copy_from_slice(&self.b[o..o + B]);
        for (col, &xi) in self.wt.chunks_exact(n_out).zip(x) {
            let c = &col[o..o + B];
            for k in 0..B {
                acc[k] = madd::<FMA>(c[k], xi, acc[k]);
            }
        }
        y[o..o + B].copy_from_slice(&acc);
    }

    /// `y = W x + b`.
    #[inline(always)]
    pub(crate) fn apply<const FMA: bool>(&self, x: &[f32], y: &mut [f32]) {
        let n_out = self.b.len();
        let mut o = 0;
        while o + 32 <= n_out {
            self.block::<FMA, 32>(x, o, y);
            o += 32;
        }
        while o + 8 <= n_out {
            self.block::<FMA, 8>(x, o, y);
            o += 8;
        }
        while o < n_out {
            self.block::<FMA, 1>(x, o, y);
            o += 1;
        }
    }
}

impl Lin {
    /// Inputs.
    pub(crate) fn n_in(&self) -> usize {
        self.wt.len() / self.b.len().max(1)
    }

    /// Outputs.
    pub(crate) fn n_out(&self) -> usize {
        self.b.len()
    }

    /// Outputs `o..o + B` of `W x_s + b` for the `S` inputs `x_s = xs[s n_in..][..n_in]`, into
    /// `ys[s n_out..]`: each weight is loaded once for all `S` inputs. Each output is summed in
    /// the order of [`Lin::apply`], so the results are bit-identical to it.
    #[inline(always)]
    fn block_multi<const FMA: bool, const B: usize, const S: usize>(
        &self,
        xs: &[f32],
        o: usize,
        ys: &mut [f32],
    ) {
        let (n_in, n_out) = (self.n_in(), self.n_out());
        let mut acc = [[0.0f32; B]; S];
        for a in acc.iter_mut() {
            a.copy_from_slice(&self.b[o..o + B]);
        }
        for (i, col) in self.wt.chunks_exact(n_out).enumerate() {
            let c = &col[o..o + B];
            for (s, a) in acc.iter_mut().enumerate() {
                let xi = xs[s * n_in + i];
                for k in 0..B {
                    a[k] = madd::<FMA>(c[k], xi, a[k]);
                }
            }
        }
        for (s, a) in acc.iter().enumerate() {
            ys[s * n_out + o..s * n_out + o + B].copy_from_slice(a);
        }
    }

    /// [`Lin::apply`] for `S` inputs at once.
    #[inline(always)]
    fn apply_multi<const FMA: bool, const S: usize>(&self, xs: &[f32], ys: &mut [f32]) {
        let n_out = self.n_out();
        let mut o = 0;
        while o + 16 <= n_out {
            self.block_multi::<FMA, 16, S>(xs, o, ys);
            o += 16;
        }
        while o + 8 <= n_out {
            self.block_multi::<FMA, 8, S>(xs, o, ys);
            o += 8;
        }
        while o < n_out {
            self.block_multi::<FMA, 1, S>(xs, o, ys);
            o += 1;
        }
    }

    /// `y_s = W x_s + b` for the inputs stacked in `xs` (`[batch][n_in]`) into `ys`
    /// (`[batch][n_out]`), four at a time; bit-identical to [`Lin::apply`] on each.
    #[inline(always)]
    pub(crate) fn apply_batch<const FMA: bool>(&self, xs: &[f32], ys: &mut [f32]) {
        let (n_in, n_out) = (self.n_in(), self.n_out());
        for (x, y) in xs.chunks(4 * n_in).zip(ys.chunks_mut(4 * n_out)) {
            match x.len() / n_in {
                4 => self.apply_multi::<FMA, 4>(x, y),
                3 => self.apply_multi::<FMA, 3>(x, y),
                2 => self.apply_multi::<FMA, 2>(x, y),
                _ => self.apply::<FMA>(x, y),
            }
        }
    }
}

/// Layer norm over the last dimension, with weight and bias.
#[derive(Clone, Debug)]
pub(crate) struct Ln {
    pub(crate) w: Vec<f32>,
    pub(crate) b: Vec<f32>,
    pub(crate) eps: f32,
}

impl Ln {
    /// `y = (x - mean) / sqrt(var + eps) * w + b`; `scratch` has the length of `x`.
    #[inline(always)]
    pub(crate) fn apply<const FMA: bool>(&self, x: &[f32], scratch: &mut [f32], y: &mut [f32]) {
        let n = x.len() as f32;
        let mean = sum8(x) / n;
        for (s, v) in scratch.iter_mut().zip(x) {
            *s = (v - mean) * (v - mean);
        }
        let inv = 1.0 / (sum8(scratch) / n + self.eps).sqrt();
        for i in 0..x.len() {
            y[i] = madd::<FMA>((x[i] - mean) * inv, self.w[i], self.b[i]);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fast_exp_is_accurate_over_the_range_attention_and_gelu_use() {
        let mut worst = 0.0f64;
        for k in 0..=20_000 {
            let x = -87.0 + 175.0 * k as f32 / 20_000.0;
            let want = (x as f64).exp();
            for got in [exp::<false>(x), exp::<true>(x)] {
                worst = worst.max(((got as f64 - want) / want).abs());
            }
        }
        assert!(worst < 5e-7, "worst relative error {worst}");
        assert_eq!(exp::<false>(-1000.0), exp::<false>(-87.0));
        assert!(exp::<false>(1000.0).is_finite());
    }

    #[test]
    fn linear_layer_matches_the_row_major_product_for_every_block_size() {
        for n_out in [1, 7, 8, 19, 32, 51, 64, 100] {
            let n_in = 13;
            let w: Vec<f32> = (0..n_out * n_in)
                .map(|k| ((k * 37 % 101) as f32 - 50.0) / 50.0)
                .collect();
            let b: Vec<f32> = (0..n_out).map(|k| k as f32 * 0.1).collect();
            let x: Vec<f32> = (0..n_in).map(|k| (k as f32 - 6.0) / 7.0).collect();
            let lin = Lin::from_row_major(&w, b.clone(), n_in);
            let mut y = vec![0.0f32; n_out];
            lin.apply::<false>(&x, &mut y);
            for o in 0..n_out {
                let want: f64 = b[o] as f64
                    + (0..n_in)
                        .map(|i| w[o * n_in + i] as f64 * x[i] as f64)
                        .sum::<f64>();
                assert!((y[o] as f64 - want).abs() < 1e-5, "n_out {n_out}, o {o}");
            }
        }
    }

    #[test]
    fn batched_linear_layer_is_bit_identical_to_one_at_a_time() {
        for (n_in, n_out, batch) in [
            (13, 51, 7),
            (64, 64, 4),
            (8, 19, 2),
            (64, 128, 9),
            (1, 64, 3),
        ] {
            let w: Vec<f32> = (0..n_out * n_in)
                .map(|k| ((k * 37 % 101) as f32 - 50.0) / 50.0)
                .collect();
            let b: Vec<f32> = (0..n_out).map(|k| k as f32 * 0.1).collect();
            let xs: Vec<f32> = (0..batch * n_in)
                .map(|k| ((k * 13 % 29) as f32 - 14.0) / 7.0)
                .collect();
            let lin = Lin::from_row_major(&w, b, n_in);
            let mut ys = vec![0.0f32; batch * n_out];
            lin.apply_batch::<false>(&xs, &mut ys);
            for s in 0..batch {
                let mut y = vec![0.0f32; n_out];
                lin.apply::<false>(&xs[s * n_in..(s + 1) * n_in], &mut y);
                assert_eq!(
                    y,
                    ys[s * n_out..(s + 1) * n_out],
                    "n_in {n_in} n_out {n_out} input {s}"
                );
            }
        }
    }

    #[test]
    fn layer_norm_normalises() {
        let ln = Ln {
            w: vec![1.0; 20],
            b: vec![0.0; 20],
            eps: 0.0,
        };
        let x: Vec<f32> = (0..20).map(|k| (k * k) as f32).collect();
        let (mut s, mut y) = (vec![0.0; 20], vec![0.0; 20]);
        ln.apply::<false>(&x, &mut s, &mut y);
        let mean: f32 = y.iter().sum::<f32>() / 20.0;
        let var: f32 = y.iter().map(|v| v * v).sum::<f32>() / 20.0;
        assert!(mean.abs() < 1e-6 && (var - 1.0).abs() < 1e-5);
    }
}
