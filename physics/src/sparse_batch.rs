//! Trajectories of any model batched across SIMD lanes: [`LANES`] density matrices or state
//! vectors stored as a structure of arrays ([`StateLanes`]), stepped together by the Rouchon
//! map, the stochastic Schroedinger equation or its split form, `sse-split` ([`SparseBatch`];
//! the split kernel's lanes in `split.rs`).
//!
//! The step of one trajectory of the cavity (dimension 12) or the Ising chain (dimension 256)
//! is a few thousand complex multiply-adds of the sparse Kraus operator into the state, one
//! trajectory at a time. Here every entry of the state holds [`LANES`] trajectories side by
//! side, so each multiply-add runs on whole vectors (AVX2 where the CPU has it, chosen at run
//! time), and the Kraus operator's entries that do not depend on the lane's control or record
//! (the Hamiltonian's off-diagonal part, typically) are evaluated once, not per lane.
//!
//! The arithmetic of every lane is exactly that of the one-trajectory sparse kernel of
//! [`crate::Stepper`]: the combination `M = sum_t coef_t op_t` term by term in the same order,
//! the same products `rho M^dag`, `(rho M^dag)^dag M^dag` and jump sandwiches, the same trace,
//! normalisation and nalgebra's unrolled norm for state vectors, and no fused multiply-add, so
//! a batched trajectory is bit-identical to the same trajectory stepped alone
//! (`physics/tests/sparse_batch.rs`).

// Lane loops index several arrays by the lane, the form the vectoriser turns into whole-vector
// instructions.
#![allow(clippy::needless_range_loop)]

mod split;
pub(crate) use split::SplitLanes;

use crate::error::{PhysicsError, Result};
use crate::qubit_batch::{LANES, avx2};
use crate::sparse::{SparseCombination, SparseOp};
use crate::state::State;
use crate::stepper::Scheme;
use nalgebra::{DMatrix, DVector};
use num_complex::Complex64;

type C = Complex64;
type L = [f64; LANES];

/// One complex number per lane.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Lanes {
    /// Real parts.
    pub re: L,
    /// Imaginary parts.
    pub im: L,
}

impl Lanes {
    const ZERO: Self = Self {
        re: [0.0; LANES],
        im: [0.0; LANES],
    };

    fn splat(z: C) -> Self {
        Self {
            re: [z.re; LANES],
            im: [z.im; LANES],
        }
    }

    fn lane(&self, l: usize) -> C {
        C::new(self.re[l], self.im[l])
    }

    /// `self += w x` on every lane, as the sparse kernels accumulate
    /// (`re += w.re x.re - w.im x.im`, `im += w.re x.im + w.im x.re`).
    #[inline(always)]
    fn add_product(&mut self, w: &Lanes, x: &Lanes) {
        for l in 0..LANES {
            self.re[l] += w.re[l] * x.re[l] - w.im[l] * x.im[l];
            self.im[l] += w.re[l] * x.im[l] + w.im[l] * x.re[l];
        }
    }

    /// `self += conj(x) y` on every lane, num-complex's product of `conj(x)` and `y` added.
    #[inline(always)]
    fn add_conj_product(&mut self, x: &Lanes, y: &Lanes) {
        for l in 0..LANES {
            let (ar, ai) = (x.re[l], -x.im[l]);
            self.re[l] += ar * y.re[l] - ai * y.im[l];
            self.im[l] += ar * y.im[l] + ai * y.re[l];
        }
    }

    #[inline(always)]
    fn add(&mut self, other: &Lanes) {
        for l in 0..LANES {
            self.re[l] += other.re[l];
            self.im[l] += other.im[l];
        }
    }
}

/// Whether the states are density matrices or state vectors.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Kind {
    Density,
    Pure,
}

/// [`LANES`] states of one dimension `n`, entry by entry: a density matrix's `n^2` entries
/// column-major (as nalgebra stores them), or a state vector's `n` amplitudes.
#[derive(Clone, Debug, PartialEq)]
pub struct StateLanes {
    kind: Kind,
    n: usize,
    entries: Vec<Lanes>,
}

impl StateLanes {
    /// Every lane in `state`.
    pub fn splat(state: &State) -> Self {
        let (kind, n, values) = match state {
            State::Density(m) => (Kind::Density, m.nrows(), m.as_slice()),
            State::Pure(v) => (Kind::Pure, v.len(), v.as_slice()),
        };
        Self {
            kind,
            n,
            entries: values.iter().map(|&z| Lanes::splat(z)).collect(),
        }
    }

