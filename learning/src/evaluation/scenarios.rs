//! The evaluation scenarios of `qloop eval`: the source paper's (from [`physics::presets`]) and
//! the variants evaluated beside them (unseen detuning, held-out initial states).

use crate::{DatasetConfig, Result};
use physics::models::{ModelSpec, QubitParams};
use physics::presets::{CAVITY, FIG2, FIG4A, FIG4B, Preset, QUBIT_STEPS};
use physics::{EpisodeSpec, State, StateData};

/// Initial states of a scenario.
#[derive(Clone, Copy, Debug)]
pub enum Initial {
    /// Every episode starts from this Bloch vector.
    Fixed([f64; 3]),
    /// Episode `k` starts from the `k`-th state of the training distribution (half pure and
    /// uniform on the sphere, half mixed and uniform in the ball) drawn with the eval seed.
    Random,
}

/// One evaluation scenario.
#[derive(Clone, Copy, Debug)]
pub struct Scenario {
    /// Its `--scenario` name.
    pub name: &'static str,
    /// What it is (and where the paper shows it).
    pub about: &'static str,
    /// Detection efficiency.
    pub eta: f64,
    /// The qubit's detuning (`eps/2 sz`).
    pub eps: f64,
    /// Initial states (of the qubit; the cavity starts in vacuum).
    pub initial: Initial,
    /// The qubit's target Bloch vector.
    pub target: [f64; 3],
    /// The shipped transformer trained for it (the recurrent ones are `<model>-gru`, ...).
    pub model: &'static str,
    /// The qubit coupled to the cavity mode (docs/physics.md, system 2) rather than the bare qubit.
    pub cavity: bool,
    /// Steps per episode.
    pub steps: usize,
    /// Its trajectories per policy unless told.
    pub trajectories: u64,
    /// Its policies unless told.
    pub policies: &'static [&'static str],
}

/// The policies of the qubit scenarios: the shipped transformer, its teacher, PaQS, the random
/// and zero baselines, and as references the dynamic-programming optimum of each objective
/// and the open-loop park-and-rotate schedule.
pub const QUBIT_COMPARED: &[&str] = &[
    "transformer",
    "greedy",
    "paqs",
    "random",
    "zero",
    "optimal",
    "optimal=final",
    "park",
];

/// The policies of the scenarios with the Fig. 2 target: [`QUBIT_COMPARED`] and the
/// transformer trained on the optimal teacher (`qubit-fig2-optimal`) beside the shipped
/// greedy-imitating one.
pub const FIG2_COMPARED: &[&str] = &[
    "transformer",
    "transformer@qubit-fig2-optimal",
    "greedy",
    "paqs",
    "random",
    "zero",
    "optimal",
    "optimal=final",
    "park",
];

/// The policies of the unseen-bias scenario: [`FIG2_COMPARED`] and greedy whose filter
/// assumes the training bias `eps = 0`, the fair comparator of a network trained there.
pub const EPS_COMPARED: &[&str] = &[
    "transformer",
    "transformer@qubit-fig2-optimal",
    "greedy",
    "greedy=eps:0",
    "paqs",
    "random",
    "zero",
    "optimal",
    "optimal=final",
    "park",
];

/// The policies of the cavity scenario.
pub const CAVITY_COMPARED: &[&str] = &["transformer", "gru", "rnn", "greedy", "random", "zero"];

/// Every scenario, the qubit ones first (`fig2` is the one inference is timed on).
pub fn scenarios() -> Vec<Scenario> {
    vec![
        Scenario {
            model: "qubit-fig2",
            policies: FIG2_COMPARED,
            ..Scenario::of(FIG2)
        },
        Scenario {
            name: "fig2-eps0.5",
            about: "Fig. 2 with the detuning eps = 0.5, unseen in training (greedy=eps:0: greedy \
                    whose filter assumes eps = 0, as the transformer does)",
            eps: 0.5,
            model: "qubit-fig2",
            policies: EPS_COMPARED,
            ..Scenario::of(FIG2)
        },
        Scenario {
            model: "qubit-fig4a",
            ..Scenario::of(FIG4A)
        },
        Scenario {
            model: "qubit-fig4b",
            ..Scenario::of(FIG4B)
        },
        Scenario {
            name: "random-init",
            about: "held-out initial states from the training distribution, eta 0.7, eps 0",
            initial: Initial::Random,
            model: "qubit-fig2",
            policies: FIG2_COMPARED,
            ..Scenario::of(FIG2)
        },
        Scenario {
            name: CAVITY.name,
            about: "qubit + cavity mode (g 0.5, d 6, Omega 1, kappa 0.2, eta 0.7), held-out initial \
                    states (cavity in vacuum) to (|0> + i|1>)/sqrt2, 2000 steps",
            eta: CAVITY.params().eta,
            eps: CAVITY.params().eps,
            initial: Initial::Random,
            target: CAVITY.target,
            model: "cavity",
            cavity: true,
            steps: CAVITY.steps,
            trajectories: 200,
            policies: CAVITY_COMPARED,
        },
    ]
}

impl Scenario {
    /// The paper's qubit scenario `p` ([`physics::presets`]), 1000 trajectories per policy.
    const fn of(p: Preset) -> Scenario {
        Scenario {
            name: p.name,
            about: p.cites,
            eta: p.eta,
            eps: 0.0,
            initial: Initial::Fixed(p.initial),
            target: p.target,
            model: "",
            cavity: false,
            steps: QUBIT_STEPS,
            trajectories: 1000,
            policies: QUBIT_COMPARED,
        }
    }

    /// The spec of episode `k`.
    pub fn spec(&self, seed: u64, k: u64) -> Result<EpisodeSpec> {
        let r = match self.initial {
            Initial::Fixed(r) => r,
            Initial::Random => DatasetConfig {
                seed,
                ..DatasetConfig::default()
            }
            .initial_bloch(k),
        };
        let mut spec = if self.cavity {
            let mut spec = CAVITY.spec(r)?;
            if let ModelSpec::QubitCavity(p) = &mut spec.model {
                p.eta = self.eta;
                p.eps = self.eps;
            }
            spec
        } else {
            EpisodeSpec {
                model: ModelSpec::Qubit(QubitParams {
                    eta: self.eta,
                    eps: self.eps,
                    ..QubitParams::default()
                }),
                initial: StateData::from_state(&State::qubit_from_bloch(r)?),
                ..FIG2.spec()
            }
        };
        spec.steps = self.steps;
        spec.seed = seed;
        spec.episode = k;
        spec.target = physics::TargetSpec::Bloch(self.target);
        Ok(spec)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use physics::presets::PLUS_Y;

    #[test]
    fn the_papers_scenarios_are_its_presets() {
        let all = scenarios();
        let fig2 = all[0].spec(5, 3).unwrap();
        assert_eq!(
            fig2,
            EpisodeSpec {
                seed: 5,
                episode: 3,
                initial: StateData::from_state(&State::qubit_from_bloch(FIG2.initial).unwrap()),
                ..FIG2.spec()
            }
        );
        let cavity = all.iter().find(|s| s.cavity).unwrap().spec(0, 0).unwrap();
        let r = DatasetConfig::default().initial_bloch(0);
        assert_eq!(cavity, CAVITY.spec(r).unwrap());
        assert_eq!(
            all[1].spec(0, 0).unwrap().target,
            physics::TargetSpec::Bloch(PLUS_Y)
        );
    }
}
