//! A target carried by the drift: `psi_T(t) = exp(-i H_drift t) psi_T(0)`, the reference that a
//! driven system should follow rather than a state to hold (stabilised Rabi oscillations: the
//! drive rotates the qubit, and feedback keeps it in phase with a clock that rotates alike).
//! `exp(-i H_drift t)` comes from one dense eigendecomposition of `H_drift`.

use crate::ensemble::Target;
use crate::error::{PhysicsError, Result};
use crate::models::Model;
use crate::state::State;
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
}

/// A target carried by the drift: its state at time 0 and `exp(-i H_drift t)`, shared by the
/// simulator's probe and the rules that aim at it.
#[derive(Clone, Debug)]
pub struct MovingTarget {
    psi: DVector<C>,
    frame: DriftFrame,
}

impl MovingTarget {
    /// `target` carried by `model`'s drift. A Bloch-vector target follows the drift of a bare
    /// qubit (a two-level model) only.
    pub fn new(model: &dyn Model, target: &Target) -> Result<Self> {
        let frame = DriftFrame::of(model)?;
        let psi = match target {
            Target::Bloch(n) => {
                if model.dim() != 2 {
                    return Err(PhysicsError::InvalidState(format!(
                        "a Bloch-vector target follows the drift of a bare qubit (dimension 2), not of dimension {}; give the target's amplitudes",
                        model.dim()
                    )));
                }
                let State::Pure(psi) = State::pure_from_bloch(*n)? else {
                    unreachable!("pure_from_bloch gives a state vector")
                };
                psi
            }
            Target::Pure(v) if v.len() != model.dim() => {
                return Err(PhysicsError::DimensionMismatch {
                    expected: model.dim(),
                    got: v.len(),
                });
            }
            Target::Pure(v) => v.clone(),
        };
        Ok(Self { psi, frame })
    }

    /// The target as it stands at time `t`.
    pub fn at(&self, t: f64) -> DVector<C> {
        self.frame.carry(&self.psi, t)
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
        let target = MovingTarget::new(&q, &Target::Bloch([1.0, 0.0, 0.0])).unwrap();
        for t in [0.0, 0.4, 2.0] {
            let n = State::Pure(target.at(t)).bloch_vector().unwrap();
            let want = [(eps * t).cos(), (eps * t).sin(), 0.0];
            for i in 0..3 {
                assert!((n[i] - want[i]).abs() < 1e-12, "t = {t}: {n:?} vs {want:?}");
            }
        }
    }
}
