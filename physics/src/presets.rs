//! The source paper's qubit scenarios, written once, as named presets (figure and parameters
//! cited). `qloop eval`, the defaults of the command line, the tests and the examples take them
//! from here: `EpisodeSpec { steps: 40, seed: 7, ..presets::FIG2.spec() }`.
//!
//! Every preset is the driven qubit measured on its decay channel (`kappa = 1`, `eps = 0`,
//! homodyne phase 0), integrated by the Rouchon scheme at `dt = 0.03` over 100 steps with
//! controls in `[-4, 4]` starting from 0, as the source paper's code runs it. Initial states
//! and targets are Bloch vectors; see docs/physics.md, system 1.

use crate::episode::{EpisodeSpec, StateData, TargetSpec};
use crate::models::{ModelSpec, QubitParams};
use crate::state::State;
use crate::stepper::Scheme;

/// The paper's example initial state `sqrt(7/12)|0> + sqrt(5/12)|1>` as a Bloch vector
/// `(2 sqrt(35)/12, 0, 1/6)` (the literals are those expressions, correctly rounded).
pub const PAPER_INITIAL_BLOCH: [f64; 3] = [0.986_013_297_183_269_3, 0.0, 0.166_666_666_666_666_66];

/// [`PAPER_INITIAL_BLOCH`].
pub fn paper_initial_bloch() -> [f64; 3] {
    PAPER_INITIAL_BLOCH
}

/// One of the paper's qubit scenarios.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Preset {
    /// Its name (`fig2`, `fig4a`, `fig4b`).
    pub name: &'static str,
    /// Where the paper shows it, and what it is.
    pub cites: &'static str,
    /// Detection efficiency.
    pub eta: f64,
    /// The initial state's Bloch vector.
    pub initial: [f64; 3],
    /// The target's Bloch vector (pure).
    pub target: [f64; 3],
}

const SQRT_HALF: f64 = std::f64::consts::FRAC_1_SQRT_2;

/// Fig. 2, the training scenario: `sqrt(7/12)|0> + sqrt(5/12)|1>` to `(|0> + i|1>)/sqrt2`,
/// `eta = 0.7`.
pub const FIG2: Preset = Preset {
    name: "fig2",
    cites: "Fig. 2: sqrt(7/12)|0> + sqrt(5/12)|1> to (|0> + i|1>)/sqrt2, eta 0.7, eps 0",
    eta: 0.7,
    initial: PAPER_INITIAL_BLOCH,
    target: [0.0, 1.0, 0.0],
};

/// Fig. 4 (a): the mixed state `0.7|0><0| + 0.3|1><1|` to `sqrt(0.3)|0> + i sqrt(0.7)|1>`,
/// `eta = 0.8`.
pub const FIG4A: Preset = Preset {
    name: "fig4a",
    cites: "Fig. 4: 0.7|0><0| + 0.3|1><1| to sqrt(0.3)|0> + i sqrt(0.7)|1>, eta 0.8",
    eta: 0.8,
    initial: [0.0, 0.0, 0.4],
    // 2 sqrt(0.21) = 2 sqrt(0.3 * 0.7).
    target: [0.0, 0.916_515_138_991_168, -0.4],
};

/// Fig. 4 (b): `[[0.6, 0.2+0.1i], [0.2-0.1i, 0.4]]` to `|0>/sqrt2 + (1+i)/2 |1>`, `eta = 0.65`.
pub const FIG4B: Preset = Preset {
    name: "fig4b",
    cites: "Fig. 4: [[0.6, 0.2+0.1i], [0.2-0.1i, 0.4]] to |0>/sqrt2 + (1+i)/2 |1>, eta 0.65",
    eta: 0.65,
    initial: [0.4, -0.2, 0.2],
    target: [SQRT_HALF, SQRT_HALF, 0.0],
};

/// Every preset.
pub const PRESETS: [Preset; 3] = [FIG2, FIG4A, FIG4B];

/// The preset called `name`.
pub fn preset(name: &str) -> Option<Preset> {
    PRESETS.into_iter().find(|p| p.name == name)
}

impl Preset {
    /// The qubit's parameters.
    pub fn params(&self) -> QubitParams {
        QubitParams {
            eta: self.eta,
            ..QubitParams::default()
        }
    }

    /// Episode 0 of the scenario with noise seed 0.
    pub fn spec(&self) -> EpisodeSpec {
        let initial = State::from_bloch(self.initial)
            .expect("the presets' initial states are inside the Bloch ball");
        EpisodeSpec {
            model: ModelSpec::Qubit(self.params()),
            scheme: Scheme::Rouchon,
            dt: 0.03,
            steps: 100,
            seed: 0,
            episode: 0,
            initial: StateData::from_state(&initial),
            target: TargetSpec::Bloch(self.target),
            lambda_min: -4.0,
            lambda_max: 4.0,
            initial_control: 0.0,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn presets_are_the_papers_states() {
        // sqrt(7/12)|0> + sqrt(5/12)|1>: x = 2 sqrt(35)/12, z = 7/12 - 5/12.
        let r = paper_initial_bloch();
        let computed = [2.0 * 35f64.sqrt() / 12.0, 0.0, 1.0 / 6.0];
        assert_eq!(r.map(f64::to_bits), computed.map(f64::to_bits));
        assert_eq!(FIG4A.target[1].to_bits(), (2.0 * 0.21f64.sqrt()).to_bits());
        assert!((r[0] - 2.0 * (7.0f64 / 12.0 * 5.0 / 12.0).sqrt()).abs() < 1e-15);
        assert!((r[2] - 1.0 / 6.0).abs() < 1e-15);
        assert!((r.iter().map(|x| x * x).sum::<f64>() - 1.0).abs() < 1e-14);
        // Fig. 4 (a): the target sqrt(0.3)|0> + i sqrt(0.7)|1> has y = 2 sqrt(0.21), z = -0.4.
        assert!((FIG4A.target[1] - 2.0 * 0.21f64.sqrt()).abs() < 1e-15);
        for p in PRESETS {
            let norm: f64 = p.target.iter().map(|x| x * x).sum();
            assert!(
                (norm - 1.0).abs() < 1e-14,
                "{}: the target is not pure",
                p.name
            );
            let spec = p.spec();
            spec.validate().unwrap();
            assert_eq!(preset(p.name), Some(p));
        }
    }
}
