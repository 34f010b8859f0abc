//! The batched Rouchon step written once over the zero pattern of the Kraus operator, and
//! compiled for the patterns of the built-in qubits.
//!
//! `M = k0 + lambda k1 + dy k2 (+ (dy^2 - dt) k3)` and the unread jump `c` have, on most
//! qubits, many parts that are zero whatever the lane (the paper's qubit: `k0` real and
//! diagonal, `k1` imaginary and off-diagonal, `k2` and `c` one real entry). Each real or
//! imaginary part of an entry is one bit of a pattern ([`part`]); a part off in every operator
//! is an exact zero in `M`, and every product with it is an exact zero too. The step here is
//! the general step's expression tree (that of [`QubitKernel::rouchon`], written out on reals) with
//! those leaves removed: `Option` arithmetic drops a missing term and keeps the tree of the
//! others, and the patterns are constants, so nothing of it is left at run time.
//!
//! With every part on, this is the general step, operation for operation, so it is bit-identical
//! to the one-trajectory kernel ([`super::QubitBatch::simulate`] runs it). With parts off, each
//! removed term was an exact zero, and adding or subtracting an exact zero leaves a number as it
//! was; IEEE arithmetic rounds the exact result of each operation, so every kept intermediate,
//! and so every lane's state, equals the general step's as a real number. The two can differ
//! only in the sign of an exact zero (an imaginary part that stays 0 on a real trajectory), which
//! a sum started from `+0` cannot tell: [`super::QubitBatch::simulate_summed`] runs it for the
//! ensemble, whose reports stay those of the general step bit for bit (`physics/tests/batched.rs`).

use super::{LANES, QubitLanes};
use crate::qubit_kernel::{Mat2, QubitKernel};

type O = Option<f64>;

/// The pattern bit of entry `i` (row-major) of a 2x2 operator, real (`im = false`) or
/// imaginary part.
pub(super) const fn part(i: usize, im: bool) -> u8 {
    1 << (2 * i + im as usize)
}

/// Every part on: the general step.
pub(super) const ALL: u8 = u8::MAX;

/// No part on.
pub(super) const NONE: u8 = 0;

/// The real parts of the diagonal (entries 0 and 3).
pub(super) const DIAGONAL_REAL: u8 = part(0, false) | part(3, false);

/// Both parts of the diagonal.
pub(super) const DIAGONAL: u8 = DIAGONAL_REAL | part(0, true) | part(3, true);

/// The imaginary parts of the off-diagonal (entries 1 and 2).
pub(super) const IMAGINARY_OFF_DIAGONAL: u8 = part(1, true) | part(2, true);

/// The real part of entry 01.
pub(super) const UPPER_RIGHT_REAL: u8 = part(1, false);

/// Both parts of entry 01.
pub(super) const UPPER_RIGHT: u8 = UPPER_RIGHT_REAL | part(1, true);

/// The parts of `m` that are not zero.
pub(super) fn pattern_of(m: &Mat2) -> u8 {
    let mut p = 0;
    for (i, z) in m.0.iter().enumerate() {
        if z.re != 0.0 {
            p |= part(i, false);
        }
        if z.im != 0.0 {
            p |= part(i, true);
        }
    }
    p
}

/// A kernel's patterns: `k0`, `k1`, `k2`, `k3` (0 where the kernel has no `k3` term) and `c`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(super) struct Patterns(pub [u8; 5]);

impl Patterns {
    /// The patterns of `k`.
    pub(super) fn of(k: &QubitKernel) -> Self {
        let k3 = if k.has_k3 { pattern_of(&k.k3) } else { 0 };
        Self([
            pattern_of(&k.k0),
            pattern_of(&k.k1),
            pattern_of(&k.k2),
            k3,
            pattern_of(&k.c),
        ])
    }

    /// The general step's patterns (every part on; `k3` as the kernel has it).
    pub(super) fn general(k: &QubitKernel) -> Self {
        Self([ALL, ALL, ALL, if k.has_k3 { ALL } else { 0 }, ALL])
    }
}

#[inline(always)]
fn on(pattern: u8, i: usize, im: bool, v: f64) -> O {
    (pattern & part(i, im) != 0).then_some(v)
}

#[inline(always)]
fn mul(a: O, b: O) -> O {
    match (a, b) {
        (Some(x), Some(y)) => Some(x * y),
        _ => None,
    }
}

#[inline(always)]
fn add(a: O, b: O) -> O {
    match (a, b) {
        (Some(x), Some(y)) => Some(x + y),
        (x, None) => x,
        (None, y) => y,
    }
}

#[inline(always)]
fn sub(a: O, b: O) -> O {
    match (a, b) {
        (Some(x), Some(y)) => Some(x - y),
        (x, None) => x,
        (None, Some(y)) => Some(-y),
    }
}

#[inline(always)]
fn neg(a: O) -> O {
    a.map(|x| -x)
}

