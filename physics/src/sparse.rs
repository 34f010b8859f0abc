//! Compressed-sparse-row (CSR) complex operators.
//!
//! Every Hamiltonian and jump operator in qloop is sparse (Pauli strings, ladder operators), so
//! the steppers multiply sparse operators into dense density matrices or state vectors. Dense
//! matrices are nalgebra's column-major `DMatrix<Complex64>`.

use nalgebra::{DMatrix, DVector};
use num_complex::Complex64;

/// A square complex matrix in CSR form. Entries are kept sorted by column within each row.
#[derive(Clone, Debug, PartialEq)]
pub struct SparseOp {
    dim: usize,
    row_ptr: Vec<usize>,
    cols: Vec<usize>,
    vals: Vec<Complex64>,
}

impl SparseOp {
    /// The `dim x dim` zero operator.
    pub fn zeros(dim: usize) -> Self {
        Self {
            dim,
            row_ptr: vec![0; dim + 1],
            cols: Vec::new(),
            vals: Vec::new(),
        }
    }

    /// The `dim x dim` identity.
    pub fn identity(dim: usize) -> Self {
        Self::diagonal(&vec![Complex64::new(1.0, 0.0); dim])
    }

    /// A diagonal operator with the given diagonal.
    pub fn diagonal(diag: &[Complex64]) -> Self {
        Self::from_triplets(diag.len(), diag.iter().enumerate().map(|(i, &v)| (i, i, v)))
    }

    /// Builds an operator from `(row, col, value)` triplets; duplicates are summed and exact
    /// zeros dropped. Panics if an index is out of range (a programming error).
    pub fn from_triplets(
        dim: usize,
        triplets: impl IntoIterator<Item = (usize, usize, Complex64)>,
    ) -> Self {
        let mut rows: Vec<Vec<(usize, Complex64)>> = vec![Vec::new(); dim];
        for (r, c, v) in triplets {
            assert!(
                r < dim && c < dim,
                "triplet ({r}, {c}) outside a {dim}x{dim} operator"
            );
            rows[r].push((c, v));
        }
        let mut row_ptr = Vec::with_capacity(dim + 1);
        let mut cols = Vec::new();
        let mut vals = Vec::new();
        row_ptr.push(0);
        for mut row in rows {
            row.sort_by_key(|&(c, _)| c);
            let mut iter = row.into_iter().peekable();
            while let Some((c, mut v)) = iter.next() {
                while let Some(&(c2, v2)) = iter.peek() {
                    if c2 != c {
                        break;
                    }
                    v += v2;
                    iter.next();
                }
                if v != Complex64::new(0.0, 0.0) {
                    cols.push(c);
                    vals.push(v);
                }
            }
            row_ptr.push(cols.len());
        }
        Self {
            dim,
            row_ptr,
            cols,
            vals,
        }
    }

    /// Converts a square dense matrix, keeping its non-zero entries.
    pub fn from_dense(m: &DMatrix<Complex64>) -> Self {
        assert_eq!(m.nrows(), m.ncols(), "operators are square");
        let n = m.nrows();
        Self::from_triplets(
            n,
            (0..n)
                .flat_map(|r| (0..n).map(move |c| (r, c)))
                .map(|(r, c)| (r, c, m[(r, c)])),
        )
    }

    /// The dense matrix of this operator.
    pub fn to_dense(&self) -> DMatrix<Complex64> {
        let mut m = DMatrix::zeros(self.dim, self.dim);
        for (r, c, v) in self.triplets() {
            m[(r, c)] = v;
        }
        m
    }

    /// Hilbert-space dimension.
    pub fn dim(&self) -> usize {
        self.dim
    }

    /// Number of stored entries.
    pub fn nnz(&self) -> usize {
        self.vals.len()
    }

    /// Row `r`'s entries are `row_ptr[r]..row_ptr[r + 1]` of [`SparseOp::cols`] and
    /// [`SparseOp::vals`].
    pub fn row_ptr(&self) -> &[usize] {
        &self.row_ptr
    }

    /// The column of each stored entry, row by row.
    pub fn cols(&self) -> &[usize] {
        &self.cols
    }

    /// The value of each stored entry, row by row.
    pub fn vals(&self) -> &[Complex64] {
        &self.vals
    }

