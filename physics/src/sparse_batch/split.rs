//! The split SSE (`sse-split`) on [`LANES`] state vectors ([`SplitLanes`]): the one-trajectory
//! split kernel's step, lane by lane in its arithmetic, side by side in its storage.
//!
//! Each lane takes its own number of substeps (its bound `||H(lambda_l)||_1 dt` sets them) and
//! stops its own Taylor series where its own term falls below the tolerance; lanes that have
//! finished a substep or a series are left alone while the others go on, so every lane runs
//! exactly the operations it runs alone: `H(lambda)` term by term (`LaneCombination::evaluate`), its
//! rows summed as the sparse kernel sums them, num-complex's products for the scaling by
//! `-i tau / k` and for the measurement factor `exp(...)`, and nalgebra's unrolled norms
//! ([`dotc`]). A lane is therefore bit-identical to the trajectory stepped alone
//! (`physics/tests/sparse_batch.rs`).

use super::{C, L, LaneCombination, Lanes, dotc};
use crate::qubit_batch::LANES;
use crate::sparse::SparseCombination;
use crate::stepper::{SPLIT_MAX_TERMS, SPLIT_THETA, SPLIT_TOLERANCE};

/// The split kernel of one model on the lanes (see the module documentation).
#[derive(Clone, Debug)]
pub(crate) struct SplitLanes {
    /// `H(lambda) = H_drift + sum_k lambda_k H_k` on its pattern.
    hamiltonian: LaneCombination,
    /// Its lane-varying entries, evaluated each step.
    vals: Vec<Lanes>,
    /// `[1, lambda_1, ...]` per lane.
    coefs: Vec<L>,
    norm_drift: f64,
    norm_controls: Vec<f64>,
    /// `c_j`'s diagonal, per channel.
    diagonals: Vec<Vec<C>>,
    /// `sum_j (|c_j|^2 + c_j^2) / 2` on the diagonal.
    correction: Vec<C>,
    term: Vec<Lanes>,
    next: Vec<Lanes>,
}

impl SplitLanes {
    /// The lanes' form of the one-trajectory split kernel with these parts (the kernel's
    /// own: its Hamiltonian, the 1-norm bounds of its drift and controls, the measurement
    /// operators' diagonals and the Ito correction).
    pub(crate) fn new(
        hamiltonian: &SparseCombination,
        norm_drift: f64,
        norm_controls: &[f64],
        diagonals: &[Vec<C>],
        correction: &[C],
    ) -> Self {
        let n = hamiltonian.pattern().dim();
        let hamiltonian = LaneCombination::new(hamiltonian);
        Self {
            vals: vec![Lanes::ZERO; hamiltonian.count],
            coefs: vec![[1.0; LANES]; 1 + norm_controls.len()],
            hamiltonian,
            norm_drift,
            norm_controls: norm_controls.to_vec(),
            diagonals: diagonals.to_vec(),
            correction: correction.to_vec(),
            term: vec![Lanes::ZERO; n],
            next: vec![Lanes::ZERO; n],
        }
    }

    /// `psi <- K(dy) exp(-i H(lambda) dt) psi`, normalised, on every lane (`lambda[l]` the
    /// lane's one control; `dy_j = sqrt(eta_j) dr_j`): the one-trajectory kernel's `step`.
    #[inline(always)]
    pub(crate) fn step(
        &mut self,
        psi: &mut [Lanes],
        lambda: &L,
        dr: &[L],
        sqrt_etas: &[f64],
        dt: f64,
    ) {
        let mut substeps = [0usize; LANES];
        let mut tau = [0.0; LANES];
        for l in 0..LANES {
            let mut bound = self.norm_drift;
            for n in &self.norm_controls {
                bound += lambda[l].abs() * n;
            }
            let bound = bound * dt;
            substeps[l] = ((bound / SPLIT_THETA).ceil() as usize).max(1);
            tau[l] = dt / substeps[l] as f64;
        }
        if self.coefs.len() > 1 {
            self.coefs[1] = *lambda;
        }
        let h = &self.hamiltonian;
        h.evaluate(&self.coefs, &mut self.vals);
        let most = substeps.iter().copied().max().unwrap_or(1);
        for s in 0..most {
            // psi <- sum_k (-i tau H)^k psi / k! on the lanes still in their substeps.
            let mut live: [bool; LANES] = std::array::from_fn(|l| s < substeps[l]);
            for (t, p) in self.term.iter_mut().zip(psi.iter()) {
                for l in (0..LANES).filter(|&l| live[l]) {
                    t.re[l] = p.re[l];
                    t.im[l] = p.im[l];
                }
            }
            for k in 1..=SPLIT_MAX_TERMS {
                if !live.iter().any(|&x| x) {
                    break;
                }
                for (r, o) in self.next.iter_mut().enumerate() {
                    *o = h.op.row_dot_by_runs(r, &self.term, &self.vals);
                }
                // num-complex's `z *= f`, f = (0, -tau / k), then `psi += term`.
                let f: L = std::array::from_fn(|l| -tau[l] / k as f64);
                for ((t, o), p) in self.term.iter_mut().zip(&self.next).zip(psi.iter_mut()) {
                    for l in (0..LANES).filter(|&l| live[l]) {
                        let (a, b) = (o.re[l], o.im[l]);
                        t.re[l] = a * 0.0 - b * f[l];
                        t.im[l] = b * 0.0 + a * f[l];
                        p.re[l] += t.re[l];
                        p.im[l] += t.im[l];
                    }
                }
                let (term_sq, psi_sq) = (dotc(&self.term, &self.term), dotc(psi, psi));
                for l in 0..LANES {
                    let done = 0.0 + term_sq.re[l]
                        <= SPLIT_TOLERANCE * SPLIT_TOLERANCE * (0.0 + psi_sq.re[l]);
                    live[l] &= !done;
                }
            }
        }
        for (i, p) in psi.iter_mut().enumerate() {
            for l in 0..LANES {
                let mut e = -self.correction[i] * dt;
                for ((d, r), s) in self.diagonals.iter().zip(dr).zip(sqrt_etas) {
                    e += d[i] * (s * r[l]);
                }
                let mut z = p.lane(l);
                z *= e.exp();
                (p.re[l], p.im[l]) = (z.re, z.im);
            }
        }
        let sq = dotc(psi, psi);
        let norm: L = std::array::from_fn(|l| (0.0 + sq.re[l]).sqrt());
        for p in psi.iter_mut() {
            for l in 0..LANES {
                p.re[l] /= norm[l];
                p.im[l] /= norm[l];
            }
        }
    }
}
