//! Qubit trajectories batched across SIMD lanes: [`LANES`] independent density matrices stored
//! as a structure of arrays ([`QubitLanes`]), stepped together ([`QubitBatch`]).
//!
//! One trajectory's Rouchon step is a chain of dependent multiplications (about 40 ns on the
//! development machine, bound by latency, not by arithmetic). Sixteen independent trajectories
//! side by side fill the vector units (AVX2 where the CPU has it, chosen at run time) and the
//! out-of-order core (sixteen rather than eight: the per-step work that does not depend on the
//! lane, broadcasting the kernel and walking the operators, is shared by twice the lanes; 12%
//! faster on the ensemble, 8% on the cavity, and the batched dataset 1.5x, measured side by
//! side). The arithmetic of every lane is exactly that of the one-trajectory path
//! ([`QubitKernel::rouchon`], [`crate::SparseOp::trace_with`] for the record mean and the
//! probe's observables): the same operations in the same order, and no fused multiply-add, so
//! a batched trajectory is bit-identical to the same trajectory stepped alone, whatever the
//! block it shares and whichever instruction set runs it (`physics/tests/batched.rs`). The one
//! exception is [`QubitBatch::simulate_summed`], for lanes whose values are only summed
//! ([`pattern`]): the same numbers, an exact zero's sign aside.

mod pattern;

use crate::error::{PhysicsError, Result};
use crate::noise::WienerNoise;
use crate::qubit_kernel::{Mat2, QubitKernel};
use crate::sparse::SparseOp;
use crate::state::State;
use num_complex::Complex64;
use pattern::{
    DIAGONAL, DIAGONAL_REAL, IMAGINARY_OFF_DIAGONAL, NONE, UPPER_RIGHT, UPPER_RIGHT_REAL,
};

type C = Complex64;

/// Trajectories per block.
pub const LANES: usize = 16;

/// `LANES` qubit density matrices `[[r00, r01], [conj r01, r11]]`, one per lane.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct QubitLanes {
    /// `rho_00` of each lane.
    pub r00: [f64; LANES],
    /// `rho_11` of each lane.
    pub r11: [f64; LANES],
    /// `Re rho_01` of each lane.
    pub re01: [f64; LANES],
    /// `Im rho_01` of each lane.
    pub im01: [f64; LANES],
}

impl QubitLanes {
    /// Every lane in the state `m` (row-major `[a00, a01, a10, a11]`; the step reads `a00`,
    /// `a01` and `a11`, as the one-trajectory kernel does).
    pub fn splat(m: &Mat2) -> Self {
        Self {
            r00: [m.0[0].re; LANES],
            r11: [m.0[3].re; LANES],
            re01: [m.0[1].re; LANES],
            im01: [m.0[1].im; LANES],
        }
    }

    /// Every lane in the density matrix `state` (what [`crate::Stepper::step`] hands the
    /// one-trajectory kernel); a state vector is refused.
    pub fn of_state(state: &State) -> Result<Self> {
        let State::Density(rho) = state else {
            return Err(PhysicsError::StateKind {
                scheme: "rouchon",
                kind: state.kind(),
            });
        };
        let s = rho.as_slice();
        // nalgebra is column-major: [a00, a10, a01, a11].
        Ok(Self::splat(&Mat2([s[0], s[2], s[1], s[3]])))
    }

    /// Puts lane `l` in the density matrix `state` (as [`QubitLanes::of_state`] reads it).
    pub fn set(&mut self, l: usize, state: &State) -> Result<()> {
        let one = Self::of_state(state)?;
        self.r00[l] = one.r00[0];
        self.r11[l] = one.r11[0];
        self.re01[l] = one.re01[0];
        self.im01[l] = one.im01[0];
        Ok(())
    }