    /// Puts lane `l` in `state`, which must be of this block's kind and dimension.
    pub fn set(&mut self, l: usize, state: &State) -> Result<()> {
        let values = match (self.kind, state) {
            (Kind::Density, State::Density(m)) => m.as_slice(),
            (Kind::Pure, State::Pure(v)) => v.as_slice(),
            _ => {
                return Err(PhysicsError::StateKind {
                    scheme: self.scheme_name(),
                    kind: state.kind(),
                });
            }
        };
        if values.len() != self.entries.len() {
            return Err(PhysicsError::DimensionMismatch {
                expected: self.n,
                got: state.dim(),
            });
        }
        for (e, z) in self.entries.iter_mut().zip(values) {
            e.re[l] = z.re;
            e.im[l] = z.im;
        }
        Ok(())
    }

    /// Lane `l` as a state.
    pub fn lane(&self, l: usize) -> State {
        let values = self.entries.iter().map(|e| e.lane(l));
        match self.kind {
            Kind::Density => State::Density(DMatrix::from_iterator(self.n, self.n, values)),
            Kind::Pure => State::Pure(DVector::from_iterator(self.n, values)),
        }
    }

    /// The Hilbert-space dimension.
    pub fn dim(&self) -> usize {
        self.n
    }

    fn scheme_name(&self) -> &'static str {
        match self.kind {
            Kind::Density => "rouchon",
            Kind::Pure => "sse",
        }
    }
}

/// Where a pattern entry's value lives: the same on every lane (touched only by the constant
/// first term; kept by which of its parts are exactly zero) or per lane.
///
/// A product with an exactly zero factor is `+0` or `-0`, and adding either to an accumulator
/// that started from `+0` changes no bit (such an accumulator is never `-0`), so a purely real
/// or purely imaginary shared value skips its zero half with no change to any result.
#[derive(Clone, Copy, Debug)]
enum Slot {
    Real(f64),
    Imag(f64),
    Complex(C),
    Lane(usize),
}

impl Slot {
    fn shared(v: C) -> Self {
        match (v.re == 0.0, v.im == 0.0) {
            (_, true) => Slot::Real(v.re),
            (true, false) => Slot::Imag(v.im),
            (false, false) => Slot::Complex(v),
        }
    }
}

/// A sparse operator's entries row by row, each a shared value or a lane-varying one, with
/// each row cut into runs of entries of one kind (so that a row's sum dispatches per run, not
/// per entry).
#[derive(Clone, Debug)]
struct LaneOp {
    row_ptr: Vec<usize>,
    cols: Vec<usize>,
    slots: Vec<Slot>,
    /// The real or imaginary value of a purely real or imaginary entry (else 0).
    parts: Vec<f64>,
    /// `(start, end)` of each run of one kind, row by row.
    runs: Vec<(usize, usize)>,
    /// Row `r`'s runs are `runs[row_runs[r]..row_runs[r + 1]]`.
    row_runs: Vec<usize>,
}

impl LaneOp {
    fn new(row_ptr: Vec<usize>, cols: Vec<usize>, slots: Vec<Slot>) -> Self {
        let kind = |s: &Slot| std::mem::discriminant(s);
        let mut runs = Vec::new();
        let mut row_runs = vec![0];
        for w in row_ptr.windows(2) {
            let mut start = w[0];
            for p in w[0]..w[1] {
                if p + 1 == w[1] || kind(&slots[p + 1]) != kind(&slots[start]) {
                    runs.push((start, p + 1));
                    start = p + 1;
                }
            }
            row_runs.push(runs.len());
        }
        let parts = slots
            .iter()
            .map(|s| match s {
                Slot::Real(v) | Slot::Imag(v) => *v,
                _ => 0.0,
            })
            .collect();
        Self {
            row_ptr,
            cols,
            slots,
            parts,
            runs,
            row_runs,
        }
    }
}

/// `o += w x` for a weight of one [`Slot`]'s kind (the weight of a lane slot given per lane).
#[inline(always)]
fn add_weighted(o: &mut Lanes, w: Slot, lane_w: &Lanes, x: &Lanes) {
    add_weighted_to::<false>(o, w, lane_w, x);
}

/// `o += w x`, or with `CONJ` `o += w conj(x)` written as the one-trajectory kernel's
/// `o += w a` with `a = conj(x)` copied out comes to, bit for bit: `w.im * (-x.im)` is
/// `-(w.im * x.im)` exactly, and `p - (-q)` is `p + q`, `(-p) + q` is `q - p` in IEEE
/// arithmetic.
#[inline(always)]
fn add_weighted_to<const CONJ: bool>(o: &mut Lanes, w: Slot, lane_w: &Lanes, x: &Lanes) {
    match w {
        Slot::Real(wr) => {
            for l in 0..LANES {
                o.re[l] += wr * x.re[l];
            }
            for l in 0..LANES {
                if CONJ {
                    o.im[l] -= wr * x.im[l];
                } else {
                    o.im[l] += wr * x.im[l];
                }
            }
        }
        Slot::Imag(wi) => {
            for l in 0..LANES {
                if CONJ {
                    o.re[l] += wi * x.im[l];
                } else {
                    o.re[l] -= wi * x.im[l];
                }
            }
            for l in 0..LANES {
                o.im[l] += wi * x.re[l];
            }
        }
        Slot::Complex(z) => add_product_to::<CONJ>(o, &Lanes::splat(z), x),
        Slot::Lane(_) => add_product_to::<CONJ>(o, lane_w, x),
    }
}