    /// Iterates over the stored `(row, col, value)` entries in row-major order.
    pub fn triplets(&self) -> impl Iterator<Item = (usize, usize, Complex64)> + '_ {
        (0..self.dim).flat_map(move |r| {
            (self.row_ptr[r]..self.row_ptr[r + 1]).map(move |p| (r, self.cols[p], self.vals[p]))
        })
    }

    /// The conjugate transpose.
    pub fn adjoint(&self) -> Self {
        Self::from_triplets(self.dim, self.triplets().map(|(r, c, v)| (c, r, v.conj())))
    }

    /// `s * self`.
    pub fn scaled(&self, s: Complex64) -> Self {
        Self::from_triplets(self.dim, self.triplets().map(|(r, c, v)| (r, c, s * v)))
    }

    /// `self + s * other`.
    pub fn add_scaled(&self, other: &Self, s: Complex64) -> Self {
        assert_eq!(self.dim, other.dim, "operator dimensions differ");
        Self::from_triplets(
            self.dim,
            self.triplets()
                .chain(other.triplets().map(|(r, c, v)| (r, c, s * v))),
        )
    }

    /// The matrix product `self * other`.
    pub fn mul(&self, other: &Self) -> Self {
        assert_eq!(self.dim, other.dim, "operator dimensions differ");
        let mut out = Vec::new();
        for r in 0..self.dim {
            for p in self.row_ptr[r]..self.row_ptr[r + 1] {
                let k = self.cols[p];
                for q in other.row_ptr[k]..other.row_ptr[k + 1] {
                    out.push((r, other.cols[q], self.vals[p] * other.vals[q]));
                }
            }
        }
        Self::from_triplets(self.dim, out)
    }

    /// The Kronecker product `self (x) other` (self acts on the first, slower index).
    pub fn kron(&self, other: &Self) -> Self {
        let d = other.dim;
        let mut out = Vec::with_capacity(self.nnz() * other.nnz());
        for (r1, c1, v1) in self.triplets() {
            for (r2, c2, v2) in other.triplets() {
                out.push((r1 * d + r2, c1 * d + c2, v1 * v2));
            }
        }
        Self::from_triplets(self.dim * d, out)
    }

    /// Largest entry-wise deviation from hermiticity, `max |A_ij - conj(A_ji)|`.
    pub fn hermiticity_error(&self) -> f64 {
        let diff = self.add_scaled(&self.adjoint(), Complex64::new(-1.0, 0.0));
        diff.vals.iter().map(|z| z.norm()).fold(0.0, f64::max)
    }

    /// `out = self * x` for a state vector `x`.
    #[inline]
    pub fn mul_vec_into(&self, x: &[Complex64], out: &mut [Complex64]) {
        debug_assert_eq!(x.len(), self.dim);
        debug_assert_eq!(out.len(), self.dim);
        for (o, w) in out.iter_mut().zip(self.row_ptr.windows(2)) {
            *o = self.row_dot(w[0], w[1], x);
        }
    }

    /// `sum_p vals[p] x[cols[p]]` over the stored entries `start..end` of one row.
    #[inline(always)]
    fn row_dot(&self, start: usize, end: usize, x: &[Complex64]) -> Complex64 {
        let (mut re, mut im) = (0.0, 0.0);
        for (&c, v) in self.cols[start..end].iter().zip(&self.vals[start..end]) {
            let xv = x[c];
            re += v.re * xv.re - v.im * xv.im;
            im += v.re * xv.im + v.im * xv.re;
        }
        Complex64::new(re, im)
    }

    /// `out = self * d` for a dense `dim x dim` matrix `d` (column-major).
    pub fn mul_dense_into(&self, d: &DMatrix<Complex64>, out: &mut DMatrix<Complex64>) {
        let n = self.dim;
        debug_assert_eq!(d.shape(), (n, n));
        debug_assert_eq!(out.shape(), (n, n));
        for (dcol, ocol) in d
            .as_slice()
            .chunks_exact(n)
            .zip(out.as_mut_slice().chunks_exact_mut(n))
        {
            self.mul_vec_into(dcol, ocol);
        }
    }

    /// `out (+)= s * x * self^dag` for a dense `dim x dim` matrix `x` (column-major), written
    /// (`assign`) or added; with `upper_only` just the upper triangle (`i <= j`) of `out` is
    /// touched, for products known to be Hermitian.
    ///
    /// Column `j` of the product is `sum_p conj(S[j, c_p]) x[:, c_p]` over row `j` of `self`: a
    /// few contiguous complex axpys per column, which is what makes this fast for small
    /// systems (unlike per-row dot products with short rows).
    pub fn mul_adjoint_right_into(
        &self,
        x: &DMatrix<Complex64>,
        s: f64,
        assign: bool,
        upper_only: bool,
        out: &mut DMatrix<Complex64>,
    ) {
        let n = self.dim;
        debug_assert_eq!(x.shape(), (n, n));
        debug_assert_eq!(out.shape(), (n, n));
        let xs = x.as_slice();
        for (j, ocol) in out.as_mut_slice().chunks_exact_mut(n).enumerate() {
            let rows = if upper_only { j + 1 } else { n };
            let ocol = &mut ocol[..rows];
            if assign {
                ocol.fill(Complex64::new(0.0, 0.0));
            }
            for p in self.row_ptr[j]..self.row_ptr[j + 1] {
                let w = self.vals[p].conj() * s;
                let c = self.cols[p];
                let xcol = &xs[c * n..c * n + rows];
                for (o, xv) in ocol.iter_mut().zip(xcol) {
                    o.re += w.re * xv.re - w.im * xv.im;
                    o.im += w.re * xv.im + w.im * xv.re;
                }
            }
        }
    }

    /// `<x| self |x>` for a state vector.
    pub fn expect_vec(&self, x: &[Complex64]) -> Complex64 {
        let mut acc = Complex64::new(0.0, 0.0);
        for (xr, w) in x.iter().zip(self.row_ptr.windows(2)) {
            acc += xr.conj() * self.row_dot(w[0], w[1], x);
        }
        acc
    }

    /// `Tr[self * rho]` for a dense matrix.
    pub fn trace_with(&self, rho: &DMatrix<Complex64>) -> Complex64 {
        // Tr[S rho] = sum_r sum_p S[r, c_p] rho[c_p, r]: row r of S against column r of rho.
        let n = self.dim;
        let mut acc = Complex64::new(0.0, 0.0);
        for (col, w) in rho.as_slice().chunks_exact(n).zip(self.row_ptr.windows(2)) {
            acc += self.row_dot(w[0], w[1], col);
        }
        acc
    }

    /// Dense `self * v` for a state vector (allocating; for set-up code).
    pub fn mul_vec(&self, v: &DVector<Complex64>) -> DVector<Complex64> {
        let mut out = DVector::zeros(self.dim);
        self.mul_vec_into(v.as_slice(), out.as_mut_slice());
        out
    }
}