    /// Lane `l` as a Hermitian 2x2 matrix, as the one-trajectory kernel returns it.
    #[inline]
    pub fn lane(&self, l: usize) -> Mat2 {
        let r01 = C::new(self.re01[l], self.im01[l]);
        Mat2([
            C::new(self.r00[l], 0.0),
            r01,
            r01.conj(),
            C::new(self.r11[l], 0.0),
        ])
    }
}

/// The Wiener noise of [`LANES`] trajectories: lane `l` draws from stream `first + l` of
/// `seed`, as trajectory `first + l` alone does ([`WienerNoise`]).
///
/// Each lane draws [`AHEAD`] increments at a time, in one tight loop over its own stream, and
/// hands them out in order: the same numbers as one draw per call, without switching streams
/// between draws (the streams are its own, so drawing ahead changes nothing another caller
/// sees).
#[derive(Clone, Debug)]
pub struct LaneNoise {
    streams: Vec<WienerNoise>,
    /// `ahead[k][l]`: lane `l`'s `k`-th next increment, from `next` on.
    ahead: Vec<[f64; LANES]>,
    next: usize,
}

/// Increments each lane of a [`LaneNoise`] draws at a time.
pub const AHEAD: usize = 32;

impl LaneNoise {
    /// The noise of trajectories `first..first + LANES` of `seed` at step `dt`.
    pub fn new(seed: u64, first: u64, dt: f64) -> Self {
        Self::of((0..LANES as u64).map(|l| WienerNoise::new(seed, first + l, dt)))
    }

    /// The noise of [`LANES`] given streams, lane by lane (for lanes of other seeds or
    /// streams than `first..first + LANES`).
    pub fn of(streams: impl IntoIterator<Item = WienerNoise>) -> Self {
        let streams: Vec<WienerNoise> = streams.into_iter().collect();
        assert_eq!(streams.len(), LANES, "one noise stream per lane");
        Self {
            streams,
            ahead: vec![[0.0; LANES]; AHEAD],
            next: AHEAD,
        }
    }

    /// One increment per lane, each lane's next draw.
    #[inline]
    pub fn fill(&mut self, dw: &mut [f64; LANES]) {
        if self.next == AHEAD {
            self.draw_ahead();
        }
        *dw = self.ahead[self.next];
        self.next += 1;
    }

    /// One increment per channel and lane, `dw[j][l]`: lane `l` draws its channels in order,
    /// as trajectory `first + l` alone fills one increment per channel.
    pub fn fill_channels(&mut self, dw: &mut [[f64; LANES]]) {
        for d in dw.iter_mut() {
            self.fill(d);
        }
    }

    /// Draws the next [`AHEAD`] increments of every lane.
    fn draw_ahead(&mut self) {
        for (l, n) in self.streams.iter_mut().enumerate() {
            for row in self.ahead.iter_mut() {
                row[l] = n.next_increment();
            }
        }
        self.next = 0;
    }
}

/// A 2x2 operator's stored entries in the order [`SparseOp::trace_with`] visits them (row by
/// row, as stored), so that a lane-wise expectation repeats its arithmetic exactly.
#[derive(Clone, Debug)]
pub struct Entries2 {
    /// `(row, col, value)` in storage order.
    entries: Vec<(usize, usize, C)>,
}

impl Entries2 {
    /// The entries of a 2x2 `op` (panics on another dimension: set-up code).
    pub fn of(op: &SparseOp) -> Self {
        assert_eq!(op.dim(), 2, "lane-wise expectations need a 2x2 operator");
        Self {
            entries: op.triplets().collect(),
        }
    }

