//! Quantum states: density matrices and state vectors.
//!
//! A [`State`] is either a density matrix `rho` (any efficiency) or a normalised state vector
//! `psi` (pure states at unit efficiency, the stochastic Schroedinger equation). Builders
//! validate their input: a state is Hermitian, of unit trace and positive.

use crate::error::{PhysicsError, Result};
use crate::sparse::SparseOp;
use nalgebra::{DMatrix, DVector};
use num_complex::Complex64;

/// Tolerance for validating normalisation, hermiticity and positivity of user-given states.
pub const STATE_TOLERANCE: f64 = 1e-9;

/// A quantum state of a finite-dimensional system.
#[derive(Clone, Debug, PartialEq)]
pub enum State {
    /// A density matrix.
    Density(DMatrix<Complex64>),
    /// A normalised state vector.
    Pure(DVector<Complex64>),
}

impl State {
    /// A qubit density matrix from its Bloch vector `(x, y, z) = (<sx>, <sy>, <sz>)`, `|r| <= 1`:
    /// `rho = (I + x sx + y sy + z sz) / 2`.
    pub fn from_bloch(r: [f64; 3]) -> Result<Self> {
        let norm = (r[0] * r[0] + r[1] * r[1] + r[2] * r[2]).sqrt();
        if !norm.is_finite() || norm > 1.0 + STATE_TOLERANCE {
            return Err(PhysicsError::InvalidState(format!(
                "Bloch vector {r:?} has length {norm}, which exceeds 1"
            )));
        }
        let [x, y, z] = r;
        Ok(State::Density(DMatrix::from_row_slice(
            2,
            2,
            &[
                Complex64::new((1.0 + z) / 2.0, 0.0),
                Complex64::new(x / 2.0, -y / 2.0),
                Complex64::new(x / 2.0, y / 2.0),
                Complex64::new((1.0 - z) / 2.0, 0.0),
            ],
        )))
    }

    /// A qubit from its Bloch vector `r`: the state vector when `|r| = 1` (within 1e-9), else
    /// the density matrix.
    pub fn qubit_from_bloch(r: [f64; 3]) -> Result<Self> {
        let len = (r[0] * r[0] + r[1] * r[1] + r[2] * r[2]).sqrt();
        if (len - 1.0).abs() < 1e-9 {
            State::pure_from_bloch(r)
        } else {
            State::from_bloch(r)
        }
    }

    /// A pure qubit state vector with Bloch vector `n` (`|n| = 1`), up to a global phase:
    /// `cos(theta/2)|0> + e^{i phi} sin(theta/2)|1>`.
    pub fn pure_from_bloch(n: [f64; 3]) -> Result<Self> {
        let norm = (n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt();
        if !norm.is_finite() || (norm - 1.0).abs() > 1e-6 {
            return Err(PhysicsError::InvalidState(format!(
                "a pure state needs a unit Bloch vector; {n:?} has length {norm}"
            )));
        }
        let theta = (n[2] / norm).clamp(-1.0, 1.0).acos();
        let phi = n[1].atan2(n[0]);
        Ok(State::Pure(DVector::from_vec(vec![
            Complex64::new((theta / 2.0).cos(), 0.0),
            Complex64::from_polar((theta / 2.0).sin(), phi),
        ])))
    }

    /// A pure state from its amplitudes, which must be normalised.
    pub fn pure(amplitudes: Vec<Complex64>) -> Result<Self> {
        let norm2: f64 = amplitudes.iter().map(|a| a.norm_sqr()).sum();
        if amplitudes.is_empty() || !norm2.is_finite() || (norm2 - 1.0).abs() > STATE_TOLERANCE {
            return Err(PhysicsError::InvalidState(format!(
                "amplitudes have squared norm {norm2}, not 1"
            )));
        }
        Ok(State::Pure(DVector::from_vec(amplitudes)))
    }

    /// A density matrix from an explicit matrix, checked to be Hermitian, of unit trace and
    /// positive semi-definite (all within [`STATE_TOLERANCE`]).
    pub fn density(m: DMatrix<Complex64>) -> Result<Self> {
        if m.nrows() != m.ncols() || m.nrows() == 0 {
            return Err(PhysicsError::InvalidState(format!(
                "a density matrix is square; got {}x{}",
                m.nrows(),
                m.ncols()
            )));
        }
        if m.iter().any(|z| !z.re.is_finite() || !z.im.is_finite()) {
            return Err(PhysicsError::InvalidState(
                "matrix has non-finite entries".into(),
            ));
        }
        let herm = (&m - m.adjoint())
            .iter()
            .map(|z| z.norm())
            .fold(0.0, f64::max);
        if herm > STATE_TOLERANCE {
            return Err(PhysicsError::InvalidState(format!(
                "matrix is not Hermitian (max |rho - rho^dag| = {herm:e})"
            )));
        }
        let tr = m.trace();
        if (tr.re - 1.0).abs() > STATE_TOLERANCE || tr.im.abs() > STATE_TOLERANCE {
            return Err(PhysicsError::InvalidState(format!("trace is {tr}, not 1")));
        }
        let s = State::Density(m);
        let min = s.min_eigenvalue();
        if min < -STATE_TOLERANCE {
            return Err(PhysicsError::InvalidState(format!(
                "matrix is not positive (smallest eigenvalue {min:e})"
            )));
        }
        Ok(s)
    }

    /// The maximally mixed state `I / dim`.
    pub fn maximally_mixed(dim: usize) -> Self {
        State::Density(DMatrix::identity(dim, dim) * Complex64::new(1.0 / dim as f64, 0.0))
    }

    /// The basis state |k> of a `dim`-dimensional space.
    pub fn basis(dim: usize, k: usize) -> Result<Self> {
        if k >= dim {
            return Err(PhysicsError::DimensionMismatch {
                expected: dim,
                got: k,
            });
        }
        let mut v = DVector::zeros(dim);
        v[k] = Complex64::new(1.0, 0.0);
        Ok(State::Pure(v))
    }

    /// Hilbert-space dimension.
    pub fn dim(&self) -> usize {
        match self {
            State::Density(m) => m.nrows(),
            State::Pure(v) => v.len(),
        }
    }

    /// `"density"` or `"pure"`.
    pub fn kind(&self) -> &'static str {
        match self {
            State::Density(_) => "density",
            State::Pure(_) => "pure",
        }
    }

