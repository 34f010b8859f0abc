//! Qubit trajectories batched across SIMD lanes: [`LANES`] independent density matrices stored
//! as a structure of arrays ([`QubitLanes`]), stepped together ([`QubitBatch`]).
//!
//! One trajectory's Rouchon step is a chain of dependent multiplications (about 40 ns on the
//! development machine, bound by latency, not by arithmetic). Eight independent trajectories
//! side by side fill the vector units (AVX2 where the CPU has it, chosen at run time) and the
//! out-of-order core. The arithmetic of every lane is exactly that of the one-trajectory path
//! ([`QubitKernel::rouchon`], [`crate::SparseOp::trace_with`] for the record mean and the
//! probe's observables): the same operations in the same order, and no fused multiply-add, so
//! a batched trajectory is bit-identical to the same trajectory stepped alone, whatever the
//! block it shares and whichever instruction set runs it (`physics/tests/batched.rs`).

use crate::error::{PhysicsError, Result};
use crate::noise::WienerNoise;
use crate::qubit_kernel::{Mat2, QubitKernel};
use crate::sparse::SparseOp;
use crate::state::State;
use num_complex::Complex64;

type C = Complex64;

/// Trajectories per block.
pub const LANES: usize = 8;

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
#[derive(Clone, Debug)]
pub struct LaneNoise(Vec<WienerNoise>);

impl LaneNoise {
    /// The noise of trajectories `first..first + LANES` of `seed` at step `dt`.
    pub fn new(seed: u64, first: u64, dt: f64) -> Self {
        Self(
            (0..LANES as u64)
                .map(|l| WienerNoise::new(seed, first + l, dt))
                .collect(),
        )
    }

    /// The noise of [`LANES`] given streams, lane by lane (for lanes of other seeds or
    /// streams than `first..first + LANES`).
    pub fn of(streams: impl IntoIterator<Item = WienerNoise>) -> Self {
        let noise: Vec<WienerNoise> = streams.into_iter().collect();
        assert_eq!(noise.len(), LANES, "one noise stream per lane");
        Self(noise)
    }

    /// One increment per lane, each lane's next draw.
    pub fn fill(&mut self, dw: &mut [f64; LANES]) {
        for (d, n) in dw.iter_mut().zip(&mut self.0) {
            n.fill(std::slice::from_mut(d));
        }
    }

