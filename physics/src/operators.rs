//! Standard operators in qloop's basis convention.
//!
//! Basis |0>, |1>; `sz = |0><0| - |1><1|`; `sigma_minus = |0><1|` takes |1> to |0>, so |0> is
//! the decay fixed point (QuTiP's `sigmaz()` and `destroy(2)`). Composite spaces are ordered as
//! Kronecker products with the first factor on the slowest index.

use crate::sparse::SparseOp;
use num_complex::Complex64;

const ZERO: Complex64 = Complex64::new(0.0, 0.0);
const ONE: Complex64 = Complex64::new(1.0, 0.0);
const I: Complex64 = Complex64::new(0.0, 1.0);

/// Pauli X.
pub fn sigma_x() -> SparseOp {
    SparseOp::from_triplets(2, [(0, 1, ONE), (1, 0, ONE)])
}

/// Pauli Y = [[0, -i], [i, 0]].
pub fn sigma_y() -> SparseOp {
    SparseOp::from_triplets(2, [(0, 1, -I), (1, 0, I)])
}

/// Pauli Z = |0><0| - |1><1|.
pub fn sigma_z() -> SparseOp {
    SparseOp::from_triplets(2, [(0, 0, ONE), (1, 1, -ONE)])
}

/// The lowering operator `sigma_- = |0><1|`.
pub fn sigma_minus() -> SparseOp {
    SparseOp::from_triplets(2, [(0, 1, ONE), (1, 0, ZERO)])
}

/// The annihilation operator `a` of a mode truncated to `d` Fock states: `a|n> = sqrt(n)|n-1>`.
pub fn destroy(d: usize) -> SparseOp {
    SparseOp::from_triplets(
        d,
        (1..d).map(|n| (n - 1, n, Complex64::new((n as f64).sqrt(), 0.0))),
    )
}

/// The number operator `a^dag a` of a mode truncated to `d` Fock states.
pub fn number(d: usize) -> SparseOp {
    SparseOp::diagonal(
        &(0..d)
            .map(|n| Complex64::new(n as f64, 0.0))
            .collect::<Vec<_>>(),
    )
}

/// Embeds a single-site operator `op` at site `site` of `n` qubits: `I (x) .. op .. (x) I`.
pub fn on_site(op: &SparseOp, site: usize, n: usize) -> SparseOp {
    assert!(site < n, "site {site} outside a chain of {n}");
    let left = SparseOp::identity(1 << site);
    let right = SparseOp::identity(1 << (n - site - 1));
    left.kron(op).kron(&right)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pauli_algebra_and_conventions() {
        let (x, y, z) = (sigma_x(), sigma_y(), sigma_z());
        // [sx, sy] = 2i sz
        let comm = x.mul(&y).add_scaled(&y.mul(&x), -ONE);
        assert_eq!(comm.to_dense(), z.scaled(2.0 * I).to_dense());
        // sigma_- takes |1> to |0>: column 1 has its entry in row 0.
        let sm = sigma_minus().to_dense();
        assert_eq!(sm[(0, 1)], ONE);
        assert_eq!(sm[(1, 0)], ZERO);
        // sigma_- = (sx + i sy)/2 in this convention.
        let from_paulis = x.add_scaled(&y, I).scaled(Complex64::new(0.5, 0.0));
        assert_eq!(from_paulis.to_dense(), sm);
        // destroy(2) equals sigma_- (QuTiP convention).
        assert_eq!(destroy(2).to_dense(), sm);
    }

    #[test]
    fn ladder_operators_commute_to_identity_below_cutoff() {
        let d = 5;
        let a = destroy(d);
        let comm = a
            .mul(&a.adjoint())
            .add_scaled(&a.adjoint().mul(&a), -ONE)
            .to_dense();
        for n in 0..d - 1 {
            assert!((comm[(n, n)] - ONE).norm() < 1e-14);
        }
        assert!((a.adjoint().mul(&a).to_dense() - number(d).to_dense()).norm() < 1e-14);
    }

    #[test]
    fn on_site_places_operator_on_the_right_factor() {
        // Site 0 is the slowest index: sz on site 0 of 2 is diag(1, 1, -1, -1).
        let z0 = on_site(&sigma_z(), 0, 2).to_dense();
        let diag: Vec<f64> = (0..4).map(|i| z0[(i, i)].re).collect();
        assert_eq!(diag, vec![1.0, 1.0, -1.0, -1.0]);
    }
}