    /// The density matrix of this state (`|psi><psi|` for a pure state).
    pub fn to_density(&self) -> DMatrix<Complex64> {
        match self {
            State::Density(m) => m.clone(),
            State::Pure(v) => v * v.adjoint(),
        }
    }

    /// This state as a density-matrix state.
    pub fn into_density(self) -> State {
        match self {
            State::Pure(_) => State::Density(self.to_density()),
            d => d,
        }
    }

    /// `Tr[rho]` (the squared norm for a state vector).
    pub fn trace(&self) -> f64 {
        match self {
            State::Density(m) => m.trace().re,
            State::Pure(v) => v.norm_squared(),
        }
    }

    /// Purity `Tr[rho^2]`.
    pub fn purity(&self) -> f64 {
        match self {
            State::Density(m) => m.iter().map(|z| z.norm_sqr()).sum(),
            State::Pure(v) => v.norm_squared().powi(2),
        }
    }

    /// Expectation value `Tr[op rho]` (or `<psi|op|psi>`).
    pub fn expect(&self, op: &SparseOp) -> Complex64 {
        match self {
            State::Density(m) => op.trace_with(m),
            State::Pure(v) => op.expect_vec(v.as_slice()),
        }
    }

    /// Fidelity with a pure target, `F = <psi_T| rho |psi_T>`.
    pub fn fidelity_pure(&self, target: &DVector<Complex64>) -> f64 {
        match self {
            State::Density(m) => (target.adjoint() * m * target)[(0, 0)].re,
            State::Pure(v) => target.dotc(v).norm_sqr(),
        }
    }

    /// Smallest eigenvalue of the density matrix (0 for a state vector): negative values mean
    /// a stepper lost positivity.
    pub fn min_eigenvalue(&self) -> f64 {
        match self {
            State::Density(m) => {
                let h = (m + m.adjoint()) * Complex64::new(0.5, 0.0);
                h.symmetric_eigenvalues()
                    .iter()
                    .copied()
                    .fold(f64::INFINITY, f64::min)
            }
            State::Pure(_) => 0.0,
        }
    }

    /// Largest entry-wise deviation from hermiticity (0 for a state vector).
    pub fn hermiticity_error(&self) -> f64 {
        match self {
            State::Density(m) => (m - m.adjoint())
                .iter()
                .map(|z| z.norm())
                .fold(0.0, f64::max),
            State::Pure(_) => 0.0,
        }
    }

    /// The tensor product `self (x) other`; pure if both are pure.
    pub fn tensor(&self, other: &State) -> State {
        match (self, other) {
            (State::Pure(a), State::Pure(b)) => State::Pure(a.kronecker(b)),
            _ => State::Density(self.to_density().kronecker(&other.to_density())),
        }
    }

