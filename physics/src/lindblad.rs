//! Deterministic Lindblad integration, the ensemble-mean reference of every stepper:
//! `d rho / dt = -i[H(lambda), rho] + sum_j D[c_j] rho`, `D[c] rho = c rho c^dag - {c^dag c, rho}/2`,
//! integrated with classical fourth-order Runge-Kutta on dense matrices.

use crate::models::{Model, control_hamiltonians};
use nalgebra::DMatrix;
use num_complex::Complex64;

type C = Complex64;

/// Dense Lindblad generator of a model.
#[derive(Clone, Debug)]
pub struct Lindblad {
    h0: DMatrix<C>,
    /// The control Hamiltonians, `H_control` first.
    h1: Vec<DMatrix<C>>,
    jumps: Vec<DMatrix<C>>,
}

impl Lindblad {
    /// Builds the dense generator (for small systems: it stores `dim x dim` matrices).
    pub fn new(model: &dyn Model) -> Self {
        Self {
            h0: model.h_drift().to_dense(),
            h1: control_hamiltonians(model).map(|h| h.to_dense()).collect(),
            jumps: model
                .channels()
                .iter()
                .map(|ch| &ch.op)
                .chain(model.dissipators())
                .map(|op| op.to_dense())
                .collect(),
        }
    }

    /// The right-hand side `L(rho)` under control `lambda` (the first control; any others 0).
    pub fn rhs(&self, rho: &DMatrix<C>, lambda: f64) -> DMatrix<C> {
        self.rhs_controls(rho, &[lambda])
    }

    /// The right-hand side `L(rho)` under one value per control Hamiltonian (controls past the
    /// given ones are 0).
    pub fn rhs_controls(&self, rho: &DMatrix<C>, lambda: &[f64]) -> DMatrix<C> {
        let mut h = self.h0.clone();
        for (hk, l) in self.h1.iter().zip(lambda) {
            h += hk * C::new(*l, 0.0);
        }
        let minus_i = C::new(0.0, -1.0);
        let mut out = (&h * rho - rho * &h) * minus_i;
        for c in &self.jumps {
            let cd = c.adjoint();
            let cdc = &cd * c;
            out += c * rho * &cd - (&cdc * rho + rho * &cdc) * C::new(0.5, 0.0);
        }
        out
    }

    /// Evolves `rho` for time `t` under constant `lambda` with `substeps` RK4 steps.
    pub fn evolve(&self, rho: &DMatrix<C>, lambda: f64, t: f64, substeps: usize) -> DMatrix<C> {
        self.evolve_controls(rho, &[lambda], t, substeps)
    }

    /// [`Lindblad::evolve`] under one value per control Hamiltonian.
    pub fn evolve_controls(
        &self,
        rho: &DMatrix<C>,
        lambda: &[f64],
        t: f64,
        substeps: usize,
    ) -> DMatrix<C> {
        let h = t / substeps as f64;
        let mut r = rho.clone();
        for _ in 0..substeps {
            let k1 = self.rhs_controls(&r, lambda);
            let k2 = self.rhs_controls(&(&r + &k1 * C::new(h / 2.0, 0.0)), lambda);
            let k3 = self.rhs_controls(&(&r + &k2 * C::new(h / 2.0, 0.0)), lambda);
            let k4 = self.rhs_controls(&(&r + &k3 * C::new(h, 0.0)), lambda);
            r += (k1 + k2 * C::new(2.0, 0.0) + k3 * C::new(2.0, 0.0) + k4) * C::new(h / 6.0, 0.0);
        }
        r
    }
}

/// Largest dimension a [`Propagator`] integrates as superoperators (`dim^4` entries each);
/// above it, it integrates the matrices ([`Lindblad::evolve`]).
pub const MAX_SUPEROPERATOR_DIM: usize = 16;

/// The Lindblad evolution for predicting a small system's state many times per step (a policy's
/// delay compensation, its lookahead): up to [`MAX_SUPEROPERATOR_DIM`] as superoperators on
/// `vec(rho)` (column-major), `L(lambda) = L0 + lambda L1`, RK4 on vectors of length `dim^2`
/// without allocating; above it on the matrices.
#[derive(Clone, Debug)]
pub struct Propagator {
    lindblad: Lindblad,
    superop: Option<Superoperator>,
}

impl Propagator {
    /// The propagator of `lindblad`.
    pub fn new(lindblad: Lindblad) -> Self {
        let superop =
            (lindblad.h0.nrows() <= MAX_SUPEROPERATOR_DIM).then(|| Superoperator::new(&lindblad));
        Self { lindblad, superop }
    }

    /// Evolves `rho` in place for time `t` under constant `lambda` with `substeps` RK4 steps.
    pub fn evolve(&mut self, rho: &mut DMatrix<C>, lambda: f64, t: f64, substeps: usize) {
        self.evolve_controls(rho, &[lambda], t, substeps)
    }