    /// One increment per channel and lane, `dw[j][l]`: lane `l` draws its channels in order,
    /// as trajectory `first + l` alone fills one increment per channel.
    pub fn fill_channels(&mut self, dw: &mut [[f64; LANES]]) {
        for (l, n) in self.0.iter_mut().enumerate() {
            for d in dw.iter_mut() {
                n.fill(std::slice::from_mut(&mut d[l]));
            }
        }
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
    simd: bool,
}

impl QubitBatch {
    /// The batch of `kernel` (a qubit's Rouchon kernel, which holds the step and the channel's
    /// efficiency) whose channel has record operator `record = c + c^dag`. AVX2 is used where
    /// the CPU has it.
    pub fn new(kernel: QubitKernel, record: &SparseOp) -> Self {
        Self {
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
        #[cfg(target_arch = "x86_64")]
        if self.simd {
            // SAFETY: `simd` is set only where the CPU reports AVX2.
            unsafe { simulate_avx2(self, s, lambda, dw, dr) };
            return;
        }
        simulate_lanes(self, s, lambda, dw, dr);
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
    s: &mut QubitLanes,
    lambda: &[f64; LANES],
    dw: &[f64; LANES],
    dr: &mut [f64; LANES],
) {
    let mut mean = [0.0; LANES];
    b.record.expect_re(s, &mut mean);
    for l in 0..LANES {
        dr[l] = mean[l] * b.kernel.dt + dw[l] / b.kernel.sqrt_eta;
    }
    step_lanes(b, s, lambda, dr);
}

/// `sandwich(m, rho)` of the one-trajectory kernel on one lane, written out on reals: the
/// independent entries `(r00, Re r01, Im r01, r11)` of `m rho m^dag`, with every product and
/// sum of num-complex's operators in the same order.
#[inline(always)]
fn sandwich_lane(m: &[[f64; 2]; 4], a: f64, br: f64, bi: f64, d: f64) -> (f64, f64, f64, f64) {
    let [m0, m1, m2, m3] = *m;
    let (bcr, bci) = (br, -bi);
    // mul_hermitian: t00 = m0 a + m1 conj(b), t01 = m0 b + m1 d, t10 = m2 a + m3 conj(b),
    // t11 = m2 b + m3 d.
    let t00 = (
        m0[0] * a + (m1[0] * bcr - m1[1] * bci),
        m0[1] * a + (m1[0] * bci + m1[1] * bcr),
    );
    let t01 = (
        (m0[0] * br - m0[1] * bi) + m1[0] * d,
        (m0[0] * bi + m0[1] * br) + m1[1] * d,
    );
    let t10 = (
        m2[0] * a + (m3[0] * bcr - m3[1] * bci),
        m2[1] * a + (m3[0] * bci + m3[1] * bcr),
    );
    let t11 = (
        (m2[0] * br - m2[1] * bi) + m3[0] * d,
        (m2[0] * bi + m2[1] * br) + m3[1] * d,
    );
    // (t * conj(m)) = (t.re m.re - t.im (-m.im), t.re (-m.im) + t.im m.re).
    let re = |t: (f64, f64), m: [f64; 2]| t.0 * m[0] - t.1 * (-m[1]);
    let im = |t: (f64, f64), m: [f64; 2]| t.0 * (-m[1]) + t.1 * m[0];
    let r00 = re(t00, m0) + re(t01, m1);
    let r01 = (re(t00, m2) + re(t01, m3), im(t00, m2) + im(t01, m3));
    let r11 = re(t10, m2) + re(t11, m3);
    (r00, r01.0, r01.1, r11)
}

/// A Mat2's entries as `[re, im]` pairs.
fn parts(m: &Mat2) -> [[f64; 2]; 4] {
    m.0.map(|z| [z.re, z.im])
}

#[inline(always)]
fn step_lanes(b: &QubitBatch, s: &mut QubitLanes, lambda: &[f64; LANES], dr: &[f64; LANES]) {
    let k = &b.kernel;
    let (k0, k1, k2, k3, c) = (
        parts(&k.k0),
        parts(&k.k1),
        parts(&k.k2),
        parts(&k.k3),
        parts(&k.c),
    );
    let (has_k3, dt, sqrt_eta) = (k.has_k3, k.dt, k.sqrt_eta);
    let lossy = k.eta < 1.0;
    let w = (1.0 - k.eta) * k.dt;
    for l in 0..LANES {
        let dy = sqrt_eta * dr[l];
        let x = dy * dy - dt;
        let mut m = [[0.0; 2]; 4];
        for i in 0..4 {
            // Mat2::add_scaled_re, term by term: k0 + k1 lambda + k2 dy (+ k3 (dy^2 - dt)).
            let mut re = k0[i][0] + k1[i][0] * lambda[l];
            let mut im = k0[i][1] + k1[i][1] * lambda[l];
            re += k2[i][0] * dy;
            im += k2[i][1] * dy;
            if has_k3 {
                re += k3[i][0] * x;
                im += k3[i][1] * x;
            }
            m[i] = [re, im];
        }
        let (a, br, bi, d) = (s.r00[l], s.re01[l], s.im01[l], s.r11[l]);
        let (mut r00, mut r01r, mut r01i, mut r11) = sandwich_lane(&m, a, br, bi, d);
        if lossy {
            let (j00, j01r, j01i, j11) = sandwich_lane(&c, a, br, bi, d);
            r00 += w * j00;
            r01r += j01r * w;
            r01i += j01i * w;
            r11 += w * j11;
        }
        let inv = 1.0 / (r00 + r11);
        s.r00[l] = r00 * inv;
        s.re01[l] = r01r * inv;
        s.im01[l] = r01i * inv;
        s.r11[l] = r11 * inv;
    }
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
unsafe fn simulate_avx2(
    b: &QubitBatch,
    s: &mut QubitLanes,
    lambda: &[f64; LANES],
    dw: &[f64; LANES],
    dr: &mut [f64; LANES],
) {
    simulate_lanes(b, s, lambda, dw, dr);
}
