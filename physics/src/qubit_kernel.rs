//! Heap-free fixed-size fast path for one qubit with one measurement channel.
//!
//! The same update equations as [`crate::stepper`], written out on 2x2 matrices (row-major
//! `[a00, a01, a10, a11]`) so a trajectory step costs a few dozen flops and no allocation.

use crate::sparse::SparseOp;
use num_complex::Complex64;

type C = Complex64;
const ZERO: C = C::new(0.0, 0.0);
const ONE: C = C::new(1.0, 0.0);

/// A 2x2 complex matrix, row-major.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Mat2(pub [C; 4]);

impl Mat2 {
    /// The identity.
    pub const IDENTITY: Mat2 = Mat2([ONE, ZERO, ZERO, ONE]);

    /// Reads a 2x2 sparse operator.
    pub fn from_sparse(op: &SparseOp) -> Mat2 {
        assert_eq!(op.dim(), 2, "Mat2 needs a 2x2 operator");
        let mut m = [ZERO; 4];
        for (r, c, v) in op.triplets() {
            m[2 * r + c] = v;
        }
        Mat2(m)
    }

    /// Matrix product `self * b`.
    #[inline(always)]
    pub fn mul(&self, b: &Mat2) -> Mat2 {
        let [a0, a1, a2, a3] = self.0;
        let [b0, b1, b2, b3] = b.0;
        Mat2([
            a0 * b0 + a1 * b2,
            a0 * b1 + a1 * b3,
            a2 * b0 + a3 * b2,
            a2 * b1 + a3 * b3,
        ])
    }

    /// `self * b^dag`.
    #[inline(always)]
    pub fn mul_adjoint(&self, b: &Mat2) -> Mat2 {
        self.mul(&b.adjoint())
    }

    /// Conjugate transpose.
    #[inline(always)]
    pub fn adjoint(&self) -> Mat2 {
        let [a0, a1, a2, a3] = self.0;
        Mat2([a0.conj(), a2.conj(), a1.conj(), a3.conj()])
    }

    /// `self + s * b`.
    #[inline(always)]
    pub fn add_scaled(&self, b: &Mat2, s: C) -> Mat2 {
        let mut out = self.0;
        for (o, bv) in out.iter_mut().zip(b.0) {
            *o += s * bv;
        }
        Mat2(out)
    }

    /// `self + s * b` for a real scalar.
    #[inline(always)]
    pub fn add_scaled_re(&self, b: &Mat2, s: f64) -> Mat2 {
        let mut out = self.0;
        for (o, bv) in out.iter_mut().zip(b.0) {
            *o += bv * s;
        }
        Mat2(out)
    }

    /// Trace.
    #[inline(always)]
    pub fn trace(&self) -> C {
        self.0[0] + self.0[3]
    }
}

/// Precomputed operators of one qubit with one channel `c` of efficiency `eta` at step `dt`.
#[derive(Clone, Debug)]
pub struct QubitKernel {
    pub(crate) dt: f64,
    pub(crate) eta: f64,
    pub(crate) sqrt_eta: f64,
    pub(crate) c: Mat2,
    record: Mat2,
    // Rouchon-Ralph: M = k0 + lambda k1 + dy k2 + (dy^2 - dt) k3.
    pub(crate) k0: Mat2,
    pub(crate) k1: Mat2,
    pub(crate) k2: Mat2,
    pub(crate) k3: Mat2,
    /// Whether `c^2 != 0` (it vanishes for `sigma_-`, saving work on the critical path).
    pub(crate) has_k3: bool,
    // Euler: G = g0 + lambda g1 with G = -iH - c^dag c / 2.
    g0: Mat2,
    g1: Mat2,
}

impl QubitKernel {
    /// Builds the kernel for `H(lambda) = h0 + lambda h1` and channel `(c, eta)`.
    pub fn new(h0: &SparseOp, h1: &SparseOp, c: &SparseOp, eta: f64, dt: f64) -> Self {
        let minus_i = C::new(0.0, -1.0);
        let h0 = Mat2::from_sparse(h0);
        let h1 = Mat2::from_sparse(h1);
        let c = Mat2::from_sparse(c);
        let cdc = c.adjoint().mul(&c);
        let g0 = Mat2([ZERO; 4])
            .add_scaled(&h0, minus_i)
            .add_scaled_re(&cdc, -0.5);
        let g1 = Mat2([ZERO; 4]).add_scaled(&h1, minus_i);
        Self {
            dt,
            eta,
            sqrt_eta: eta.sqrt(),
            record: c.add_scaled_re(&c.adjoint(), 1.0),
            k0: Mat2::IDENTITY.add_scaled_re(&g0, dt),
            k1: Mat2([ZERO; 4]).add_scaled_re(&g1, dt),
            k2: Mat2([ZERO; 4]).add_scaled_re(&c, eta.sqrt()),
            k3: Mat2([ZERO; 4]).add_scaled_re(&c.mul(&c), eta / 2.0),
            has_k3: c.mul(&c).0.iter().any(|z| *z != ZERO),
            g0,
            g1,
            c,
        }
    }