/// `o += w x` (or `w conj(x)`, see [`add_weighted_to`]) with per-lane `w`.
#[inline(always)]
fn add_product_to<const CONJ: bool>(o: &mut Lanes, w: &Lanes, x: &Lanes) {
    if CONJ {
        for l in 0..LANES {
            o.re[l] += w.re[l] * x.re[l] + w.im[l] * x.im[l];
        }
        for l in 0..LANES {
            o.im[l] += w.im[l] * x.re[l] - w.re[l] * x.im[l];
        }
    } else {
        o.add_product(w, x);
    }
}

impl LaneOp {
    /// `op` with every entry shared.
    fn shared(op: &SparseOp) -> Self {
        Self::new(
            op.row_ptr().to_vec(),
            op.cols().to_vec(),
            op.vals().iter().map(|&v| Slot::shared(v)).collect(),
        )
    }

    /// `w = conj(v) * s` of entry `p` (num-complex's conjugate, then the real scaling), as a
    /// slot kind and, for a lane slot, its lanes.
    #[inline(always)]
    fn conj_scaled(&self, p: usize, lane_vals: &[Lanes], s: f64) -> (Slot, Lanes) {
        match self.slots[p] {
            Slot::Real(v) => (Slot::Real(v * s), Lanes::ZERO),
            Slot::Imag(v) => (Slot::Imag(-v * s), Lanes::ZERO),
            Slot::Complex(v) => (Slot::Complex(v.conj() * s), Lanes::ZERO),
            Slot::Lane(i) => {
                let v = &lane_vals[i];
                let mut w = Lanes::ZERO;
                for l in 0..LANES {
                    w.re[l] = v.re[l] * s;
                }
                for l in 0..LANES {
                    w.im[l] = -v.im[l] * s;
                }
                (Slot::Lane(i), w)
            }
        }
    }

    /// `sum_p v_p x[cols_p]` over row `r` (the sparse kernel's `row_dot`), per lane.
    #[inline(always)]
    fn row_dot(&self, r: usize, x: &[Lanes], lane_vals: &[Lanes]) -> Lanes {
        let mut acc = Lanes::ZERO;
        for p in self.row_ptr[r]..self.row_ptr[r + 1] {
            self.add_entry(&mut acc, p, x, lane_vals);
        }
        acc
    }

    /// `acc += v_p x[cols_p]` for entry `p`, whatever its kind.
    #[inline(always)]
    fn add_entry(&self, acc: &mut Lanes, p: usize, x: &[Lanes], lane_vals: &[Lanes]) {
        let slot = self.slots[p];
        let v = match slot {
            Slot::Lane(i) => lane_vals[i],
            _ => Lanes::ZERO,
        };
        add_weighted(acc, slot, &v, &x[self.cols[p]]);
    }

    /// [`LaneOp::row_dot`] run by run: the same sum, dispatching on the kind once per run
    /// (for long rows of one kind, the chain's Kraus operator).
    #[inline(always)]
    fn row_dot_by_runs(&self, r: usize, x: &[Lanes], lane_vals: &[Lanes]) -> Lanes {
        let mut acc = Lanes::ZERO;
        for &(start, end) in &self.runs[self.row_runs[r]..self.row_runs[r + 1]] {
            let entries = start..end;
            match self.slots[start] {
                Slot::Real(_) => {
                    for p in entries {
                        add_weighted(
                            &mut acc,
                            Slot::Real(self.parts[p]),
                            &Lanes::ZERO,
                            &x[self.cols[p]],
                        );
                    }
                }
                Slot::Imag(_) => {
                    for p in entries {
                        add_weighted(
                            &mut acc,
                            Slot::Imag(self.parts[p]),
                            &Lanes::ZERO,
                            &x[self.cols[p]],
                        );
                    }
                }
                _ => {
                    for p in entries {
                        self.add_entry(&mut acc, p, x, lane_vals);
                    }
                }
            }
        }
        acc
    }

