//! The `Policy` trait: a feedback law from the measurement record to the next control.
//!
//! A policy is a plain struct: it never touches the network or a clock, so it runs the same
//! in process (ensembles, training data, evaluation) and behind a Zenoh node.

use physics::{Controls, EpisodeSpec, PhysicsError};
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
    /// A policy returned a control that the simulator would refuse (`EpisodeSpec::check_controls`):
    /// not one value per control Hamiltonian, not finite, or outside the episode's bounds.
    #[error("policy {policy} returned control [{lambda}] at step {step}: {reason} ({bounds})")]
    BadControl {
        /// Policy name.
        policy: String,
        /// The simulator's name for the refusal (`arity`, `non-finite`, `out-of-bounds`).
        reason: &'static str,
        /// The step whose control it is.
        step: u64,
        /// The rejected values.
        lambda: String,
        /// What the episode accepts: the count and each control's bounds.
        bounds: String,
    },
}

/// Result alias of this crate.
pub type Result<T> = std::result::Result<T, PolicyError>;

/// What a policy sees at step `step`: the record increments `dr` of interval `step` and the
/// controls `applied` that the simulator held over that interval (the policy's own previous
/// output when it is the active controller; another controller's when it shadows one).
#[derive(Clone, Copy, Debug)]
pub struct Observation<'a> {
    /// Interval index, from 0.
    pub step: u64,
    /// Record increments of the interval, one per channel.
    pub dr: &'a [f64],
    /// The controls held over the interval, one per control Hamiltonian.
    pub applied: Controls,
}

/// A feedback policy. Deterministic given its inputs (a random policy owns its seeded RNG).
pub trait Policy: Send {
    /// Name as used on the command line and in `Control.controller`.
    fn name(&self) -> &str;
    /// Prepares for a new episode (resets filters, RNG streams, caches).
    fn reset(&mut self, spec: &EpisodeSpec) -> Result<()>;
    /// The control for interval `obs.step + 1`, within the spec's bounds (of a one-control
    /// model; see [`Policy::act_controls`]).
    fn act(&mut self, obs: &Observation<'_>) -> Result<f64>;
    /// The controls for interval `obs.step + 1`, one per control Hamiltonian of the episode's
    /// model, each within its bounds. A policy for models with several controls overrides it;
    /// the default answers [`Policy::act`]'s one value, which is what every caller asks
    /// through this method (the loop, the controller node, replay).
    fn act_controls(&mut self, obs: &Observation<'_>) -> Result<Controls> {
        self.act(obs).map(Controls::one)
    }
    /// Whether [`Policy::act_controls`] answers every control of a model with several (zero,
    /// constant, random, greedy, a network trained on several); `false` by default: one
    /// control only.
    fn several_controls(&self) -> bool {
        false
    }
    /// This policy's rule on blocks of [`physics::LANES`] qubit episodes of `spec`, applied to
    /// the lanes' true states, where its filter would hold those states bit for bit and the
    /// rule has a lane form giving each lane its own answer (greedy, PaQS); `None` (the
    /// default) otherwise: run the policy itself.
    fn lane_rule(&self, spec: &EpisodeSpec) -> Result<Option<crate::LaneRule>> {
        let _ = spec;
        Ok(None)
    }
    /// Whether [`Policy::act`] costs little beside one qubit step (no filter, no network: the
    /// random policy), so that an ensemble gains from running the qubit's episodes sixteen side
    /// by side with one policy per lane; `false` by default.
    fn acts_cheaply(&self) -> bool {
        false
    }
}

/// Refuses, before an episode starts, a policy that answers one control for a model with
/// several ([`Policy::several_controls`]): what the loop, the controller node and replay check
/// before [`Policy::reset`].
pub fn check_controls(policy: &dyn Policy, spec: &EpisodeSpec) -> Result<()> {
    if spec.controls() > 1 && !policy.several_controls() {
        return Err(PolicyError::Unsupported {
            policy: policy.name().to_string(),
            reason: format!(
                "{} has {} control Hamiltonians and this policy answers one (zero, constant, random, greedy and networks trained on such a model answer several)",
                spec.model.name(),
                spec.controls()
            ),
        });
    }
    Ok(())
}
