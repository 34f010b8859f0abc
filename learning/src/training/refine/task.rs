//! The task: ground-state preparation on the Ising chain ([`IsingTask`]) and its prepared
//! episodes ([`IsingEpisodes`]).

use crate::error::{LearningError, Result};
use physics::models::IsingParams;
use physics::{EpisodeSpec, ModelSpec, Scheme, State, StateData, TargetSpec, spectrum};
use serde::{Deserialize, Serialize};

/// The episodes of the ground-state preparation task.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct IsingTask {
    /// The chain (the paper's Table II parameters by default).
    pub params: IsingParams,
    /// SSE steps per episode over the duration `T`. Default 2000.
    pub steps: usize,
    /// The control bounds are `[-L, L]` with `L = max(|lambda_0|, |lambda_T|) + margin`.
    /// Default 6.
    pub margin: f64,
}

impl Default for IsingTask {
    fn default() -> Self {
        Self {
            params: IsingParams::default(),
            steps: physics::presets::ISING_TABLE2.steps,
            margin: 6.0,
        }
    }
}

impl IsingTask {
    /// A small task for tests: `n` spins, the paper's parameters, 80 steps.
    pub fn tiny(n: usize) -> Self {
        Self {
            params: IsingParams {
                n,
                ..IsingParams::default()
            },
            steps: 80,
            margin: 6.0,
        }
    }

    /// The spec of episode `episode` of noise seed `seed` (diagonalises twice; use
    /// [`IsingTask::episodes`] for many).
    pub fn spec(&self, seed: u64, episode: u64) -> Result<EpisodeSpec> {
        Ok(self.episodes()?.spec(seed, episode))
    }

    /// Prepares the episodes: the initial state (ground state of `H(lambda_0)`), the target
    /// (ground state of `H(lambda_T)`) and its energy.
    pub fn episodes(&self) -> Result<IsingEpisodes> {
        let model = ModelSpec::Ising(self.params.clone());
        let chain = model.build()?;
        let p = &self.params;
        let initial = spectrum::ground_state(chain.as_ref(), p.lambda_0)?;
        let ground = spectrum::ground_state(chain.as_ref(), p.lambda_t)?;
        let l = p.lambda_0.abs().max(p.lambda_t.abs()) + self.margin;
        if self.steps == 0 || !(l.is_finite() && self.margin >= 0.0) {
            return Err(LearningError::Config(
                "the task needs steps > 0 and a finite margin >= 0".into(),
            ));
        }
        let v = &ground.ground_state;
        let base = EpisodeSpec {
            model,
            scheme: Scheme::Sse,
            dt: p.duration / self.steps as f64,
            steps: self.steps,
            seed: 0,
            episode: 0,
            initial: StateData::from_state(&State::Pure(initial.ground_state)),
            target: TargetSpec::Pure {
                re: v.iter().map(|z| z.re).collect(),
                im: v.iter().map(|z| z.im).collect(),
            },
            lambda_min: -l,
            lambda_max: l,
            initial_control: p.lambda_0,
            delay_steps: 0,
            detector_bandwidth: 0.0,
            more_controls: Vec::new(),
            target_follows_drift: false,
        };
        base.validate()?;
        Ok(IsingEpisodes {
            base,
            ground_energy: ground.ground_energy,
            g: p.g,
        })
    }
}

/// The prepared episodes of an [`IsingTask`].
#[derive(Clone, Debug)]
pub struct IsingEpisodes {
    base: EpisodeSpec,
    /// Exact ground energy of `H(lambda_T)`.
    pub ground_energy: f64,
    /// The chain coupling `g`, the energy unit of returns.
    pub g: f64,
}

impl IsingEpisodes {
    /// The spec of episode `episode` of noise seed `seed`.
    pub fn spec(&self, seed: u64, episode: u64) -> EpisodeSpec {
        EpisodeSpec {
            seed,
            episode,
            ..self.base.clone()
        }
    }
}
