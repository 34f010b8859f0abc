//! The attention of [`super::FastNet`] over a key/value cache, with the sums of the scores and of
//! the mixed values kept in registers.

use super::state::Cache;
use crate::kernels::{axpy, exp, madd, max8, sum8};

/// `scores[j..j + B] = scale * sum_c q_c kt[c][j..j + B]`, the `B` sums kept in registers.
#[inline(always)]
fn score_block<const FMA: bool, const B: usize>(
    q: &[f32],
    rows: &[f32],
    cap: usize,
    j: usize,
    scale: f32,
    scores: &mut [f32],
) {
    let mut acc = [0.0f32; B];
    for (row, &qc) in rows.chunks_exact(cap).zip(q) {
        let r = &row[j..j + B];
        for k in 0..B {
            acc[k] = madd::<FMA>(r[k], qc, acc[k]);
        }
    }
    for (s, a) in scores[j..j + B].iter_mut().zip(&acc) {
        *s = a * scale;
    }
}

/// `out = sum_j p_j v_j` over rows `v_j = values[j d + off..][..DH]`, the `DH` sums kept in
/// registers.
#[inline(always)]
fn mix_values<const FMA: bool, const DH: usize>(
    p: &[f32],
    values: &[f32],
    d: usize,
    off: usize,
    out: &mut [f32],
) {
    let mut acc = [0.0f32; DH];
    for (&pj, row) in p.iter().zip(values.chunks_exact(d)) {
        let v = &row[off..off + DH];
        for k in 0..DH {
            acc[k] = madd::<FMA>(v[k], pj, acc[k]);
        }
    }
    out[..DH].copy_from_slice(&acc);
}

/// Multi-head attention of `q` over the first `n` positions of `cache`; result in `out`.
#[inline(always)]
pub(super) fn attend<const FMA: bool>(
    q: &[f32],
    cache: &Cache,
    n: usize,
    heads: usize,
    scores: &mut [f32],
    out: &mut [f32],
) {
    let d = q.len();
    let dh = d / heads;
    let cap = cache.cap;
    let scale = 1.0 / (dh as f32).sqrt();
    let scores = &mut scores[..n];
    for h in 0..heads {
        let qh = &q[h * dh..(h + 1) * dh];
        let rows = &cache.kt[h * dh * cap..(h + 1) * dh * cap];
        let mut j = 0;
        while j + 32 <= n {
            score_block::<FMA, 32>(qh, rows, cap, j, scale, scores);
            j += 32;
        }
        while j + 8 <= n {
            score_block::<FMA, 8>(qh, rows, cap, j, scale, scores);
            j += 8;
        }
        while j < n {
            score_block::<FMA, 1>(qh, rows, cap, j, scale, scores);
            j += 1;
        }
        let max = max8(scores);
        for s in scores.iter_mut() {
            *s = exp::<FMA>(*s - max);
        }
        let inv = 1.0 / sum8(scores);
        for s in scores.iter_mut() {
            *s *= inv;
        }
        let values = &cache.v[..n * d];
        let oh = &mut out[h * dh..(h + 1) * dh];
        match dh {
            8 => mix_values::<FMA, 8>(scores, values, d, h * dh, oh),
            16 => mix_values::<FMA, 16>(scores, values, d, h * dh, oh),
            32 => mix_values::<FMA, 32>(scores, values, d, h * dh, oh),
            64 => mix_values::<FMA, 64>(scores, values, d, h * dh, oh),
            _ => {
                oh.fill(0.0);
                for (j, &p) in scores.iter().enumerate() {
                    axpy::<FMA>(p, &values[j * d + h * dh..j * d + (h + 1) * dh], oh);
                }
            }
        }
    }
}

/// `x += y`.
#[inline(always)]
pub(super) fn add(x: &mut [f32], y: &[f32]) {
    for (a, b) in x.iter_mut().zip(y) {
        *a += b;
    }
}