    /// `out (+)= s x self^dag` on the lanes of `n x n` column-major matrices, written
    /// (`assign`) or added, all of it or its upper triangle: [`SparseOp::mul_adjoint_right_into`].
    #[inline(always)]
    #[allow(clippy::too_many_arguments)]
    fn mul_adjoint_right<const ADJOINT: bool>(
        &self,
        n: usize,
        x: &[Lanes],
        lane_vals: &[Lanes],
        s: f64,
        assign: bool,
        upper_only: bool,
        out: &mut [Lanes],
    ) {
        // Element (i, c) of x, or (conjugated in the product) of x^dag when `ADJOINT`.
        let index = |i: usize, c: usize| if ADJOINT { i * n + c } else { c * n + i };
        for (j, ocol) in out.chunks_exact_mut(n).enumerate() {
            let rows = if upper_only { j + 1 } else { n };
            let ocol = &mut ocol[..rows];
            let (start, end) = (self.row_ptr[j], self.row_ptr[j + 1]);
            if assign && start == end {
                ocol.iter_mut().for_each(|o| *o = Lanes::ZERO);
            }
            for p in start..end {
                let (slot, w) = self.conj_scaled(p, lane_vals, s);
                let c = self.cols[p];
                // The first product of an assigned column is added to a zero element.
                let first = assign && p == start;
                for (i, o) in ocol.iter_mut().enumerate() {
                    if first {
                        *o = Lanes::ZERO;
                    }
                    add_weighted_to::<ADJOINT>(o, slot, &w, &x[index(i, c)]);
                }
            }
        }
    }

    /// `Re Tr[op rho]` per lane: row `r` against column `r` of `rho`, rows summed from zero
    /// ([`SparseOp::trace_with`]).
    #[inline(always)]
    fn trace_with_re(&self, n: usize, rho: &[Lanes], lane_vals: &[Lanes]) -> L {
        let mut acc = Lanes::ZERO;
        for (r, col) in rho.chunks_exact(n).enumerate() {
            acc.add(&self.row_dot(r, col, lane_vals));
        }
        acc.re
    }

    /// `Re <x| op |x>` per lane ([`SparseOp::expect_vec`]).
    #[inline(always)]
    fn expect_vec_re(&self, x: &[Lanes], lane_vals: &[Lanes]) -> L {
        let mut acc = Lanes::ZERO;
        for (r, xr) in x.iter().enumerate() {
            let d = self.row_dot(r, x, lane_vals);
            acc.add_conj_product(xr, &d);
        }
        acc.re
    }

    /// `Re <op>` of every lane of `s`.
    #[inline(always)]
    fn expect_re(&self, s: &StateLanes) -> L {
        match s.kind {
            Kind::Density => self.trace_with_re(s.n, &s.entries, &[]),
            Kind::Pure => self.expect_vec_re(&s.entries, &[]),
        }
    }
}

/// `sum_i conj(x_i) y_i` per lane, as nalgebra's `dotc` sums a dynamic vector: eight
/// accumulators over blocks of eight, combined pairwise, then the tail.
#[inline(always)]
fn dotc(x: &[Lanes], y: &[Lanes]) -> Lanes {
    let mut res = Lanes::ZERO;
    let mut acc = [Lanes::ZERO; 8];
    let mut i = 0;
    while x.len() - i >= 8 {
        for (k, a) in acc.iter_mut().enumerate() {
            a.add_conj_product(&x[i + k], &y[i + k]);
        }
        i += 8;
    }
    for k in 0..4 {
        let mut pair = acc[k];
        pair.add(&acc[k + 4]);
        res.add(&pair);
    }
    for k in i..x.len() {
        res.add_conj_product(&x[k], &y[k]);
    }
    res
}

/// A combination `sum_t coef_t op_t` (its first term's coefficient the constant 1) on the
/// lanes: its pattern's entries as slots, shared where only the first term touches them (with
/// the value `evaluate` writes there, `0 + 1 * v` in num-complex's order), else the index of
/// their lane values; the first term's and each later term's entries on the lane slots.
#[derive(Clone, Debug)]
struct LaneCombination {
    op: LaneOp,
    first: Vec<(usize, C)>,
    terms: Vec<Vec<(usize, C)>>,
    /// The number of lane-varying slots.
    count: usize,
}

