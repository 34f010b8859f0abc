//! The one error type of the physics crate.

use thiserror::Error;

/// Everything that can go wrong when building or stepping a physics model.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum PhysicsError {
    /// A model or stepper parameter is outside its valid range.
    #[error("invalid parameter {name} = {value}: {reason}")]
    InvalidParameter {
        /// Parameter name as the user sees it (e.g. `eta`).
        name: &'static str,
        /// The rejected value.
        value: f64,
        /// What the valid range is.
        reason: &'static str,
    },
    /// A state is not a valid quantum state (not normalised, not Hermitian, not positive).
    #[error("invalid state: {0}")]
    InvalidState(String),
    /// Two objects that must share a Hilbert dimension do not.
    #[error("dimension mismatch: expected {expected}, got {got}")]
    DimensionMismatch {
        /// The dimension required.
        expected: usize,
        /// The dimension given.
        got: usize,
    },
    /// A stepper was given a state representation it cannot integrate.
    #[error("scheme {scheme} cannot integrate a {kind} state")]
    StateKind {
        /// Scheme name.
        scheme: &'static str,
        /// State kind (`pure` or `density`).
        kind: &'static str,
    },
    /// The number of record increments does not match the number of channels.
    #[error("expected {expected} record increments (one per channel), got {got}")]
    RecordLength {
        /// Channels of the model.
        expected: usize,
        /// Increments given.
        got: usize,
    },
    /// The number of control values does not match the model's control Hamiltonians.
    #[error("expected {expected} control values (one per control Hamiltonian), got {got}")]
    ControlArity {
        /// Control Hamiltonians of the model.
        expected: usize,
        /// Values given.
        got: usize,
    },
    /// A model given by its operators (a model file, or a spec from the network) is not one
    /// qloop can integrate; the text says what and where.
    #[error("invalid model: {0}")]
    InvalidModel(String),
    /// A numerical procedure failed (e.g. an eigen-solver did not converge).
    #[error("numerical failure: {0}")]
    Numerical(String),
}

/// Result alias of the physics crate.
pub type Result<T> = std::result::Result<T, PhysicsError>;

/// Checks that `value` is finite and satisfies `ok`, else returns [`PhysicsError::InvalidParameter`].
pub(crate) fn check(name: &'static str, value: f64, ok: bool, reason: &'static str) -> Result<()> {
    if value.is_finite() && ok {
        Ok(())
    } else {
        Err(PhysicsError::InvalidParameter {
            name,
            value,
            reason,
        })
    }
}
