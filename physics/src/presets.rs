//! The source paper's scenarios, written once, as named presets (figure and parameters
//! cited). `qloop eval`, the defaults of the command line and of the dataset generator, the
//! tests and the examples take them from here:
//! `EpisodeSpec { steps: 40, seed: 7, ..presets::FIG2.spec() }`.
//!
//! - [`FIG2`], [`FIG4A`], [`FIG4B`]: the driven qubit measured on its decay channel
//!   (`kappa = 1`, `eps = 0`, homodyne phase 0), integrated by the Rouchon scheme at
//!   [`QUBIT_DT`] over [`QUBIT_STEPS`] steps with controls in `[-QUBIT_LAMBDA_MAX,
//!   QUBIT_LAMBDA_MAX]` starting from 0, as the source paper's code runs it. Initial states and
//!   targets are Bloch vectors; see docs/physics.md, system 1.
//! - [`CAVITY`]: the qubit coupled to a damped, measured cavity mode (system 2), on the same
//!   time step and bounds over [`CAVITY_STEPS`] steps.
//! - [`ISING_TABLE2`]: ground-state preparation on the mixed-field Ising chain (system 3), the
//!   paper's Table II: its chain lengths, measurement normalisations and step count.

use crate::episode::{EpisodeSpec, StateData, TargetSpec};
use crate::models::{IsingParams, MeasurementNorm, ModelSpec, QubitCavityParams, QubitParams};
use crate::state::State;
use crate::stepper::Scheme;

/// The paper's example initial state `sqrt(7/12)|0> + sqrt(5/12)|1>` as a Bloch vector
/// `(2 sqrt(35)/12, 0, 1/6)` (the literals are those expressions, correctly rounded).
pub const PAPER_INITIAL_BLOCH: [f64; 3] = [0.986_013_297_183_269_3, 0.0, 0.166_666_666_666_666_66];

/// Time step of the paper's qubit scenarios (and of the cavity's), in units of `1/kappa`.
pub const QUBIT_DT: f64 = 0.03;

/// Steps of an episode of the paper's qubit scenarios (`T = 3 / kappa`).
pub const QUBIT_STEPS: usize = 100;

/// Control bound `L` of the paper's qubit and cavity scenarios: `lambda` lies in `[-L, L]`.
pub const QUBIT_LAMBDA_MAX: f64 = 4.0;

/// The paper's qubit target `(|0> + i|1>)/sqrt2` (Fig. 2, and the cavity scenario's).
pub const PLUS_Y: [f64; 3] = [0.0, 1.0, 0.0];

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
    target: PLUS_Y,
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
            dt: QUBIT_DT,
            steps: QUBIT_STEPS,
            seed: 0,
            episode: 0,
            initial: StateData::from_state(&initial),
            target: TargetSpec::Bloch(self.target),
            lambda_min: -QUBIT_LAMBDA_MAX,
            lambda_max: QUBIT_LAMBDA_MAX,
            initial_control: 0.0,
            delay_steps: 0,
            detector_bandwidth: 0.0,
            more_controls: Vec::new(),
            target_follows_drift: false,
        }
    }
}

/// Steps of an episode of the cavity scenario: 2000 x [`QUBIT_DT`], `T = 60 / Omega`.
pub const CAVITY_STEPS: usize = 2000;

/// The qubit coupled to a damped cavity mode, the source paper's non-Markovian scenario
/// (transfer learning from [`FIG2`]).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CavityPreset {
    /// Its name (`cavity`).
    pub name: &'static str,
    /// Where the paper shows it, and what it is.
    pub cites: &'static str,
    /// Steps per episode.
    pub steps: usize,
    /// The qubit's target Bloch vector (the mode is traced out).
    pub target: [f64; 3],
}