impl LaneCombination {
    fn new(combo: &SparseCombination) -> Self {
        let pattern = combo.pattern();
        let terms = combo.terms();
        // A slot is lane-varying when a term other than the constant first one touches it.
        let mut varying: Vec<Option<usize>> = vec![None; pattern.nnz()];
        let mut count = 0;
        for (slots, _) in &terms[1..] {
            for &slot in slots {
                if varying[slot].is_none() {
                    varying[slot] = Some(count);
                    count += 1;
                }
            }
        }
        let mut shared = vec![C::new(0.0, 0.0); pattern.nnz()];
        let mut first = Vec::new();
        let one = C::new(1.0, 0.0);
        for (&slot, &v) in terms[0].0.iter().zip(&terms[0].1) {
            match varying[slot] {
                Some(i) => first.push((i, v)),
                None => shared[slot] += one * v,
            }
        }
        let op = LaneOp::new(
            pattern.row_ptr().to_vec(),
            pattern.cols().to_vec(),
            (0..pattern.nnz())
                .map(|p| match varying[p] {
                    Some(i) => Slot::Lane(i),
                    None => Slot::shared(shared[p]),
                })
                .collect(),
        );
        let terms = terms[1..]
            .iter()
            .map(|(slots, vals)| {
                slots
                    .iter()
                    .zip(vals)
                    .map(|(&s, &v)| (varying[s].expect("varying slot"), v))
                    .collect()
            })
            .collect();
        Self {
            op,
            first,
            terms,
            count,
        }
    }

    /// The lane-varying entries `lane_vals` of `sum_t coef_t op_t` (`coefs[t][l]`, real),
    /// term by term from zero, a term with a zero coefficient skipped on its lane
    /// ([`SparseCombination::evaluate`]; the coefficients' zero imaginary parts enter the
    /// products as there).
    #[inline(always)]
    fn evaluate(&self, coefs: &[L], lane_vals: &mut [Lanes]) {
        lane_vals.fill(Lanes::ZERO);
        let one = C::new(1.0, 0.0);
        for &(i, v) in &self.first {
            let w = one * v;
            let e = &mut lane_vals[i];
            for l in 0..LANES {
                e.re[l] += w.re;
                e.im[l] += w.im;
            }
        }
        for (t, entries) in self.terms.iter().enumerate() {
            let c = coefs[t + 1];
            let live: [bool; LANES] = std::array::from_fn(|l| c[l] != 0.0);
            if live.iter().all(|&x| x) {
                for &(i, v) in entries {
                    let e = &mut lane_vals[i];
                    for l in 0..LANES {
                        e.re[l] += c[l] * v.re - 0.0 * v.im;
                    }
                    for l in 0..LANES {
                        e.im[l] += c[l] * v.im + 0.0 * v.re;
                    }
                }
            } else if live.iter().any(|&x| x) {
                for &(i, v) in entries {
                    let e = &mut lane_vals[i];
                    for l in (0..LANES).filter(|&l| live[l]) {
                        e.re[l] += c[l] * v.re - 0.0 * v.im;
                        e.im[l] += c[l] * v.im + 0.0 * v.re;
                    }
                }
            }
        }
    }
}

/// The stepper of one model on blocks of [`LANES`] trajectories (see the module
/// documentation): the Rouchon map on density matrices or the SSE on state vectors, with the
/// record means of its channels. It holds its scratch, so each worker clones its own.
#[derive(Clone, Debug)]
pub struct SparseBatch {
    scheme: Scheme,
    dt: f64,
    n: usize,
    etas: Vec<f64>,
    sqrt_etas: Vec<f64>,
    records: Vec<LaneOp>,
    kernel: BatchKernel,
    simd: bool,
}

/// What steps a batch's lanes: the Kraus operator (Rouchon, SSE) or the split SSE's kernel.
#[derive(Clone, Debug)]
enum BatchKernel {
    Kraus(KrausLanes),
    Split(SplitLanes),
}

/// The Kraus operator `M` of the Rouchon map and the SSE on the lanes, with the channels'
/// jumps, the unmeasured dissipators and the scratch of a step.
#[derive(Clone, Debug)]
struct KrausLanes {
    jumps: Vec<LaneOp>,
    /// The unmeasured dissipators `L`: `L rho L^dag dt` after the channels' jump terms.
    dissipators: Vec<LaneOp>,
    /// `M`'s combination on its pattern.
    kraus: LaneCombination,
    lane_vals: Vec<Lanes>,
    coefs: Vec<L>,
    b: Vec<Lanes>,
    out: Vec<Lanes>,
}

