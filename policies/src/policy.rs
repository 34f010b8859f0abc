//! The `Policy` trait: a feedback law from the measurement record to the next control.
//!
//! A policy is a plain struct: it never touches the network or a clock, so it runs the same
//! in process (ensembles, training data, evaluation) and behind a Zenoh node.

use physics::{EpisodeSpec, PhysicsError};
use thiserror::Error;

/// Errors of policies.
#[derive(Debug, Error)]
pub enum PolicyError {
    /// The physics core rejected something (model, state, record).
    #[error(transparent)]
    Physics(#[from] PhysicsError),
    /// The policy cannot serve this episode (e.g. a closed form for the qubit only).
    #[error("policy {policy} does not support this episode: {reason}")]
    Unsupported {
        /// Policy name.
        policy: String,
        /// Why.
        reason: String,
    },
    /// `act` was called before `reset`.
    #[error("policy {0} was not reset for an episode")]
    NotReset(String),
    /// A learned policy's weights could not be found or loaded.
    #[error("{reason}")]
    Load {
        /// The policy (`transformer`, `gru`, ...).
        policy: String,
        /// What failed, from where.
        reason: String,
    },
    /// A policy name or option could not be parsed, or an option value is out of range.
    #[error("invalid policy {0:?}: {1}")]
    InvalidName(String, String),
    /// A policy returned a control that the simulator would refuse (`EpisodeSpec::control_value`):
    /// not finite, or outside the episode's bounds.
    #[error(
        "policy {policy} returned control {lambda} at step {step}: {reason} (a control is one finite value in [{lambda_min}, {lambda_max}])"
    )]
    BadControl {
        /// Policy name.
        policy: String,
        /// The simulator's name for the refusal (`non-finite`, `out-of-bounds`).
        reason: &'static str,
        /// The step whose control it is.
        step: u64,
        /// The rejected value.
        lambda: f64,
        /// The episode's smallest allowed control.
        lambda_min: f64,
        /// The episode's largest allowed control.
        lambda_max: f64,
    },
}

/// Result alias of this crate.
pub type Result<T> = std::result::Result<T, PolicyError>;

/// What a policy sees at step `step`: the record increments `dr` of interval `step` and the
/// control `applied` that the simulator held over that interval (the policy's own previous
/// output when it is the active controller; another controller's when it shadows one).
#[derive(Clone, Copy, Debug)]
pub struct Observation<'a> {
    /// Interval index, from 0.
    pub step: u64,
    /// Record increments of the interval, one per channel.
    pub dr: &'a [f64],
    /// The control held over the interval.
    pub applied: f64,
}

/// A feedback policy. Deterministic given its inputs (a random policy owns its seeded RNG).
pub trait Policy: Send {
    /// Name as used on the command line and in `Control.controller`.
    fn name(&self) -> &str;
    /// Prepares for a new episode (resets filters, RNG streams, caches).
    fn reset(&mut self, spec: &EpisodeSpec) -> Result<()>;
    /// The control for interval `obs.step + 1`, within the spec's bounds.
    fn act(&mut self, obs: &Observation<'_>) -> Result<f64>;
}
