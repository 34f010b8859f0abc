//! Deterministic Lindblad integration, the ensemble-mean reference of every stepper:
//! `d rho / dt = -i[H(lambda), rho] + sum_j D[c_j] rho`, `D[c] rho = c rho c^dag - {c^dag c, rho}/2`,
//! integrated with classical fourth-order Runge-Kutta on dense matrices.

use crate::models::Model;
use nalgebra::DMatrix;
use num_complex::Complex64;

type C = Complex64;

/// Dense Lindblad generator of a model.
#[derive(Clone, Debug)]
pub struct Lindblad {
    h0: DMatrix<C>,
    h1: DMatrix<C>,
    jumps: Vec<DMatrix<C>>,
}

impl Lindblad {
    /// Builds the dense generator (for small systems: it stores `dim x dim` matrices).
    pub fn new(model: &dyn Model) -> Self {
        Self {
            h0: model.h_drift().to_dense(),
            h1: model.h_control().to_dense(),
            jumps: model
                .channels()
                .iter()
                .map(|ch| &ch.op)
                .chain(model.dissipators())
                .map(|op| op.to_dense())
                .collect(),
        }
    }

    /// The right-hand side `L(rho)` under control `lambda`.
    pub fn rhs(&self, rho: &DMatrix<C>, lambda: f64) -> DMatrix<C> {
        let h = &self.h0 + &self.h1 * C::new(lambda, 0.0);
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
        let h = t / substeps as f64;
        let mut r = rho.clone();
        for _ in 0..substeps {
            let k1 = self.rhs(&r, lambda);
            let k2 = self.rhs(&(&r + &k1 * C::new(h / 2.0, 0.0)), lambda);
            let k3 = self.rhs(&(&r + &k2 * C::new(h / 2.0, 0.0)), lambda);
            let k4 = self.rhs(&(&r + &k3 * C::new(h, 0.0)), lambda);
            r += (k1 + k2 * C::new(2.0, 0.0) + k3 * C::new(2.0, 0.0) + k4) * C::new(h / 6.0, 0.0);
        }
        r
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
}