/// A fixed linear combination pattern `sum_t coef_t * op_t` whose coefficients change every
/// step (e.g. the Kraus operator `M(lambda, dy)`), evaluated without allocating.
///
/// All terms are laid on the union sparsity pattern once, each term keeping only its own
/// slots, so `evaluate` costs the terms' entries, not terms x pattern.
#[derive(Clone, Debug)]
pub struct SparseCombination {
    pattern: SparseOp,
    terms: Vec<(Vec<usize>, Vec<Complex64>)>,
}

impl SparseCombination {
    /// Lays `ops` on their union pattern. All operators must share one dimension.
    pub fn new(ops: &[&SparseOp]) -> Self {
        assert!(!ops.is_empty(), "a combination needs at least one operator");
        let dim = ops[0].dim;
        // Union pattern: sum of (|entry| + 1), non-zero wherever any operator is non-zero.
        let union = SparseOp::from_triplets(
            dim,
            ops.iter().flat_map(|op| {
                op.triplets()
                    .map(|(r, c, v)| (r, c, Complex64::new(v.norm() + 1.0, 0.0)))
            }),
        );
        let terms = ops
            .iter()
            .map(|op| {
                assert_eq!(op.dim, dim, "operator dimensions differ");
                op.triplets()
                    .map(|(r, c, v)| {
                        let start = union.row_ptr[r];
                        let slot = union.cols[start..union.row_ptr[r + 1]]
                            .binary_search(&c)
                            .expect("union pattern contains every entry");
                        (start + slot, v)
                    })
                    .unzip()
            })
            .collect();
        Self {
            pattern: union,
            terms,
        }
    }

    /// The union pattern (its values are those of the last [`SparseCombination::evaluate`]).
    pub fn pattern(&self) -> &SparseOp {
        &self.pattern
    }

    /// Each term's `(slots, values)`: the pattern entries it touches and its values there.
    pub fn terms(&self) -> &[(Vec<usize>, Vec<Complex64>)] {
        &self.terms
    }