    /// `Re Tr[op rho]` of every lane of `s`, into `out`: row `r` of `op` against column `r` of
    /// `rho` (`sum_p v_p rho[c_p, r]`, real and imaginary parts accumulated from zero), the rows'
    /// sums added from zero, as [`SparseOp::trace_with`] does.
    #[inline(always)]
    fn expect_re(&self, s: &QubitLanes, out: &mut [f64; LANES]) {
        let mut acc_re = [0.0; LANES];
        let mut acc_im = [0.0; LANES];
        let mut row = usize::MAX;
        let mut re = [0.0; LANES];
        let mut im = [0.0; LANES];
        for &(r, c, v) in &self.entries {
            if r != row {
                if row != usize::MAX {
                    add_row(&mut acc_re, &mut acc_im, &re, &im);
                }
                row = r;
                re = [0.0; LANES];
                im = [0.0; LANES];
            }
            // rho[c, r] of the Hermitian lane: (r00, 0), r01, conj r01, (r11, 0).
            match (c, r) {
                (0, 0) => accumulate(&mut re, &mut im, v, &s.r00, &[0.0; LANES]),
                (0, _) => accumulate(&mut re, &mut im, v, &s.re01, &s.im01),
                (_, 0) => accumulate(&mut re, &mut im, v, &s.re01, &s.im01.map(|x| -x)),
                _ => accumulate(&mut re, &mut im, v, &s.r11, &[0.0; LANES]),
            }
        }
        if row != usize::MAX {
            add_row(&mut acc_re, &mut acc_im, &re, &im);
        }
        *out = acc_re;
    }
}

/// `re += v.re x.re - v.im x.im`, `im += v.re x.im + v.im x.re` on every lane (row_dot's
/// arithmetic).
#[inline(always)]
fn accumulate(
    re: &mut [f64; LANES],
    im: &mut [f64; LANES],
    v: C,
    xr: &[f64; LANES],
    xi: &[f64; LANES],
) {
    for l in 0..LANES {
        re[l] += v.re * xr[l] - v.im * xi[l];
        im[l] += v.re * xi[l] + v.im * xr[l];
    }
}

#[inline(always)]
fn add_row(
    acc_re: &mut [f64; LANES],
    acc_im: &mut [f64; LANES],
    re: &[f64; LANES],
    im: &[f64; LANES],
) {
    for l in 0..LANES {
        acc_re[l] += re[l];
        acc_im[l] += im[l];
    }
}

/// The Rouchon step of one qubit model on blocks of [`LANES`] trajectories, with the record
/// mean of its channel (see the module documentation).
#[derive(Clone, Debug)]
pub struct QubitBatch {
    kernel: QubitKernel,
    record: Entries2,
    /// The zero patterns of the kernel's operators ([`pattern`]).
    patterns: pattern::Patterns,
    simd: bool,
}

