//! Quantum systems under continuous homodyne measurement.
//!
//! Every model has a Hamiltonian affine in the control, `H(lambda) = H_drift + lambda H_control`,
//! and diffusive measurement channels `(c, eta)` where `c` already carries the local-oscillator
//! phase (`c e^{-i phi}`). One file per system.

mod custom;
mod ising;
mod qubit;
mod qubit_cavity;

pub use custom::{
    ChannelData, CustomModel, CustomSpec, MAX_CHANNELS, MAX_CUSTOM_DIM, MAX_ENTRIES,
    MAX_OBSERVABLES, ObservableData, OpData,
};
pub use ising::{IsingChain, IsingParams, MAX_SPINS, MeasurementNorm, PAPER_G};
pub use qubit::{Qubit, QubitParams};
pub use qubit_cavity::{MAX_MODE_DIM, QubitCavity, QubitCavityParams};

use crate::error::{Result, check};
use crate::sparse::SparseOp;
use num_complex::Complex64;
use serde::{Deserialize, Serialize};
use std::sync::Arc;

/// One diffusive measurement channel: `dr = Tr[(c + c^dag) rho] dt + dW / sqrt(eta)`.
#[derive(Clone, Debug, PartialEq)]
pub struct Channel {
    /// The measured operator `c`, including the local-oscillator phase factor `e^{-i phi}`.
    pub op: SparseOp,
    /// Detection efficiency in (0, 1].
    pub eta: f64,
}

/// A continuously measured quantum system with a control `lambda` (one value per control
/// Hamiltonian; most models have one).
pub trait Model: Send + Sync + std::fmt::Debug {
    /// Short name (`qubit`, `qubit-cavity`, `ising`, or a model file's name).
    fn name(&self) -> &str;
    /// Hilbert-space dimension.
    fn dim(&self) -> usize;
    /// `H(0)`.
    fn h_drift(&self) -> &SparseOp;
    /// `dH / dlambda`.
    fn h_control(&self) -> &SparseOp;
    /// The measurement channels.
    fn channels(&self) -> &[Channel];
    /// Unmeasured dissipators `L` (each adds `D[L] rho` to the master equation and nothing to
    /// the record): a qubit's T1 and T2, a mode's losses that nobody detects. None by default.
    fn dissipators(&self) -> &[SparseOp] {
        &[]
    }
    /// Named Hermitian observables reported per step: `sx`, `sy`, `sz` of the qubit (of the
    /// reduced qubit for the cavity model; averaged over sites for a chain).
    fn observables(&self) -> &[(String, SparseOp)];
    /// The control value whose Hamiltonian defines the reported energy, if the model has a
    /// fixed one (the Ising chain's `lambda_T`); `None` means the applied control.
    fn energy_control(&self) -> Option<f64> {
        None
    }
    /// Whether the first three observables are the Pauli expectations of one (possibly
    /// reduced) qubit, so a Bloch-vector target makes sense.
    fn has_qubit(&self) -> bool {
        true
    }
    /// The Hamiltonians of controls 2.. of a model with several (`H = H_drift + lambda_1
    /// H_control + sum_k lambda_k H_k`). None by default: one control.
    fn more_controls(&self) -> &[SparseOp] {
        &[]
    }
    /// How many control Hamiltonians the model has, `1..=`[`crate::MAX_CONTROLS`].
    fn controls(&self) -> usize {
        1 + self.more_controls().len()
    }
    /// `H(lambda) = H_drift + lambda H_control`.
    fn hamiltonian(&self, lambda: f64) -> SparseOp {
        self.h_drift()
            .add_scaled(self.h_control(), Complex64::new(lambda, 0.0))
    }
    /// `H = H_drift + sum_k lambda_k H_k` over the control Hamiltonians (`H_control` first);
    /// controls past the given ones are 0.
    fn hamiltonian_of(&self, lambda: &[f64]) -> SparseOp {
        let mut h = self.hamiltonian(lambda.first().copied().unwrap_or(0.0));
        for (hk, l) in self.more_controls().iter().zip(lambda.iter().skip(1)) {
            h = h.add_scaled(hk, Complex64::new(*l, 0.0));
        }
        h
    }
}

/// Every control Hamiltonian of `model`, in the order of its controls (`H_control` first).
pub fn control_hamiltonians(model: &dyn Model) -> impl Iterator<Item = &SparseOp> {
    std::iter::once(model.h_control()).chain(model.more_controls())
}

/// A model chosen by name with its parameters: the serde form used by configs and messages.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "model", rename_all = "kebab-case")]
pub enum ModelSpec {
    /// A driven qubit measured on its decay channel.
    Qubit(QubitParams),
    /// A qubit coupled to a damped cavity mode whose output is measured.
    QubitCavity(QubitCavityParams),
    /// The mixed-field Ising chain with a collective measurement.
    Ising(IsingParams),
    /// A model given by its operators (a model file's; shared, since specs are cloned per
    /// episode).
    Custom(Arc<CustomSpec>),
}

impl ModelSpec {
    /// The model's short name (`qubit`, `qubit-cavity`, `ising`, or a custom model's own).
    pub fn name(&self) -> &str {
        match self {
            ModelSpec::Qubit(_) => "qubit",
            ModelSpec::QubitCavity(_) => "qubit-cavity",
            ModelSpec::Ising(_) => "ising",
            ModelSpec::Custom(c) => &c.name,
        }
    }

    /// How many control Hamiltonians the model has.
    pub fn controls(&self) -> usize {
        match self {
            ModelSpec::Custom(c) => 1 + c.more_controls.len(),
            _ => 1,
        }
    }

    /// How many record channels the model's measurement has (one increment each per step).
    pub fn channels(&self) -> usize {
        match self {
            ModelSpec::Custom(c) => c.channels.len(),
            _ => 1,
        }
    }

    /// Checks the parameters without building anything (see each model's `validate`).
    pub fn validate(&self) -> Result<()> {
        match self {
            ModelSpec::Qubit(p) => p.validate(),
            ModelSpec::QubitCavity(p) => p.validate(),
            ModelSpec::Ising(p) => p.validate(),
            ModelSpec::Custom(c) => c.validate(),
        }
    }

    /// Validates the parameters and builds the model's operators.
    pub fn build(&self) -> Result<Box<dyn Model>> {
        Ok(match self {
            ModelSpec::Qubit(p) => Box::new(Qubit::new(p.clone())?),
            ModelSpec::QubitCavity(p) => Box::new(QubitCavity::new(p.clone())?),
            ModelSpec::Ising(p) => Box::new(IsingChain::new(p.clone())?),
            ModelSpec::Custom(c) => Box::new(CustomModel::new(c)?),
        })
    }
}

/// Checks a detection efficiency: `0 < eta <= 1`.
pub(crate) fn check_eta(eta: f64) -> Result<()> {
    check(
        "eta",
        eta,
        eta > 0.0 && eta <= 1.0,
        "efficiency must lie in (0, 1]",
    )
}

/// Checks a rate: finite and `>= 0`.
pub(crate) fn check_rate(name: &'static str, v: f64) -> Result<()> {
    check(name, v, v >= 0.0, "must be finite and non-negative")
}

/// Checks a real parameter: finite.
pub(crate) fn check_finite(name: &'static str, v: f64) -> Result<()> {
    check(name, v, true, "must be finite")
}

/// The local-oscillator phase factor `e^{-i phi}` times `sqrt(rate)`.
pub(crate) fn channel_prefactor(rate: f64, phi: f64) -> Complex64 {
    Complex64::from_polar(rate.sqrt(), -phi)
}