    /// Writes `sum_t coefs[t] * op_t` into the pattern and returns it.
    #[inline]
    pub fn evaluate(&mut self, coefs: &[Complex64]) -> &SparseOp {
        debug_assert_eq!(coefs.len(), self.terms.len());
        let vals = &mut self.pattern.vals;
        vals.fill(Complex64::new(0.0, 0.0));
        for (c, (slots, tv)) in coefs.iter().zip(&self.terms) {
            if *c == Complex64::new(0.0, 0.0) {
                continue;
            }
            for (&slot, v) in slots.iter().zip(tv) {
                vals[slot] += c * v;
            }
        }
        &self.pattern
    }
}

/// Writes the conjugate transpose of the square matrix `src` into `dst`.
pub fn adjoint_into(src: &DMatrix<Complex64>, dst: &mut DMatrix<Complex64>) {
    let n = src.nrows();
    let s = src.as_slice();
    let d = dst.as_mut_slice();
    for j in 0..n {
        for i in 0..n {
            d[i * n + j] = s[j * n + i].conj();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn c(re: f64, im: f64) -> Complex64 {
        Complex64::new(re, im)
    }

    fn random_dense(n: usize, seed: u64) -> DMatrix<Complex64> {
        // A small deterministic pseudo-random generator: enough for algebra checks.
        let mut s = seed
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        let mut next = || {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((s >> 11) as f64 / (1u64 << 53) as f64) - 0.5
        };
        DMatrix::from_fn(n, n, |_, _| {
            if next() > 0.1 {
                c(0.0, 0.0)
            } else {
                c(next(), next())
            }
        })
    }

    #[test]
    fn sparse_products_match_dense() {
        let a = random_dense(7, 1);
        let b = random_dense(7, 2);
        let sa = SparseOp::from_dense(&a);
        let sb = SparseOp::from_dense(&b);
        assert!((sa.mul(&sb).to_dense() - &a * &b).norm() < 1e-14);
        assert!((sa.adjoint().to_dense() - a.adjoint()).norm() < 1e-15);
        assert!(
            (sa.add_scaled(&sb, c(0.5, -2.0)).to_dense() - (&a + &b * c(0.5, -2.0))).norm() < 1e-14
        );
        let mut out = DMatrix::zeros(7, 7);
        sa.mul_dense_into(&b, &mut out);
        assert!((out - &a * &b).norm() < 1e-14);
        let tr = sa.trace_with(&b);
        assert!((tr - (&a * &b).trace()).norm() < 1e-14);
        let k = SparseOp::from_dense(&random_dense(3, 3));
        let kd = k.to_dense().kronecker(&a);
        assert!((k.kron(&sa).to_dense() - kd).norm() < 1e-14);
    }

    #[test]
    fn combination_evaluates_linear_sum() {
        let a = SparseOp::from_dense(&random_dense(6, 4));
        let b = SparseOp::from_dense(&random_dense(6, 5));
        let i = SparseOp::identity(6);
        let mut combo = SparseCombination::new(&[&a, &b, &i]);
        let coefs = [c(1.5, 0.0), c(0.0, -0.25), c(2.0, 1.0)];
        let got = combo.evaluate(&coefs).to_dense();
        let want = a.to_dense() * coefs[0] + b.to_dense() * coefs[1] + i.to_dense() * coefs[2];
        assert!((got - want).norm() < 1e-14);
    }

    #[test]
    fn right_adjoint_product_matches_dense() {
        let a = SparseOp::from_dense(&random_dense(6, 7));
        let b = random_dense(6, 8);
        let mut full = DMatrix::zeros(6, 6);
        a.mul_adjoint_right_into(&b, 1.0, true, false, &mut full);
        assert!((&full - &b * a.to_dense().adjoint()).norm() < 1e-13);
        let mut out = DMatrix::from_element(6, 6, c(9.0, 9.0));
        a.mul_adjoint_right_into(&b, 2.0, true, true, &mut out);
        a.mul_adjoint_right_into(&b, 0.5, false, true, &mut out);
        let want = (&b * a.to_dense().adjoint()) * c(2.5, 0.0);
        for j in 0..6 {
            for i in 0..6 {
                let expected = if i <= j { want[(i, j)] } else { c(9.0, 9.0) };
                assert!((out[(i, j)] - expected).norm() < 1e-13);
            }
        }
    }

    #[test]
    fn adjoint_into_matches_nalgebra() {
        let a = random_dense(5, 9);
        let mut d = DMatrix::zeros(5, 5);
        adjoint_into(&a, &mut d);
        assert_eq!(d, a.adjoint());
    }
}