/// One complex entry as optional parts.
type Z = (O, O);

/// `m rho m^dag` for `rho = [[a, b], [conj b, d]]`: the one-trajectory sandwich's tree, `None`
/// where a result is an exact zero.
#[inline(always)]
fn sandwich(m: &[Z; 4], a: f64, br: f64, bi: f64, d: f64) -> (O, O, O, O) {
    let [m0, m1, m2, m3] = *m;
    let (a, br, bi, d) = (Some(a), Some(br), Some(bi), Some(d));
    let (bcr, bci) = (br, neg(bi));
    let t00 = (
        add(mul(m0.0, a), sub(mul(m1.0, bcr), mul(m1.1, bci))),
        add(mul(m0.1, a), add(mul(m1.0, bci), mul(m1.1, bcr))),
    );
    let t01 = (
        add(sub(mul(m0.0, br), mul(m0.1, bi)), mul(m1.0, d)),
        add(add(mul(m0.0, bi), mul(m0.1, br)), mul(m1.1, d)),
    );
    let t10 = (
        add(mul(m2.0, a), sub(mul(m3.0, bcr), mul(m3.1, bci))),
        add(mul(m2.1, a), add(mul(m3.0, bci), mul(m3.1, bcr))),
    );
    let t11 = (
        add(sub(mul(m2.0, br), mul(m2.1, bi)), mul(m3.0, d)),
        add(add(mul(m2.0, bi), mul(m2.1, br)), mul(m3.1, d)),
    );
    let re = |t: Z, m: Z| sub(mul(t.0, m.0), mul(t.1, neg(m.1)));
    let im = |t: Z, m: Z| add(mul(t.0, neg(m.1)), mul(t.1, m.0));
    (
        add(re(t00, m0), re(t01, m1)),
        add(re(t00, m2), re(t01, m3)),
        add(im(t00, m2), im(t01, m3)),
        add(re(t10, m2), re(t11, m3)),
    )
}

/// One step of every lane under its control `lambda[l]` and record increment `dr[l]`, for a
/// kernel whose parts off in `K0`..`K3` and `CP` are zero (see the module documentation).
#[inline(always)]
pub(super) fn step_lanes<const K0: u8, const K1: u8, const K2: u8, const K3: u8, const CP: u8>(
    k: &QubitKernel,
    s: &mut QubitLanes,
    lambda: &[f64; LANES],
    dr: &[f64; LANES],
) {
    let parts = |m: &Mat2| m.0.map(|z| [z.re, z.im]);
    let (k0, k1, k2, k3, c) = (
        parts(&k.k0),
        parts(&k.k1),
        parts(&k.k2),
        parts(&k.k3),
        parts(&k.c),
    );
    let (dt, sqrt_eta) = (k.dt, k.sqrt_eta);
    let lossy = k.eta < 1.0;
    let w = (1.0 - k.eta) * k.dt;
    let c: [Z; 4] = std::array::from_fn(|i| (on(CP, i, false, c[i][0]), on(CP, i, true, c[i][1])));
    for l in 0..LANES {
        let dy = sqrt_eta * dr[l];
        let x = dy * dy - dt;
        // k0 + k1 lambda + k2 dy (+ k3 (dy^2 - dt)), term by term (Mat2::add_scaled_re).
        let entry = |i: usize, im: bool| {
            let p = usize::from(im);
            let mut v = add(
                on(K0, i, im, k0[i][p]),
                mul(on(K1, i, im, k1[i][p]), Some(lambda[l])),
            );
            v = add(v, mul(on(K2, i, im, k2[i][p]), Some(dy)));
            add(v, mul(on(K3, i, im, k3[i][p]), Some(x)))
        };
        let m: [Z; 4] = std::array::from_fn(|i| (entry(i, false), entry(i, true)));
        let (a, br, bi, d) = (s.r00[l], s.re01[l], s.im01[l], s.r11[l]);
        let (mut r00, mut r01r, mut r01i, mut r11) = sandwich(&m, a, br, bi, d);
        if lossy {
            let (j00, j01r, j01i, j11) = sandwich(&c, a, br, bi, d);
            r00 = add(r00, mul(Some(w), j00));
            r01r = add(r01r, mul(j01r, Some(w)));
            r01i = add(r01i, mul(j01i, Some(w)));
            r11 = add(r11, mul(Some(w), j11));
        }
        let (r00, r01r, r01i, r11) = (
            r00.unwrap_or(0.0),
            r01r.unwrap_or(0.0),
            r01i.unwrap_or(0.0),
            r11.unwrap_or(0.0),
        );
        let inv = 1.0 / (r00 + r11);
        s.r00[l] = r00 * inv;
        s.re01[l] = r01r * inv;
        s.im01[l] = r01i * inv;
        s.r11[l] = r11 * inv;
    }
}