impl SparseBatch {
    /// The batch of a stepper's sparse kernel: `combo` the Kraus operator's combination (its
    /// first term has the constant coefficient 1), `jumps` the channels' operators with their
    /// efficiencies `etas`, `records` their record operators `c + c^dag`, `dissipators` the
    /// unmeasured ones (density matrices only). Of the Kraus schemes only Rouchon and the SSE
    /// have one (the split SSE's is [`SparseBatch::split`]).
    pub(crate) fn new(
        scheme: Scheme,
        dt: f64,
        combo: &SparseCombination,
        jumps: &[SparseOp],
        etas: &[f64],
        records: &[SparseOp],
        dissipators: &[SparseOp],
    ) -> Option<Self> {
        if !matches!(scheme, Scheme::Rouchon | Scheme::Sse) {
            return None;
        }
        let n = combo.pattern().dim();
        let kraus = LaneCombination::new(combo);
        let dense = if scheme == Scheme::Rouchon { n * n } else { n };
        let kernel = KrausLanes {
            jumps: jumps.iter().map(LaneOp::shared).collect(),
            dissipators: dissipators.iter().map(LaneOp::shared).collect(),
            lane_vals: vec![Lanes::ZERO; kraus.count],
            coefs: vec![[0.0; LANES]; combo.terms().len()],
            kraus,
            b: vec![Lanes::ZERO; dense],
            out: vec![Lanes::ZERO; dense],
        };
        Some(Self::with(
            scheme,
            dt,
            n,
            etas,
            records,
            BatchKernel::Kraus(kernel),
        ))
    }

    /// The batch of the split SSE (`sse-split`, state vectors of dimension `n`): the
    /// one-trajectory split kernel's `split` on every lane, with the record operators
    /// `records` of channels of efficiencies `etas`.
    pub(crate) fn split(
        dt: f64,
        split: SplitLanes,
        etas: &[f64],
        records: &[SparseOp],
        n: usize,
    ) -> Self {
        let kernel = BatchKernel::Split(split);
        Self::with(Scheme::SseSplit, dt, n, etas, records, kernel)
    }

    /// The batch of `kernel`, with what every kernel shares: the scheme, the step, the
    /// dimension, and the channels' efficiencies and record operators.
    fn with(
        scheme: Scheme,
        dt: f64,
        n: usize,
        etas: &[f64],
        records: &[SparseOp],
        kernel: BatchKernel,
    ) -> Self {
        Self {
            scheme,
            dt,
            n,
            etas: etas.to_vec(),
            sqrt_etas: etas.iter().map(|e| e.sqrt()).collect(),
            records: records.iter().map(LaneOp::shared).collect(),
            kernel,
            simd: avx2(),
        }
    }

    /// The same batch on the portable path only (for tests: both paths give the same bits).
    pub fn portable(mut self) -> Self {
        self.simd = false;
        self
    }

    /// Whether this batch runs the AVX2 instantiation.
    pub fn uses_avx2(&self) -> bool {
        self.simd
    }

    /// Number of measurement channels.
    pub fn channels(&self) -> usize {
        self.etas.len()
    }

    /// The time step.
    pub fn dt(&self) -> f64 {
        self.dt
    }

    /// A block of [`LANES`] copies of `state`, checked against the scheme and dimension.
    pub fn lanes_of(&self, state: &State) -> Result<StateLanes> {
        let ok = matches!(
            (self.scheme, state),
            (Scheme::Rouchon, State::Density(_)) | (Scheme::Sse | Scheme::SseSplit, State::Pure(_))
        );
        if !ok {
            return Err(PhysicsError::StateKind {
                scheme: self.scheme.name(),
                kind: state.kind(),
            });
        }
        if state.dim() != self.n {
            return Err(PhysicsError::DimensionMismatch {
                expected: self.n,
                got: state.dim(),
            });
        }
        Ok(StateLanes::splat(state))
    }

    /// `Re <op>` of every lane of `s` for a shared operator (probe columns).
    pub fn expect_re(op: &SparseOp, s: &StateLanes) -> L {
        LaneOp::shared(op).expect_re(s)
    }

    /// Advances every lane by one step under its held control `lambda[l]` with the Wiener
    /// increments `dw[j][l]` of channel `j` (variance `dt`), writing the record increments it
    /// produced into `dr[j][l]` (`dr = Tr[(c + c^dag) rho] dt + dw / sqrt(eta)`, as
    /// [`crate::Stepper::simulate`]), then integrating with them. `s` must come from
    /// [`SparseBatch::lanes_of`]; `dw` and `dr` hold one array per channel.
    pub fn simulate(&mut self, s: &mut StateLanes, lambda: &L, dw: &[L], dr: &mut [L]) {
        assert!(
            dw.len() == self.etas.len() && dr.len() == self.etas.len() && s.n == self.n,
            "a block of dimension {} with {} channels",
            self.n,
            self.etas.len()
        );
        // One instantiation per kind of state, so that each is compiled on its own.
        let pure = s.kind == Kind::Pure;
        #[cfg(target_arch = "x86_64")]
        if self.simd {
            // SAFETY: `simd` is set only where the CPU reports AVX2.
            unsafe {
                if pure {
                    simulate_avx2::<true>(self, s, lambda, dw, dr)
                } else {
                    simulate_avx2::<false>(self, s, lambda, dw, dr)
                }
            };
            return;
        }
        if pure {
            self.simulate_lanes::<true>(s, lambda, dw, dr);
        } else {
            self.simulate_lanes::<false>(s, lambda, dw, dr);
        }
    }