impl QubitBatch {
    /// The batch of `kernel` (a qubit's Rouchon kernel, which holds the step and the channel's
    /// efficiency) whose channel has record operator `record = c + c^dag`. AVX2 is used where
    /// the CPU has it.
    pub fn new(kernel: QubitKernel, record: &SparseOp) -> Self {
        Self {
            patterns: pattern::Patterns::of(&kernel),
            kernel,
            record: Entries2::of(record),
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

    /// The probe columns of every lane into `cols` (one array of lanes per column): `Re
    /// Tr[op rho]` of each of `ops`, then, with a Bloch-vector `target` `n`, the fidelity
    /// `(1 + n_x <op_0> + n_y <op_1> + n_z <op_2>) / 2` (`ops` start with sx, sy, sz), then
    /// `Re Tr[energy rho]`: the columns and arithmetic of [`crate::ensemble::Probe::measure`].
    pub fn observe(
        &self,
        ops: &[Entries2],
        target: Option<[f64; 3]>,
        energy: &Entries2,
        s: &QubitLanes,
        cols: &mut [[f64; LANES]],
    ) {
        #[cfg(target_arch = "x86_64")]
        if self.simd {
            // SAFETY: `simd` is set only where the CPU reports AVX2.
            unsafe { observe_avx2(ops, target, energy, s, cols) };
            return;
        }
        observe_lanes(ops, target, energy, s, cols);
    }

    /// Advances every lane by one step under its held control `lambda[l]` with the Wiener
    /// increment `dw[l]` (variance `dt`), writing the record increment it produced into
    /// `dr[l]` (`dr = Tr[(c + c^dag) rho] dt + dw / sqrt(eta)`, as
    /// [`crate::Stepper::simulate`]), then integrating with it.
    pub fn simulate(
        &self,
        s: &mut QubitLanes,
        lambda: &[f64; LANES],
        dw: &[f64; LANES],
        dr: &mut [f64; LANES],
    ) {
        self.simulate_with(pattern::Patterns::general(&self.kernel), s, lambda, dw, dr);
    }

    /// The filter's update of every lane by the record increment `dr[l]` it was given under
    /// the held control `lambda[l]`: [`crate::Filter::update`] of a lone qubit filter under
    /// Rouchon (no detector), bit for bit (`physics/tests/batched_physics.rs`).
    pub fn update(&self, s: &mut QubitLanes, lambda: &[f64; LANES], dr: &[f64; LANES]) {
        let general = pattern::Patterns::general(&self.kernel);
        #[cfg(target_arch = "x86_64")]
        if self.simd {
            // SAFETY: `simd` is set only where the CPU reports AVX2.
            unsafe { update_avx2(self, general, s, lambda, dr) };
            return;
        }
        step_patterns(self, general, s, lambda, dr);
    }

    /// [`QubitBatch::simulate`] for lanes whose values are only summed (the ensemble's): on a
    /// kernel of a built-in qubit's zero pattern it runs the step compiled for that pattern
    /// ([`pattern`]), which gives the same numbers with about half the work but may give an
    /// exact zero the other sign; elsewhere it is `simulate`.
    pub fn simulate_summed(
        &self,
        s: &mut QubitLanes,
        lambda: &[f64; LANES],
        dw: &[f64; LANES],
        dr: &mut [f64; LANES],
    ) {
        self.simulate_with(self.patterns, s, lambda, dw, dr);
    }

    /// Whether [`QubitBatch::simulate_summed`] runs a step compiled for this kernel's zero
    /// pattern (rather than the general step).
    pub fn has_pattern_step(&self) -> bool {
        SPECIALISED.contains(&self.patterns.0)
    }

    /// The record increments and the step of `patterns`, on the AVX2 path where it runs.
    fn simulate_with(
        &self,
        patterns: pattern::Patterns,
        s: &mut QubitLanes,
        lambda: &[f64; LANES],
        dw: &[f64; LANES],
        dr: &mut [f64; LANES],
    ) {
        #[cfg(target_arch = "x86_64")]
        if self.simd {
            // SAFETY: `simd` is set only where the CPU reports AVX2.
            unsafe { simulate_avx2(self, patterns, s, lambda, dw, dr) };
            return;
        }
        simulate_lanes(self, patterns, s, lambda, dw, dr);
    }
}

/// The zero patterns with a step of their own ([`pattern`]), each named once: `SPECIALISED`
/// lists them and `step_patterns` dispatches on them, so the two cannot disagree.
macro_rules! specialised_steps {
    ($([$k0:expr, $k1:expr, $k2:expr, $k3:expr, $c:expr]),+ $(,)?) => {
        const SPECIALISED: &[[u8; 5]] = &[$([$k0, $k1, $k2, $k3, $c]),+];

        /// The step of `patterns` on every lane: its own where [`SPECIALISED`] has it, else
        /// the general step (with or without the `k3` term).
        #[inline(always)]
        fn step_patterns(
            b: &QubitBatch,
            patterns: pattern::Patterns,
            s: &mut QubitLanes,
            lambda: &[f64; LANES],
            dr: &[f64; LANES],
        ) {
            use pattern::{ALL, step_lanes};
            let k = &b.kernel;
            $(
                if patterns.0 == [$k0, $k1, $k2, $k3, $c] {
                    return step_lanes::<{ $k0 }, { $k1 }, { $k2 }, { $k3 }, { $c }>(
                        k, s, lambda, dr,
                    );
                }
            )+
            if k.has_k3 {
                step_lanes::<ALL, ALL, ALL, ALL, ALL>(k, s, lambda, dr)
            } else {
                step_lanes::<ALL, ALL, ALL, 0, ALL>(k, s, lambda, dr)
            }
        }
    };
}

// The built-in qubit: `k0` real and diagonal (`eps = 0`) or complex and diagonal, `k1` the
// imaginary off-diagonal `sigma_x` drive, and `k2`, `c` its decay `sigma_-` (entry 01)
// measured at phase 0 (real) or another phase; no `k3` (`sigma_-^2 = 0`).
specialised_steps!(
    [
        DIAGONAL_REAL,
        IMAGINARY_OFF_DIAGONAL,
        UPPER_RIGHT_REAL,
        NONE,
        UPPER_RIGHT_REAL
    ],
    [
        DIAGONAL,
        IMAGINARY_OFF_DIAGONAL,
        UPPER_RIGHT_REAL,
        NONE,
        UPPER_RIGHT_REAL
    ],
    [
        DIAGONAL_REAL,
        IMAGINARY_OFF_DIAGONAL,
        UPPER_RIGHT,
        NONE,
        UPPER_RIGHT
    ],
    [
        DIAGONAL,
        IMAGINARY_OFF_DIAGONAL,
        UPPER_RIGHT,
        NONE,
        UPPER_RIGHT
    ],
);

/// The record increment every lane produces, `dr = Tr[(c + c^dag) rho] dt + dw / sqrt(eta)`.
#[inline(always)]
fn record_increments(b: &QubitBatch, s: &QubitLanes, dw: &[f64; LANES], dr: &mut [f64; LANES]) {
    let mut mean = [0.0; LANES];
    b.record.expect_re(s, &mut mean);
    for l in 0..LANES {
        dr[l] = mean[l] * b.kernel.dt + dw[l] / b.kernel.sqrt_eta;
    }
}

/// Whether the CPU runs AVX2.
pub(crate) fn avx2() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("avx2")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

#[inline(always)]
fn simulate_lanes(
    b: &QubitBatch,
    patterns: pattern::Patterns,
    s: &mut QubitLanes,
    lambda: &[f64; LANES],
    dw: &[f64; LANES],
    dr: &mut [f64; LANES],
) {
    record_increments(b, s, dw, dr);
    step_patterns(b, patterns, s, lambda, dr);
}

#[inline(always)]
fn observe_lanes(
    ops: &[Entries2],
    target: Option<[f64; 3]>,
    energy: &Entries2,
    s: &QubitLanes,
    cols: &mut [[f64; LANES]],
) {
    for (op, col) in ops.iter().zip(cols.iter_mut()) {
        op.expect_re(s, col);
    }
    let mut col = ops.len();
    if let Some(n) = target {
        let mut f = [0.0; LANES];
        for (l, f) in f.iter_mut().enumerate() {
            *f = 0.5 * (1.0 + n[0] * cols[0][l] + n[1] * cols[1][l] + n[2] * cols[2][l]);
        }
        cols[col] = f;
        col += 1;
    }
    energy.expect_re(s, &mut cols[col]);
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn observe_avx2(
    ops: &[Entries2],
    target: Option<[f64; 3]>,
    energy: &Entries2,
    s: &QubitLanes,
    cols: &mut [[f64; LANES]],
) {
    observe_lanes(ops, target, energy, s, cols);
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn update_avx2(
    b: &QubitBatch,
    patterns: pattern::Patterns,
    s: &mut QubitLanes,
    lambda: &[f64; LANES],
    dr: &[f64; LANES],
) {
    step_patterns(b, patterns, s, lambda, dr);
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn simulate_avx2(
    b: &QubitBatch,
    patterns: pattern::Patterns,
    s: &mut QubitLanes,
    lambda: &[f64; LANES],
    dw: &[f64; LANES],
    dr: &mut [f64; LANES],
) {
    simulate_lanes(b, patterns, s, lambda, dw, dr);
}
