//! Exact diagonalisation: ground energy, gap and ground state of `H(lambda)`.
//!
//! Dense Hermitian eigen-decomposition up to [`DENSE_LIMIT`] (real symmetric when `H` is real,
//! as for every shipped model), Lanczos with full re-orthogonalisation above it. Lanczos finds
//! each eigenvalue once, so for a degenerate ground level it reports the gap to the next
//! distinct level.

use crate::error::{PhysicsError, Result};
use crate::models::Model;
use crate::noise::WienerNoise;
use crate::sparse::SparseOp;
use nalgebra::{DMatrix, DVector, SymmetricEigen};
use num_complex::Complex64;

type C = Complex64;

/// Largest dimension diagonalised densely.
pub const DENSE_LIMIT: usize = 1024;

/// The low end of a spectrum.
#[derive(Clone, Debug)]
pub struct Spectrum {
    /// Lowest eigenvalue `E_0`.
    pub ground_energy: f64,
    /// `E_1 - E_0` (0 for a degenerate ground level found densely).
    pub gap: f64,
    /// A normalised eigenvector of `E_0`.
    pub ground_state: DVector<C>,
}

/// The ground state of `model`'s `H(lambda)`.
pub fn ground_state(model: &dyn Model, lambda: f64) -> Result<Spectrum> {
    lowest(&model.hamiltonian(lambda))
}

/// The low end of the spectrum of a Hermitian operator, dense or Lanczos by size.
pub fn lowest(h: &SparseOp) -> Result<Spectrum> {
    if h.dim() == 0 {
        return Err(PhysicsError::Numerical("empty operator".into()));
    }
    if h.dim() <= DENSE_LIMIT {
        dense(h)
    } else {
        lanczos(h, 400, 1e-10)
    }
}

/// Dense diagonalisation.
pub fn dense(h: &SparseOp) -> Result<Spectrum> {
    let n = h.dim();
    let is_real = h.triplets().all(|(_, _, v)| v.im == 0.0);
    let (mut pairs, vecs): (Vec<(f64, usize)>, DMatrix<C>) = if is_real {
        let m = DMatrix::from_fn(n, n, |_, _| 0.0);
        let mut m = m;
        for (r, c, v) in h.triplets() {
            m[(r, c)] = v.re;
        }
        let eig = SymmetricEigen::new(m);
        let pairs = eig.eigenvalues.iter().copied().zip(0..).collect();
        (pairs, eig.eigenvectors.map(|x| C::new(x, 0.0)))
    } else {
        let eig = SymmetricEigen::new(h.to_dense());
        let pairs = eig.eigenvalues.iter().copied().zip(0..).collect();
        (pairs, eig.eigenvectors)
    };
    pairs.sort_by(|a, b| a.0.total_cmp(&b.0));
    let (e0, k0) = pairs[0];
    let gap = pairs.get(1).map_or(0.0, |p| p.0 - e0);
    let v = vecs.column(k0).into_owned();
    let norm = v.norm();
    Ok(Spectrum {
        ground_energy: e0,
        gap,
        ground_state: v.unscale(norm),
    })
}

/// Lanczos with full re-orthogonalisation, at most `max_iter` vectors, stopping when the two
/// lowest Ritz pairs have residual norms below `tol * max(1, |E|)`.
pub fn lanczos(h: &SparseOp, max_iter: usize, tol: f64) -> Result<Spectrum> {
    let n = h.dim();
    let m_max = max_iter.min(n);
    // A fixed pseudo-random start vector: deterministic, and not orthogonal to the ground state
    // with probability one.
    let mut noise = WienerNoise::new(0x5eed_1a2c, 0, 1.0);
    let mut v = DVector::from_fn(n, |_, _| {
        C::new(noise.standard_normal(), noise.standard_normal())
    });
    v.unscale_mut(v.norm());
    let mut basis: Vec<DVector<C>> = vec![v];
    let mut alpha: Vec<f64> = Vec::new();
    let mut beta: Vec<f64> = Vec::new();
    let mut w = DVector::zeros(n);
    loop {
        let j = basis.len() - 1;
        h.mul_vec_into(basis[j].as_slice(), w.as_mut_slice());
        alpha.push(basis[j].dotc(&w).re);
        // Full re-orthogonalisation, twice (classical Gram-Schmidt is unstable once).
        for _ in 0..2 {
            for b in &basis {
                let p = b.dotc(&w);
                w.axpy(-p, b, C::new(1.0, 0.0));
            }
        }
        let b = w.norm();
        let m = alpha.len();
        let done = m == m_max || b < 1e-14;
        if done || m.is_multiple_of(10) {
            let t = DMatrix::from_fn(m, m, |r, c| {
                if r == c {
                    alpha[r]
                } else if r + 1 == c || c + 1 == r {
                    beta[r.min(c)]
                } else {
                    0.0
                }
            });
            let eig = SymmetricEigen::new(t);
            let mut order: Vec<usize> = (0..m).collect();
            order.sort_by(|&a, &b| eig.eigenvalues[a].total_cmp(&eig.eigenvalues[b]));
            let residual = |k: usize| b * eig.eigenvectors[(m - 1, k)].abs();
            let wanted = order.len().min(2);
            let converged = order[..wanted]
                .iter()
                .all(|&k| residual(k) < tol * eig.eigenvalues[k].abs().max(1.0));
            if converged || done {
                if !converged && b >= 1e-14 {
                    return Err(PhysicsError::Numerical(format!(
                        "Lanczos did not converge in {m} iterations"
                    )));
                }
                let k0 = order[0];
                let mut g = DVector::zeros(n);
                for (i, bv) in basis.iter().enumerate() {
                    g.axpy(C::new(eig.eigenvectors[(i, k0)], 0.0), bv, C::new(1.0, 0.0));
                }
                let norm = g.norm();
                let e0 = eig.eigenvalues[k0];
                let gap = order.get(1).map_or(0.0, |&k1| eig.eigenvalues[k1] - e0);
                return Ok(Spectrum {
                    ground_energy: e0,
                    gap,
                    ground_state: g.unscale(norm),
                });
            }
        }
        beta.push(b);
        basis.push(w.unscale(b));
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::models::{IsingChain, IsingParams, Qubit, QubitParams};

    #[test]
    fn qubit_ground_energy_is_minus_half_the_field() {
        // H = eps/2 sz + lambda/2 sx has eigenvalues +-sqrt(eps^2 + lambda^2)/2.
        let q = Qubit::new(QubitParams {
            eps: 0.6,
            ..Default::default()
        })
        .unwrap();
        let s = ground_state(&q, 0.8).unwrap();
        assert!((s.ground_energy + 0.5).abs() < 1e-14);
        assert!((s.gap - 1.0).abs() < 1e-14);
    }

    #[test]
    fn lanczos_matches_dense_on_an_ising_chain() {
        let chain = IsingChain::new(IsingParams {
            n: 8,
            ..Default::default()
        })
        .unwrap();
        let h = chain.hamiltonian(chain.params().lambda_t);
        let d = dense(&h).unwrap();
        let l = lanczos(&h, 300, 1e-11).unwrap();
        assert!((d.ground_energy - l.ground_energy).abs() < 1e-9 * d.ground_energy.abs());
        assert!((d.gap - l.gap).abs() < 1e-7 * d.ground_energy.abs());
        assert!((d.ground_state.dotc(&l.ground_state).norm() - 1.0).abs() < 1e-8);
    }
}
