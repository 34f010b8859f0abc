//! A target carried by the drift: `psi_T(t) = exp(-i H_drift t) psi_T(0)`, the reference that a
//! driven system should follow rather than a state to hold (stabilised Rabi oscillations: the
//! drive rotates the qubit, and feedback keeps it in phase with a clock that rotates alike).
//! `exp(-i H_drift t)` comes from one dense eigendecomposition of `H_drift`.

use crate::error::{PhysicsError, Result};
use crate::models::Model;
use nalgebra::{DMatrix, DVector, SymmetricEigen};
use num_complex::Complex64;

type C = Complex64;

/// Largest dimension whose drift a target follows (one dense eigendecomposition).
pub const MAX_DRIFT_FRAME_DIM: usize = 64;

/// `exp(-i H_drift t)` of one model, for any `t`.
#[derive(Clone, Debug)]
pub struct DriftFrame {
    vectors: DMatrix<C>,
    values: DVector<f64>,
}

impl DriftFrame {
    /// The frame of `model`'s drift; refused above [`MAX_DRIFT_FRAME_DIM`].
    pub fn of(model: &dyn Model) -> Result<Self> {
        if model.dim() > MAX_DRIFT_FRAME_DIM {
            return Err(PhysicsError::InvalidModel(format!(
                "a target that follows the drift needs a model of dimension <= {MAX_DRIFT_FRAME_DIM}; {} has {}",
                model.name(),
                model.dim()
            )));
        }
        let eig = SymmetricEigen::new(model.h_drift().to_dense());
        Ok(Self {
            vectors: eig.eigenvectors,
            values: eig.eigenvalues,
        })
    }

    /// `exp(-i H_drift t) psi`.
    pub fn carry(&self, psi: &DVector<C>, t: f64) -> DVector<C> {
        let mut c = self.vectors.adjoint() * psi;
        for (z, e) in c.iter_mut().zip(self.values.iter()) {
            *z *= C::from_polar(1.0, -e * t);
        }
        &self.vectors * c
    }

    /// The Bloch vector `n` of a qubit state carried for time `t` (a two-level model).
    pub fn carry_bloch(&self, n: [f64; 3], t: f64) -> Result<[f64; 3]> {
        if self.values.len() != 2 {
            return Err(PhysicsError::InvalidState(format!(
                "a Bloch-vector target follows the drift of a bare qubit (dimension 2), not of dimension {}; give the target's amplitudes",
                self.values.len()
            )));
        }
        let crate::State::Pure(psi) = crate::State::pure_from_bloch(n)? else {
            unreachable!("pure_from_bloch gives a state vector")
        };
        crate::State::Pure(self.carry(&psi, t)).bloch_vector()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::models::{Qubit, QubitParams};

    #[test]
    fn a_qubit_target_precesses_about_the_drift_axis() {
        // H_drift = eps/2 sz: the Bloch vector precesses about z at the angular rate eps.
        let eps = 1.3;
        let q = Qubit::new(QubitParams {
            eps,
            ..Default::default()
        })
        .unwrap();
        let frame = DriftFrame::of(&q).unwrap();
        for t in [0.0, 0.4, 2.0] {
            let n = frame.carry_bloch([1.0, 0.0, 0.0], t).unwrap();
            let want = [(eps * t).cos(), (eps * t).sin(), 0.0];
            for i in 0..3 {
                assert!((n[i] - want[i]).abs() < 1e-12, "t = {t}: {n:?} vs {want:?}");
            }
        }
    }
}