    #[inline(always)]
    fn simulate_lanes<const PURE: bool>(
        &mut self,
        s: &mut StateLanes,
        lambda: &L,
        dw: &[L],
        dr: &mut [L],
    ) {
        for (j, rec) in self.records.iter().enumerate() {
            let mean = rec.expect_re(s);
            for l in 0..LANES {
                dr[j][l] = mean[l] * self.dt + dw[j][l] / self.sqrt_etas[j];
            }
        }
        match &mut self.kernel {
            BatchKernel::Split(split) => {
                split.step(&mut s.entries, lambda, dr, &self.sqrt_etas, self.dt)
            }
            BatchKernel::Kraus(k) => {
                k.kraus_coefs(lambda, dr, &self.sqrt_etas, self.dt);
                k.kraus.evaluate(&k.coefs, &mut k.lane_vals);
                if PURE {
                    k.sse(&mut s.entries);
                } else {
                    k.rouchon(&mut s.entries, self.n, &self.etas, self.dt);
                }
            }
        }
    }
}

impl KrausLanes {
    /// The Kraus operator's coefficients per lane, as the one-trajectory kernel sets them:
    /// `1, lambda, sqrt(eta_j) dr_j, then dy_j dy_k (dy_j^2 - dt on the diagonal)`.
    #[inline(always)]
    fn kraus_coefs(&mut self, lambda: &L, dr: &[L], sqrt_etas: &[f64], dt: f64) {
        let n = dr.len();
        self.coefs[0] = [1.0; LANES];
        self.coefs[1] = *lambda;
        let mut p = 2;
        for j in 0..n {
            for l in 0..LANES {
                self.coefs[p][l] = sqrt_etas[j] * dr[j][l];
            }
            p += 1;
        }
        for j in 0..n {
            for k in j..n {
                for l in 0..LANES {
                    let dyj = sqrt_etas[j] * dr[j][l];
                    let dyk = sqrt_etas[k] * dr[k][l];
                    self.coefs[p][l] = if j == k { dyj * dyj - dt } else { dyj * dyk };
                }
                p += 1;
            }
        }
    }

    /// `rho' = [M rho M^dag + sum_j (1 - eta_j) dt c_j rho c_j^dag + sum_L dt L rho L^dag] /
    /// Tr[...]` on every lane,
    /// upper triangle first, then mirrored (the one-trajectory `rouchon_dense`).
    #[inline(always)]
    fn rouchon(&mut self, rho: &mut [Lanes], n: usize, etas: &[f64], dt: f64) {
        let Self {
            kraus,
            jumps,
            dissipators,
            lane_vals,
            b,
            out,
            ..
        } = self;
        sandwich_upper(&kraus.op, n, rho, lane_vals, 1.0, true, b, out);
        for (c, &eta) in jumps.iter().zip(etas.iter()) {
            if eta < 1.0 {
                sandwich_upper(c, n, rho, &[], (1.0 - eta) * dt, false, b, out);
            }
        }
        for l in dissipators.iter() {
            sandwich_upper(l, n, rho, &[], dt, false, b, out);
        }
        let mut trace = [-0.0; LANES];
        for i in 0..n {
            let d = &out[i * n + i];
            for l in 0..LANES {
                trace[l] += d.re[l];
            }
        }
        let inv: L = std::array::from_fn(|l| 1.0 / trace[l]);
        for j in 0..n {
            for i in 0..j {
                let src = &out[j * n + i];
                let mut v = Lanes::ZERO;
                for l in 0..LANES {
                    v.re[l] = src.re[l] * inv[l];
                    v.im[l] = src.im[l] * inv[l];
                }
                rho[j * n + i] = v;
                let t = &mut rho[i * n + j];
                for l in 0..LANES {
                    t.re[l] = v.re[l];
                    t.im[l] = -v.im[l];
                }
            }
            let d = &mut rho[j * n + j];
            for l in 0..LANES {
                d.re[l] = out[j * n + j].re[l] * inv[l];
                d.im[l] = 0.0;
            }
        }
    }

    /// `psi' = M psi / |M psi|` on every lane (the one-trajectory SSE step).
    #[inline(always)]
    fn sse(&mut self, psi: &mut [Lanes]) {
        let Self {
            kraus,
            lane_vals,
            out,
            ..
        } = self;
        for (r, o) in out.iter_mut().enumerate() {
            *o = kraus.op.row_dot_by_runs(r, psi, lane_vals);
        }
        let sq = dotc(out, out);
        let norm: L = std::array::from_fn(|l| (0.0 + sq.re[l]).sqrt());
        for (p, o) in psi.iter_mut().zip(out.iter()) {
            for l in 0..LANES {
                p.re[l] = o.re[l] / norm[l];
            }
            for l in 0..LANES {
                p.im[l] = o.im[l] / norm[l];
            }
        }
    }
}

