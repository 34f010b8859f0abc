//! Qubit coupled to a damped cavity mode whose output is measured (docs/physics.md, system 2; a
//! "reaction coordinate" embedding of a structured bath):
//! `H(lambda) = eps/2 sz + lambda/2 sx + Omega a^dag a + g sz (a + a^dag)`,
//! `c = sqrt(kappa) e^{-i phi} a`. Space ordering: qubit (x) mode, the mode truncated to `d`.

use super::{Channel, Model, channel_prefactor, check_eta, check_finite, check_rate};
use crate::error::{PhysicsError, Result};
use crate::operators::{destroy, number, sigma_x, sigma_y, sigma_z};
use crate::sparse::SparseOp;
use num_complex::Complex64;
use serde::{Deserialize, Serialize};

/// Largest mode truncation accepted (the density matrix grows as `(2d)^2`).
pub const MAX_MODE_DIM: usize = 64;

/// Parameters of the qubit + cavity-mode model.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct QubitCavityParams {
    /// Qubit detuning `eps`.
    pub eps: f64,
    /// Cavity decay rate `kappa` (the measured channel is `sqrt(kappa) a`).
    pub kappa: f64,
    /// Detection efficiency `eta` in (0, 1].
    pub eta: f64,
    /// Local-oscillator phase `phi`.
    pub phi: f64,
    /// Mode frequency `Omega`.
    pub omega: f64,
    /// Qubit-mode coupling `g` of `g sz (a + a^dag)`.
    pub g: f64,
    /// Fock-space truncation `d >= 2` of the mode.
    pub d: usize,
}

impl Default for QubitCavityParams {
    /// The source paper's non-Markovian scenario: g = 0.5, d = 6, Omega = 1, kappa = 0.2,
    /// eta = 0.7, eps = 0.
    fn default() -> Self {
        Self {
            eps: 0.0,
            kappa: 0.2,
            eta: 0.7,
            phi: 0.0,
            omega: 1.0,
            g: 0.5,
            d: 6,
        }
    }
}

impl QubitCavityParams {
    /// Checks every parameter: finite, `kappa >= 0`, `eta` in (0, 1], `d` in
    /// `2..=`[`MAX_MODE_DIM`].
    pub fn validate(&self) -> Result<()> {
        check_finite("eps", self.eps)?;
        check_rate("kappa", self.kappa)?;
        check_eta(self.eta)?;
        check_finite("phi", self.phi)?;
        check_finite("omega", self.omega)?;
        check_finite("g", self.g)?;
        if !(2..=MAX_MODE_DIM).contains(&self.d) {
            return Err(PhysicsError::InvalidParameter {
                name: "d",
                value: self.d as f64,
                reason: "mode truncation must lie in 2..=64",
            });
        }
        Ok(())
    }
}

/// The qubit + cavity model with its operators built.
#[derive(Clone, Debug)]
pub struct QubitCavity {
    params: QubitCavityParams,
    h_drift: SparseOp,
    h_control: SparseOp,
    channels: Vec<Channel>,
    observables: Vec<(String, SparseOp)>,
}

impl QubitCavity {
    /// Validates `params` and builds the operators.
    pub fn new(params: QubitCavityParams) -> Result<Self> {
        params.validate()?;
        let d = params.d;
        let iq = SparseOp::identity(2);
        let im = SparseOp::identity(d);
        let a = destroy(d);
        let x_mode = a.add_scaled(&a.adjoint(), Complex64::new(1.0, 0.0));
        let half = Complex64::new(0.5, 0.0);
        let h_drift = sigma_z()
            .kron(&im)
            .scaled(half * params.eps)
            .add_scaled(&iq.kron(&number(d)), Complex64::new(params.omega, 0.0))
            .add_scaled(&sigma_z().kron(&x_mode), Complex64::new(params.g, 0.0));
        Ok(Self {
            h_drift,
            h_control: sigma_x().kron(&im).scaled(half),
            channels: vec![Channel {
                op: iq
                    .kron(&a)
                    .scaled(channel_prefactor(params.kappa, params.phi)),
                eta: params.eta,
            }],
            observables: vec![
                ("sx".into(), sigma_x().kron(&im)),
                ("sy".into(), sigma_y().kron(&im)),
                ("sz".into(), sigma_z().kron(&im)),
            ],
            params,
        })
    }

    /// The parameters.
    pub fn params(&self) -> &QubitCavityParams {
        &self.params
    }
}

impl Model for QubitCavity {
    fn name(&self) -> &str {
        "qubit-cavity"
    }
    fn dim(&self) -> usize {
        2 * self.params.d
    }
    fn h_drift(&self) -> &SparseOp {
        &self.h_drift
    }
    fn h_control(&self) -> &SparseOp {
        &self.h_control
    }
    fn channels(&self) -> &[Channel] {
        &self.channels
    }
    fn observables(&self) -> &[(String, SparseOp)] {
        &self.observables
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rejects_small_truncation_and_bad_rates() {
        assert!(
            QubitCavity::new(QubitCavityParams {
                d: 1,
                ..Default::default()
            })
            .is_err()
        );
        assert!(
            QubitCavity::new(QubitCavityParams {
                kappa: -0.1,
                ..Default::default()
            })
            .is_err()
        );
        assert!(
            QubitCavity::new(QubitCavityParams {
                eta: 0.0,
                ..Default::default()
            })
            .is_err()
        );
    }

    #[test]
    fn uncoupled_spectrum_is_qubit_plus_oscillator() {
        let m = QubitCavity::new(QubitCavityParams {
            g: 0.0,
            eps: 0.3,
            omega: 1.5,
            d: 4,
            ..Default::default()
        })
        .unwrap();
        let h = m.hamiltonian(0.0).to_dense();
        // |q=1, n=2> has energy -eps/2 + 2 Omega.
        let idx = 4 + 2;
        assert!((h[(idx, idx)].re - (-0.15 + 3.0)).abs() < 1e-14);
        assert!(m.hamiltonian(0.7).hermiticity_error() < 1e-15);
    }
}