/// The cavity scenario: [`QubitCavityParams::default`] (g 0.5, d 6, Omega 1, kappa 0.2,
/// eta 0.7), the cavity starting in vacuum, the qubit driven to `(|0> + i|1>)/sqrt2` over
/// [`CAVITY_STEPS`] steps.
pub const CAVITY: CavityPreset = CavityPreset {
    name: "cavity",
    cites: "qubit + cavity mode (g 0.5, d 6, Omega 1, kappa 0.2, eta 0.7), the cavity in vacuum, \
            to (|0> + i|1>)/sqrt2, 2000 steps",
    steps: CAVITY_STEPS,
    target: PLUS_Y,
};

impl CavityPreset {
    /// The model's parameters.
    pub fn params(&self) -> QubitCavityParams {
        QubitCavityParams::default()
    }

    /// Episode 0 with noise seed 0, the qubit starting from Bloch vector `qubit` (pure when
    /// its length is 1) and the mode in vacuum; scheme, time step and bounds are the qubit
    /// scenarios' ([`FIG2`]'s).
    pub fn spec(&self, qubit: [f64; 3]) -> crate::Result<EpisodeSpec> {
        let p = self.params();
        let initial = State::qubit_from_bloch(qubit)?.tensor(&State::basis(p.d, 0)?);
        Ok(EpisodeSpec {
            model: ModelSpec::QubitCavity(p),
            steps: self.steps,
            initial: StateData::from_state(&initial),
            target: TargetSpec::Bloch(self.target),
            ..FIG2.spec()
        })
    }
}

/// The source paper's Table II: ground-state preparation on the mixed-field Ising chain.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct IsingTable {
    /// Where the paper shows it.
    pub cites: &'static str,
    /// Its chain lengths.
    pub ns: &'static [usize],
    /// Its measurement normalisations.
    pub norms: &'static [MeasurementNorm],
    /// Steps per episode over the duration `g T = 5.56`.
    pub steps: usize,
}

/// Table II: N = 4, 6, 8 under each normalisation of the collective measurement, with
/// [`IsingParams::default`] (g 6.07, h 1.19 g, kappa 0.148 g, lambda from -0.097 g to 1.27 g
/// over g T = 5.56, eta 1), 2000 steps.
pub const ISING_TABLE2: IsingTable = IsingTable {
    cites: "Table II: ground-state preparation, N = 4, 6, 8, collective measurement (and its \
            1/sqrt N and 1/N normalisations)",
    ns: &[4, 6, 8],
    norms: &[
        MeasurementNorm::Collective,
        MeasurementNorm::PerSpin,
        MeasurementNorm::Mean,
    ],
    steps: 2000,
};

impl IsingTable {
    /// The chain of length `n` measured with normalisation `norm`.
    pub fn params(&self, n: usize, norm: MeasurementNorm) -> IsingParams {
        IsingParams {
            n,
            norm,
            ..IsingParams::default()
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

    #[test]
    fn the_cavity_and_chain_presets_are_the_papers_models() {
        let spec = CAVITY.spec(PAPER_INITIAL_BLOCH).unwrap();
        spec.validate().unwrap();
        assert_eq!((spec.steps, spec.dt, spec.lambda_max), (2000, 0.03, 4.0));
        let ModelSpec::QubitCavity(p) = &spec.model else {
            panic!("not the cavity model: {:?}", spec.model);
        };
        assert_eq!((p.g, p.d, p.omega, p.kappa, p.eta), (0.5, 6, 1.0, 0.2, 0.7));
        // The qubit's pure state times the vacuum: a 12-dimensional state vector.
        assert!(spec.initial.pure && spec.initial.dim == 12);
        assert_eq!(ISING_TABLE2.ns, [4, 6, 8]);
        for &n in ISING_TABLE2.ns {
            for &norm in ISING_TABLE2.norms {
                let p = ISING_TABLE2.params(n, norm);
                p.validate().unwrap();
                assert_eq!((p.n, p.norm), (n, norm));
                assert!(
                    (p.h / p.g - 1.19).abs() < 1e-12 && (p.duration * p.g - 5.56).abs() < 1e-12
                );
            }
        }
    }
}
