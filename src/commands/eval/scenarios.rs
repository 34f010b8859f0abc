//! The evaluation scenarios of `qloop eval`: the source paper's (from [`physics::presets`]) and
//! the variants evaluated beside them (unseen detuning, held-out initial states, the cavity).

use anyhow::Result;
use learning::DatasetConfig;
use physics::models::{ModelSpec, QubitCavityParams, QubitParams};
use physics::presets::{FIG2, FIG4A, FIG4B, Preset, paper_initial_bloch};
use physics::{EpisodeSpec, Scheme, State, StateData, TargetSpec};

/// Initial states of a scenario.
#[derive(Clone, Copy, Debug)]
pub(super) enum Initial {
    /// Every episode starts from this Bloch vector.
    Fixed([f64; 3]),
    /// Episode `k` starts from the `k`-th state of the training distribution (half pure and
    /// uniform on the sphere, half mixed and uniform in the ball) drawn with the eval seed.
    Random,
}

/// One evaluation scenario.
#[derive(Clone, Copy, Debug)]
pub(super) struct Scenario {
    pub(super) name: &'static str,
    pub(super) about: &'static str,
    pub(super) eta: f64,
    pub(super) eps: f64,
    pub(super) initial: Initial,
    pub(super) target: [f64; 3],
    /// The shipped transformer trained for it (the recurrent ones are `<model>-gru`, ...).
    pub(super) model: &'static str,
    /// The qubit coupled to the cavity mode (docs/physics.md, system 2) rather than the bare qubit.
    pub(super) cavity: bool,
    pub(super) steps: usize,
    /// Its trajectories per policy unless told.
    pub(super) trajectories: u64,
    /// Its policies unless told.
    pub(super) policies: &'static [&'static str],
}

/// The policies of the cavity scenario.
pub(super) const CAVITY_COMPARED: &[&str] =
    &["transformer", "gru", "rnn", "greedy", "random", "zero"];

/// The scenarios of the source paper (docs/physics.md, system 1).
pub(super) fn scenarios() -> Vec<Scenario> {
    let fig2_target = [0.0, 1.0, 0.0];
    vec![
        Scenario {
            model: "qubit-fig2",
            ..Scenario::of(FIG2)
        },
        Scenario {
            name: "fig2-eps0.5",
            about: "Fig. 2 with the detuning eps = 0.5, unseen in training",
            eta: 0.7,
            eps: 0.5,
            initial: Initial::Fixed(paper_initial_bloch()),
            target: fig2_target,
            model: "qubit-fig2",
            ..QUBIT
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
            eta: 0.7,
            eps: 0.0,
            initial: Initial::Random,
            target: fig2_target,
            model: "qubit-fig2",
            ..QUBIT
        },
        Scenario {
            name: "cavity",
            about: "qubit + cavity mode (g 0.5, d 6, Omega 1, kappa 0.2, eta 0.7), held-out initial \
                    states (cavity in vacuum) to (|0> + i|1>)/sqrt2, 2000 steps",
            eta: 0.7,
            eps: 0.0,
            initial: Initial::Random,
            target: fig2_target,
            model: "cavity",
            cavity: true,
            steps: 2000,
            trajectories: 200,
            policies: CAVITY_COMPARED,
        },
    ]
}

impl Scenario {
    /// The paper's scenario `p` ([`physics::presets`]), with the shared qubit fields.
    const fn of(p: Preset) -> Scenario {
        Scenario {
            name: p.name,
            about: p.cites,
            eta: p.eta,
            initial: Initial::Fixed(p.initial),
            target: p.target,
            ..QUBIT
        }
    }
}

/// The fields every qubit scenario shares.
const QUBIT: Scenario = Scenario {
    name: "",
    about: "",
    eta: 0.7,
    eps: 0.0,
    initial: Initial::Random,
    target: [0.0, 1.0, 0.0],
    model: "",
    cavity: false,
    steps: 100,
    trajectories: 1000,
    policies: &policies::registry::COMPARED,
};

impl Scenario {
    /// The spec of episode `k`.
    pub(super) fn spec(&self, seed: u64, k: u64) -> Result<EpisodeSpec> {
        let r = match self.initial {
            Initial::Fixed(r) => r,
            Initial::Random => DatasetConfig {
                seed,
                ..DatasetConfig::default()
            }
            .initial_bloch(k),
        };
        let len = (r[0] * r[0] + r[1] * r[1] + r[2] * r[2]).sqrt();
        let qubit = if (len - 1.0).abs() < 1e-9 {
            State::pure_from_bloch(r)?
        } else {
            State::from_bloch(r)?
        };
        let (model, state) = if self.cavity {
            let p = QubitCavityParams {
                eta: self.eta,
                eps: self.eps,
                ..QubitCavityParams::default()
            };
            let vacuum = State::basis(p.d, 0)?;
            (ModelSpec::QubitCavity(p), qubit.tensor(&vacuum))
        } else {
            let p = QubitParams {
                eta: self.eta,
                eps: self.eps,
                ..QubitParams::default()
            };
            (ModelSpec::Qubit(p), qubit)
        };
        Ok(EpisodeSpec {
            model,
            scheme: Scheme::Rouchon,
            dt: 0.03,
            steps: self.steps,
            seed,
            episode: k,
            initial: StateData::from_state(&state),
            target: TargetSpec::Bloch(self.target),
            lambda_min: -4.0,
            lambda_max: 4.0,
            initial_control: 0.0,
        })
    }
}