    /// [`Propagator::evolve`] under one value per control Hamiltonian (controls past the given
    /// ones are 0).
    pub fn evolve_controls(
        &mut self,
        rho: &mut DMatrix<C>,
        lambda: &[f64],
        t: f64,
        substeps: usize,
    ) {
        match &mut self.superop {
            Some(s) => s.evolve(rho, lambda, t, substeps),
            None => *rho = self.lindblad.evolve_controls(rho, lambda, t, substeps),
        }
    }
}

/// The superoperator form of a [`Lindblad`] generator with its scratch.
#[derive(Clone, Debug)]
struct Superoperator {
    l0: DMatrix<C>,
    /// Per control Hamiltonian, `-i[H_k, .]`.
    l1: Vec<DMatrix<C>>,
    l: DMatrix<C>,
    k: [nalgebra::DVector<C>; 4],
    tmp: nalgebra::DVector<C>,
}

impl Superoperator {
    fn new(lindblad: &Lindblad) -> Self {
        let d = lindblad.h0.nrows();
        let n = d * d;
        let mut l0 = DMatrix::zeros(n, n);
        let mut l1 = vec![DMatrix::zeros(n, n); lindblad.h1.len()];
        let minus_i = C::new(0.0, -1.0);
        for k in 0..n {
            let mut e = DMatrix::<C>::zeros(d, d);
            e[k] = C::new(1.0, 0.0);
            let r0 = lindblad.rhs_controls(&e, &[]);
            l0.column_mut(k).copy_from_slice(r0.as_slice());
            for (l, h) in l1.iter_mut().zip(&lindblad.h1) {
                let r1 = (h * &e - &e * h) * minus_i;
                l.column_mut(k).copy_from_slice(r1.as_slice());
            }
        }
        let zero = nalgebra::DVector::zeros(n);
        Self {
            l: l0.clone(),
            l0,
            l1,
            k: [zero.clone(), zero.clone(), zero.clone(), zero.clone()],
            tmp: zero,
        }
    }

    fn evolve(&mut self, rho: &mut DMatrix<C>, lambda: &[f64], t: f64, substeps: usize) {
        self.l.copy_from(&self.l0);
        for (lk, v) in self.l1.iter().zip(lambda) {
            let lam = C::new(*v, 0.0);
            self.l.zip_apply(lk, |l, b| *l += lam * b);
        }
        let h = t / substeps as f64;
        let v = rho.as_mut_slice();
        let Self { l, k, tmp, .. } = self;
        for _ in 0..substeps {
            for (s, stage) in [0.0, 0.5, 0.5, 1.0].into_iter().enumerate() {
                tmp.as_mut_slice().copy_from_slice(v);
                let (done, rest) = k.split_at_mut(s);
                if let Some(prev) = done.last() {
                    tmp.axpy(C::new(stage * h, 0.0), prev, C::new(1.0, 0.0));
                }
                l.mul_to(tmp, &mut rest[0]);
            }
            for (i, x) in v.iter_mut().enumerate() {
                *x += (k[0][i] + k[1][i] * 2.0 + k[2][i] * 2.0 + k[3][i]) * (h / 6.0);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::models::{Qubit, QubitParams};
    use crate::state::State;

    #[test]
    fn undriven_decay_matches_the_analytic_solution() {
        // With H = 0 and c = sqrt(kappa) sigma_-: rho_11(t) = rho_11(0) e^{-kappa t} and the
        // coherence decays as e^{-kappa t / 2}.
        let kappa = 0.8;
        let q = Qubit::new(QubitParams {
            kappa,
            eta: 1.0,
            ..Default::default()
        })
        .unwrap();
        let l = Lindblad::new(&q);
        let rho0 = State::from_bloch([0.6, 0.0, -0.8]).unwrap().to_density();
        let t = 1.7;
        let r = l.evolve(&rho0, 0.0, t, 400);
        assert!((r[(1, 1)].re - 0.9 * (-kappa * t).exp()).abs() < 1e-11);
        assert!((r[(1, 0)].re - 0.3 * (-kappa * t / 2.0).exp()).abs() < 1e-11);
        assert!((r.trace().re - 1.0).abs() < 1e-13);
    }

    /// The superoperator form integrates the same equation as the matrix form.
    #[test]
    fn the_propagator_is_the_matrix_evolution() {
        let q = Qubit::new(QubitParams {
            eps: 0.4,
            eta: 0.6,
            phi: 0.3,
            ..Default::default()
        })
        .unwrap();
        let l = Lindblad::new(&q);
        let rho0 = State::from_bloch([0.3, -0.2, 0.5]).unwrap().to_density();
        let mut p = Propagator::new(l.clone());
        assert!(p.superop.is_some());
        let mut rho = rho0.clone();
        for lambda in [1.5, -0.7] {
            p.evolve(&mut rho, lambda, 0.3, 20);
        }
        let want = l.evolve(&l.evolve(&rho0, 1.5, 0.3, 20), -0.7, 0.3, 20);
        assert!((&rho - &want).norm() < 1e-13, "{}", (&rho - &want).norm());
    }
}