/// Upper triangle of `out (+)= s op rho op^dag` on every lane: `b = rho op^dag`, then
/// `out = b^dag op^dag` with `b^dag` read in place (the one-trajectory `sandwich_upper`, which
/// copies `b^dag` out first: the same numbers).
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn sandwich_upper(
    op: &LaneOp,
    n: usize,
    rho: &[Lanes],
    lane_vals: &[Lanes],
    s: f64,
    assign: bool,
    b: &mut [Lanes],
    out: &mut [Lanes],
) {
    op.mul_adjoint_right::<false>(n, rho, lane_vals, 1.0, true, false, b);
    op.mul_adjoint_right::<true>(n, b, lane_vals, s, assign, true, out);
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn simulate_avx2<const PURE: bool>(
    b: &mut SparseBatch,
    s: &mut StateLanes,
    lambda: &L,
    dw: &[L],
    dr: &mut [L],
) {
    b.simulate_lanes::<PURE>(s, lambda, dw, dr);
}

/// The probe's columns on a block: observables, fidelity and energy per lane, with the
/// arithmetic of [`crate::ensemble::Probe::measure`].
#[derive(Clone, Debug)]
pub struct LaneColumns {
    ops: Vec<LaneOp>,
    target: LaneTarget,
    energy: LaneOp,
    simd: bool,
}

/// The fidelity column's target on a block.
#[derive(Clone, Debug)]
pub enum LaneTarget {
    /// No fidelity column.
    None,
    /// `F = (1 + n . r) / 2` from the first three observables.
    Bloch([f64; 3]),
    /// `F = |<psi_T|psi>|^2` of state vectors.
    Pure(Vec<Lanes>),
}

impl LaneColumns {
    /// The columns of observables `ops`, the fidelity to `target` and the energy operator. A
    /// pure target of density matrices has no lane-wise form here (`None`).
    pub fn new(
        ops: &[SparseOp],
        target: Option<&crate::ensemble::Target>,
        energy: &SparseOp,
        pure_states: bool,
    ) -> Option<Self> {
        use crate::ensemble::Target;
        let target = match target {
            None => LaneTarget::None,
            Some(Target::Bloch(n)) if ops.len() >= 3 => LaneTarget::Bloch(*n),
            Some(Target::Pure(v)) if pure_states => {
                LaneTarget::Pure(v.iter().map(|&z| Lanes::splat(z)).collect())
            }
            Some(_) => return None,
        };
        Some(Self {
            ops: ops.iter().map(LaneOp::shared).collect(),
            target,
            energy: LaneOp::shared(energy),
            simd: avx2(),
        })
    }

    /// Number of columns.
    pub fn len(&self) -> usize {
        self.ops.len() + usize::from(!matches!(self.target, LaneTarget::None)) + 1
    }

    /// Whether there are no columns (never: the energy is always one).
    pub fn is_empty(&self) -> bool {
        false
    }

    /// Writes every column of every lane of `s` into `cols` (one array of lanes per column).
    pub fn observe(&self, s: &StateLanes, cols: &mut [L]) {
        #[cfg(target_arch = "x86_64")]
        if self.simd {
            // SAFETY: `simd` is set only where the CPU reports AVX2.
            unsafe { observe_avx2(self, s, cols) };
            return;
        }
        self.observe_lanes(s, cols);
    }

    #[inline(always)]
    fn observe_lanes(&self, s: &StateLanes, cols: &mut [L]) {
        for (op, col) in self.ops.iter().zip(cols.iter_mut()) {
            *col = op.expect_re(s);
        }
        let mut col = self.ops.len();
        match &self.target {
            LaneTarget::None => {}
            LaneTarget::Bloch(n) => {
                let f: L = std::array::from_fn(|l| {
                    0.5 * (1.0 + n[0] * cols[0][l] + n[1] * cols[1][l] + n[2] * cols[2][l])
                });
                cols[col] = f;
                col += 1;
            }
            LaneTarget::Pure(t) => {
                let d = dotc(t, &s.entries);
                cols[col] = std::array::from_fn(|l| d.re[l] * d.re[l] + d.im[l] * d.im[l]);
                col += 1;
            }
        }
        cols[col] = self.energy.expect_re(s);
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn observe_avx2(c: &LaneColumns, s: &StateLanes, cols: &mut [L]) {
    c.observe_lanes(s, cols);
}