    /// `Tr[(c + c^dag) rho]`, the mean of `dr / dt`, for a Hermitian `rho`.
    #[inline(always)]
    pub fn record_mean(&self, rho: &Mat2) -> f64 {
        let r = &self.record.0;
        // Tr[R rho] = R00 rho00 + R11 rho11 + 2 Re(R01 rho10), R and rho Hermitian.
        r[0].re * rho.0[0].re + r[3].re * rho.0[3].re + 2.0 * (r[1] * rho.0[2]).re
    }

    /// One Rouchon-Ralph step (see [`crate::stepper::Scheme::Rouchon`]).
    #[inline]
    pub fn rouchon(&self, rho: &Mat2, lambda: f64, dr: f64) -> Mat2 {
        let dy = self.sqrt_eta * dr;
        let mut m = self
            .k0
            .add_scaled_re(&self.k1, lambda)
            .add_scaled_re(&self.k2, dy);
        if self.has_k3 {
            m = m.add_scaled_re(&self.k3, dy * dy - self.dt);
        }
        let (mut r00, mut r01, mut r11) = sandwich(&m, rho);
        if self.eta < 1.0 {
            let (j00, j01, j11) = sandwich(&self.c, rho);
            let w = (1.0 - self.eta) * self.dt;
            r00 += w * j00;
            r01 += j01 * w;
            r11 += w * j11;
        }
        let inv = 1.0 / (r00 + r11);
        hermitian(r00 * inv, r01 * inv, r11 * inv)
    }

    /// One Euler-Maruyama step (see [`crate::stepper::Scheme::Euler`]).
    #[inline]
    pub fn euler(&self, rho: &Mat2, lambda: f64, dr: f64) -> Mat2 {
        let mean = self.record_mean(rho);
        let dw = self.sqrt_eta * (dr - mean * self.dt);
        let a = self.sqrt_eta * dw;
        let y = Mat2([
            C::new(0.5 * (1.0 - a * mean), 0.0),
            ZERO,
            ZERO,
            C::new(0.5 * (1.0 - a * mean), 0.0),
        ])
        .add_scaled_re(&self.g0, self.dt)
        .add_scaled_re(&self.g1, self.dt * lambda)
        .add_scaled_re(&self.c, a);
        // rho' = Y rho + (Y rho)^dag + dt c rho c^dag.
        let t = mul_hermitian(&y, rho);
        let (j00, j01, j11) = sandwich(&self.c, rho);
        hermitian(
            2.0 * t.0[0].re + self.dt * j00,
            t.0[1] + t.0[2].conj() + j01 * self.dt,
            2.0 * t.0[3].re + self.dt * j11,
        )
    }
}

/// `m * rho` for a Hermitian `rho = [[a, b], [conj b, d]]` with real `a`, `d`.
#[inline(always)]
fn mul_hermitian(m: &Mat2, rho: &Mat2) -> Mat2 {
    let (a, b, d) = (rho.0[0].re, rho.0[1], rho.0[3].re);
    let bc = b.conj();
    let [m0, m1, m2, m3] = m.0;
    Mat2([
        m0 * a + m1 * bc,
        m0 * b + m1 * d,
        m2 * a + m3 * bc,
        m2 * b + m3 * d,
    ])
}

/// The independent entries `(r00, r01, r11)` of the Hermitian `m rho m^dag`.
#[inline(always)]
fn sandwich(m: &Mat2, rho: &Mat2) -> (f64, C, f64) {
    let [t00, t01, t10, t11] = mul_hermitian(m, rho).0;
    let [m0, m1, m2, m3] = m.0;
    let r00 = (t00 * m0.conj() + t01 * m1.conj()).re;
    let r01 = t00 * m2.conj() + t01 * m3.conj();
    let r11 = (t10 * m2.conj() + t11 * m3.conj()).re;
    (r00, r01, r11)
}

/// The Hermitian matrix `[[r00, r01], [conj r01, r11]]`.
#[inline(always)]
fn hermitian(r00: f64, r01: C, r11: f64) -> Mat2 {
    Mat2([C::new(r00, 0.0), r01, r01.conj(), C::new(r11, 0.0)])
}
