//! Driven qubit measured on its decay channel (docs/physics.md, system 1):
//! `H(lambda) = eps/2 sz + lambda/2 sx`, `c = sqrt(kappa) e^{-i phi} sigma_-`.

use super::{Channel, Model, channel_prefactor, check_eta, check_finite, check_rate};
use crate::error::Result;
use crate::operators::{sigma_minus, sigma_x, sigma_y, sigma_z};
use crate::sparse::SparseOp;
use num_complex::Complex64;
use serde::{Deserialize, Serialize};

/// Parameters of the driven, measured qubit.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct QubitParams {
    /// Detuning (bias) `eps` of `eps/2 sz`.
    pub eps: f64,
    /// Decay rate `kappa` of the measured channel `sqrt(kappa) sigma_-`.
    pub kappa: f64,
    /// Detection efficiency `eta` in (0, 1].
    pub eta: f64,
    /// Local-oscillator phase `phi` (0: the x quadrature; pi/2: the y quadrature).
    pub phi: f64,
}

impl Default for QubitParams {
    /// The source paper's training scenario (Fig. 2): eps = 0, kappa = 1, eta = 0.7, phi = 0.
    fn default() -> Self {
        Self {
            eps: 0.0,
            kappa: 1.0,
            eta: 0.7,
            phi: 0.0,
        }
    }
}

impl QubitParams {
    /// Checks every parameter: finite, `kappa >= 0`, `eta` in (0, 1].
    pub fn validate(&self) -> Result<()> {
        check_finite("eps", self.eps)?;
        check_rate("kappa", self.kappa)?;
        check_eta(self.eta)?;
        check_finite("phi", self.phi)
    }
}

/// The qubit model with its operators built.
#[derive(Clone, Debug)]
pub struct Qubit {
    params: QubitParams,
    h_drift: SparseOp,
    h_control: SparseOp,
    channels: Vec<Channel>,
    observables: Vec<(String, SparseOp)>,
}

impl Qubit {
    /// Validates `params` and builds the operators.
    pub fn new(params: QubitParams) -> Result<Self> {
        params.validate()?;
        let half = Complex64::new(0.5, 0.0);
        Ok(Self {
            h_drift: sigma_z().scaled(half * params.eps),
            h_control: sigma_x().scaled(half),
            channels: vec![Channel {
                op: sigma_minus().scaled(channel_prefactor(params.kappa, params.phi)),
                eta: params.eta,
            }],
            observables: vec![
                ("sx".into(), sigma_x()),
                ("sy".into(), sigma_y()),
                ("sz".into(), sigma_z()),
            ],
            params,
        })
    }

    /// The parameters.
    pub fn params(&self) -> &QubitParams {
        &self.params
    }
}

impl Model for Qubit {
    fn name(&self) -> &str {
        "qubit"
    }
    fn dim(&self) -> usize {
        2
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
    use crate::error::PhysicsError;

    #[test]
    fn rejects_invalid_parameters() {
        for eta in [0.0, -0.1, 1.5, f64::NAN] {
            let err = Qubit::new(QubitParams {
                eta,
                ..Default::default()
            })
            .unwrap_err();
            assert!(
                matches!(err, PhysicsError::InvalidParameter { name: "eta", .. }),
                "{err}"
            );
        }
        let err = Qubit::new(QubitParams {
            kappa: -1.0,
            ..Default::default()
        })
        .unwrap_err();
        assert!(matches!(
            err,
            PhysicsError::InvalidParameter { name: "kappa", .. }
        ));
        assert!(
            Qubit::new(QubitParams {
                eta: 1.0,
                ..Default::default()
            })
            .is_ok()
        );
    }

    #[test]
    fn hamiltonian_and_channel_follow_conventions() {
        let q = Qubit::new(QubitParams {
            eps: 0.5,
            kappa: 4.0,
            phi: std::f64::consts::FRAC_PI_2,
            ..Default::default()
        })
        .unwrap();
        let h = q.hamiltonian(2.0).to_dense();
        // eps/2 sz + lambda/2 sx with eps = 0.5, lambda = 2.
        assert!((h[(0, 0)].re - 0.25).abs() < 1e-15 && (h[(1, 1)].re + 0.25).abs() < 1e-15);
        assert!((h[(0, 1)].re - 1.0).abs() < 1e-15);
        // c = sqrt(kappa) e^{-i pi/2} sigma_- = -2i |0><1|.
        let c = q.channels()[0].op.to_dense();
        assert!((c[(0, 1)] - Complex64::new(0.0, -2.0)).norm() < 1e-15);
    }
}