    /// Bloch vector of a qubit state.
    pub fn bloch_vector(&self) -> Result<[f64; 3]> {
        if self.dim() != 2 {
            return Err(PhysicsError::DimensionMismatch {
                expected: 2,
                got: self.dim(),
            });
        }
        let r = self.to_density();
        Ok([
            2.0 * r[(1, 0)].re,
            2.0 * r[(1, 0)].im,
            (r[(0, 0)] - r[(1, 1)]).re,
        ])
    }
}

/// Which factor of a bipartite space `A (x) B` a partial trace keeps.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Keep {
    /// Keep `A` (trace out `B`).
    First,
    /// Keep `B` (trace out `A`).
    Second,
}

/// Partial trace of `rho` on `A (x) B` with `dim A = da`, `dim B = db`.
pub fn partial_trace(
    rho: &DMatrix<Complex64>,
    da: usize,
    db: usize,
    keep: Keep,
) -> Result<DMatrix<Complex64>> {
    if rho.nrows() != da * db || rho.ncols() != da * db {
        return Err(PhysicsError::DimensionMismatch {
            expected: da * db,
            got: rho.nrows(),
        });
    }
    Ok(match keep {
        Keep::First => DMatrix::from_fn(da, da, |i, j| {
            (0..db).map(|k| rho[(i * db + k, j * db + k)]).sum()
        }),
        Keep::Second => DMatrix::from_fn(db, db, |i, j| {
            (0..da).map(|k| rho[(k * db + i, k * db + j)]).sum()
        }),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::operators::{sigma_x, sigma_y, sigma_z};

    #[test]
    fn bloch_round_trip_and_expectations() {
        let r = [0.3, -0.4, 0.5];
        let s = State::from_bloch(r).unwrap();
        let got = s.bloch_vector().unwrap();
        for k in 0..3 {
            assert!((got[k] - r[k]).abs() < 1e-15);
        }
        assert!((s.expect(&sigma_x()).re - 0.3).abs() < 1e-15);
        assert!((s.expect(&sigma_y()).re + 0.4).abs() < 1e-15);
        assert!((s.expect(&sigma_z()).re - 0.5).abs() < 1e-15);
        assert!((s.purity() - (1.0 + 0.5f64) / 2.0).abs() < 1e-15);
        assert!(State::from_bloch([1.0, 1.0, 0.0]).is_err());
    }

    #[test]
    fn fidelity_to_y_target_is_one_plus_y_over_two() {
        // psi_T = (|0> + i|1>)/sqrt2 has Bloch vector (0, 1, 0): F = (1 + y)/2.
        let target = match State::pure_from_bloch([0.0, 1.0, 0.0]).unwrap() {
            State::Pure(v) => v,
            State::Density(_) => unreachable!(),
        };
        let h = std::f64::consts::FRAC_1_SQRT_2;
        assert!((target[1] - Complex64::new(0.0, h)).norm() < 1e-15);
        let s = State::from_bloch([0.2, 0.6, -0.1]).unwrap();
        assert!((s.fidelity_pure(&target) - 0.8).abs() < 1e-15);
    }

    #[test]
    fn density_validation_rejects_bad_matrices() {
        let c = |re: f64, im: f64| Complex64::new(re, im);
        // The paper's mixed example state is valid.
        let ok =
            DMatrix::from_row_slice(2, 2, &[c(0.6, 0.0), c(0.2, 0.1), c(0.2, -0.1), c(0.4, 0.0)]);
        assert!(State::density(ok).is_ok());
        let not_herm =
            DMatrix::from_row_slice(2, 2, &[c(0.6, 0.0), c(0.2, 0.1), c(0.2, 0.1), c(0.4, 0.0)]);
        assert!(State::density(not_herm).is_err());
        let bad_trace =
            DMatrix::from_row_slice(2, 2, &[c(0.7, 0.0), c(0.0, 0.0), c(0.0, 0.0), c(0.4, 0.0)]);
        assert!(State::density(bad_trace).is_err());
        let negative =
            DMatrix::from_row_slice(2, 2, &[c(1.2, 0.0), c(0.0, 0.0), c(0.0, 0.0), c(-0.2, 0.0)]);
        assert!(State::density(negative).is_err());
        assert!(State::pure(vec![c(1.0, 0.0), c(1.0, 0.0)]).is_err());
    }

    #[test]
    fn partial_trace_of_product_state_returns_factors() {
        let a = State::from_bloch([0.1, 0.2, 0.3]).unwrap();
        let b = State::maximally_mixed(3);
        let ab = a.tensor(&b).to_density();
        let ra = partial_trace(&ab, 2, 3, Keep::First).unwrap();
        let rb = partial_trace(&ab, 2, 3, Keep::Second).unwrap();
        assert!((ra - a.to_density()).norm() < 1e-15);
        assert!((rb - b.to_density()).norm() < 1e-15);
    }
}
