//! The initial-state token's 8 numbers: of a qubit state ([`rho_features`]) and of an
//! episode's initial state ([`episode_features`]); and whether a network's inputs and outputs
//! fit an episode ([`arity_mismatch`]).

use crate::error::{LearningError, Result};
use physics::models::ModelSpec;
use physics::{EpisodeSpec, State};

/// The initial-state token's 8 numbers of an episode: its qubit's initial state (on the
/// qubit + cavity model the qubit's reduced state; on a model file's system the state of its
/// first subsystem, a qubit, reduced). An error for models without a qubit.
pub fn episode_features(spec: &EpisodeSpec) -> Result<[f32; 8]> {
    let initial = spec.initial.to_state()?;
    let qubit = match &spec.model {
        ModelSpec::Qubit(_) => initial,
        ModelSpec::QubitCavity(p) => State::Density(physics::partial_trace(
            &initial.to_density(),
            2,
            p.d,
            physics::Keep::First,
        )?),
        // A two-level model given by its operators (a model file's): its state is the token's.
        ModelSpec::Custom(c) if c.dim == 2 => initial,
        // A model file whose first subsystem is a qubit: that qubit's reduced state.
        ModelSpec::Custom(c) if c.qubit && c.dim % 2 == 0 => State::Density(
            physics::partial_trace(&initial.to_density(), 2, c.dim / 2, physics::Keep::First)?,
        ),
        ModelSpec::Custom(c) => {
            return Err(LearningError::Config(format!(
                "the initial-state token is a qubit's state; {}'s first subsystem is not a qubit",
                c.name
            )));
        }
        other => {
            return Err(LearningError::Config(format!(
                "trained for a qubit, not the {} model",
                other.name()
            )));
        }
    };
    rho_features(&qubit)
}

/// The 8 input numbers of a qubit state: `Re rho` row-major, then `Im rho` row-major.
pub fn rho_features(state: &State) -> Result<[f32; 8]> {
    if state.dim() != 2 {
        return Err(LearningError::Config(format!(
            "the initial-state token needs a qubit, got dimension {}",
            state.dim()
        )));
    }
    let m = state.to_density();
    let mut out = [0.0f32; 8];
    for i in 0..2 {
        for j in 0..2 {
            out[2 * i + j] = m[(i, j)].re as f32;
            out[4 + 2 * i + j] = m[(i, j)].im as f32;
        }
    }
    Ok(out)
}

/// Why a network that reads `channels` record channels and answers `controls` controls cannot
/// serve `spec`, if it cannot.
pub fn arity_mismatch(channels: usize, controls: usize, spec: &EpisodeSpec) -> Option<String> {
    let (c, m) = (spec.model.channels(), spec.controls());
    (c != channels || m != controls).then(|| {
        format!(
            "the network reads {channels} record channels and answers {controls} controls; {} has {c} and {m}",
            spec.model.name()
        )
    })
}
