//! What a dataset is generated from: [`DatasetConfig`] (the qubit or the qubit + cavity
//! system, the teacher, the bins, the seeds), the episode spec and initial Bloch vector of each
//! trajectory, and which episodes a network trained on the data can serve
//! ([`DatasetConfig::mismatch`]).

use crate::data::bins::{Bins, ControlBins};
use crate::error::{LearningError, Result};
use physics::Model;
use physics::models::{CustomModel, CustomSpec, ModelSpec, QubitCavityParams, QubitParams};
use physics::presets;
use physics::{ControlAxis, EpisodeSpec, Scheme, State, StateData, TargetSpec};
use policies::{ExploreConfig, GreedyConfig, Policy, PolicyConfig};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use std::sync::Arc;

/// The cavity mode of a dataset on the qubit + cavity model (`docs/physics.md`,
/// system 2). The mode starts in vacuum; the dataset's `kappa` is then the cavity's decay
/// rate.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CavityMode {
    /// Mode frequency `Omega`. Default 1.
    pub omega: f64,
    /// Qubit-mode coupling `g` of `g sz (a + a^dag)`. Default 0.5.
    pub g: f64,
    /// Fock-space truncation. Default 6.
    pub d: usize,
}

impl Default for CavityMode {
    fn default() -> Self {
        let p = QubitCavityParams::default();
        Self {
            omega: p.omega,
            g: p.g,
            d: p.d,
        }
    }
}

/// Configuration of a teacher dataset (defaults: the source paper's training scenario on the
/// qubit, `docs/physics.md`, system 1, with its code's dt = 0.03 and 100 steps).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DatasetConfig {
    /// The teacher policy: any analytic policy that serves the model (greedy, PaQS, the
    /// dynamic-programming optimum, ...). Default greedy.
    pub teacher: PolicyConfig,
    /// Detection efficiency. Default 0.7.
    pub eta: f64,
    /// Detuning `eps` of `eps/2 sz`. Default 0.
    pub eps: f64,
    /// Decay rate of the measured channel. Default 1.
    pub kappa: f64,
    /// Time step. Default 0.03.
    pub dt: f64,
    /// Steps per trajectory. Default 100.
    pub steps: usize,
    /// Control bounds `[-lambda_max, lambda_max]`. Default 4.
    pub lambda_max: f64,
    /// Target Bloch vector. Default `(0, 1, 0)`, `(|0> + i|1>)/sqrt2`.
    pub target: [f64; 3],
    /// Number of trajectories. Default 1000.
    pub trajectories: usize,
    /// Probability that an initial state is mixed (Bloch vector inside the ball). Default 0.5.
    pub mixed_fraction: f64,
    /// Seed of initial states and noise. Default 0.
    pub seed: u64,
    /// Control bins of the targets. Default 51 on [-4, 4].
    pub bins: Bins,
    /// Trajectories per shard file. Default 4096.
    pub shard_size: usize,
    /// The cavity mode the qubit is coupled to; `None` (the default) is the bare qubit.
    pub cavity: Option<CavityMode>,
    /// The policy that drove the episodes while the teacher labelled them; `None` (the
    /// default): the teacher drove them itself.
    pub driver: Option<Driver>,
    /// Exploration around the driver (the teacher where there is none): at each of its
    /// decisions a uniform random control with the given probability ([`policies::explored`]);
    /// `None` (the default): none.
    pub explore: Option<ExploreConfig>,
    /// A model given by its operators (a model file's) in place of the qubit: a system whose
    /// first subsystem is a qubit (the rest starts in its first basis state, a mode's vacuum),
    /// with any number of record channels and controls, whose `eta`, `eps` and `kappa` are
    /// its operators' (the fields above are then unused). `None` (the default): the qubit, or
    /// the qubit + cavity model.
    pub custom: Option<Arc<CustomSpec>>,
    /// The target follows the drift ([`EpisodeSpec::target_follows_drift`]). Default false.
    pub target_follows_drift: bool,
    /// The bins of the extra controls of a `custom` model with several, one per extra
    /// control, as many as `bins` each; their `[min, max]` are those controls' bounds.
    /// Default none.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub more_bins: Vec<Bins>,
}

/// Which policy drove a driven dataset ([`DatasetConfig::driver`]), as given on the command
/// line; a record of provenance (the policy itself is passed to
/// [`generate_driven`](super::generate_driven)).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Driver {
    /// Policy name (e.g. `transformer`, `gru=mean`).
    pub policy: String,
    /// Its weights (a checkpoint folder), or `None` for the shipped ones.
    pub weights: Option<String>,
}

/// Makes a fresh driver policy per trajectory (shared by rayon's threads).
pub type DriverFactory<'a> = dyn Fn() -> Box<dyn Policy> + Sync + 'a;

impl Default for DatasetConfig {
    fn default() -> Self {
        // The paper's training scenario, Fig. 2.
        let fig2 = presets::FIG2;
        let q = fig2.params();
        Self {
            teacher: PolicyConfig::Greedy(GreedyConfig::default()),
            eta: q.eta,
            eps: q.eps,
            kappa: q.kappa,
            dt: presets::QUBIT_DT,
            steps: presets::QUBIT_STEPS,
            lambda_max: presets::QUBIT_LAMBDA_MAX,
            target: fig2.target,
            trajectories: 1000,
            mixed_fraction: 0.5,
            seed: 0,
            bins: Bins::default(),
            shard_size: 4096,
            cavity: None,
            driver: None,
            explore: None,
            custom: None,
            target_follows_drift: false,
            more_bins: Vec::new(),
        }
    }
}

impl DatasetConfig {
    /// Checks the numbers that the episode spec does not check.
    pub fn validate(&self) -> Result<()> {
        self.control_bins().validate()?;
        if !(0.0..=1.0).contains(&self.mixed_fraction) {
            return Err(LearningError::Config(format!(
                "mixed_fraction must lie in [0, 1], got {}",
                self.mixed_fraction
            )));
        }
        if self.shard_size == 0 {
            return Err(LearningError::Config("shard_size must be positive".into()));
        }
        if let Some(e) = &self.explore {
            e.validate().map_err(LearningError::Config)?;
        }
        if let Some(c) = &self.custom {
            let m = CustomModel::new(c)?;
            if !m.has_qubit() || self.cavity.is_some() {
                return Err(LearningError::Config(format!(
                    "the networks' initial-state token is a qubit's state; {}'s first subsystem is not a qubit",
                    c.name
                )));
            }
            if m.controls() != self.controls() {
                return Err(LearningError::Config(format!(
                    "{} has {} controls and the data bins {} (one set of bins per control)",
                    c.name,
                    m.controls(),
                    self.controls()
                )));
            }
        } else if !self.more_bins.is_empty() {
            return Err(LearningError::Config(
                "bins of extra controls need a model with several controls".into(),
            ));
        }
        self.spec(0, [0.0, 0.0, 1.0])?.validate()?;
        Ok(())
    }

    /// Every control's bins.
    pub fn control_bins(&self) -> ControlBins<'_> {
        ControlBins {
            first: &self.bins,
            more: &self.more_bins,
        }
    }

    /// Number of controls of the trajectories.
    pub fn controls(&self) -> usize {
        1 + self.more_bins.len()
    }

    /// Number of record channels of the trajectories (one increment each per step).
    pub fn channels(&self) -> usize {
        self.custom.as_ref().map_or(1, |c| c.channels.len())
    }

    /// Whether another policy than the teacher chose the applied controls (a driver, or
    /// exploration): the data then hold the applied controls beside the teacher's labels.
    pub fn driven(&self) -> bool {
        self.driver.is_some() || self.explore.is_some()
    }

    /// The model of the trajectories.
    pub fn model(&self) -> ModelSpec {
        if let Some(c) = &self.custom {
            return ModelSpec::Custom(c.clone());
        }
        match &self.cavity {
            None => ModelSpec::Qubit(QubitParams {
                eps: self.eps,
                kappa: self.kappa,
                eta: self.eta,
                ..QubitParams::default()
            }),
            Some(mode) => ModelSpec::QubitCavity(QubitCavityParams {
                eps: self.eps,
                kappa: self.kappa,
                eta: self.eta,
                omega: mode.omega,
                g: mode.g,
                d: mode.d,
                ..QubitCavityParams::default()
            }),
        }
    }

    /// The initial state of the whole system from its qubit's: times the mode's vacuum on the
    /// cavity model, times the first basis state of the rest of a model file's system (a
    /// mode's vacuum), the qubit itself on the bare qubit.
    pub fn with_the_rest(&self, qubit: State) -> Result<State> {
        Ok(match (&self.cavity, &self.custom) {
            (Some(mode), _) => qubit.tensor(&State::basis(mode.d, 0)?),
            (None, Some(c)) if c.dim > 2 => qubit.tensor(&State::basis(c.dim / 2, 0)?),
            (None, _) => qubit,
        })
    }

    /// The episode spec of trajectory `i` from the qubit's initial Bloch vector `r` (times the
    /// mode's vacuum on the cavity model).
    pub fn spec(&self, i: u64, r: [f64; 3]) -> Result<EpisodeSpec> {
        let initial = self.with_the_rest(State::from_bloch(r)?)?;
        Ok(EpisodeSpec {
            model: self.model(),
            scheme: Scheme::Rouchon,
            dt: self.dt,
            steps: self.steps,
            seed: self.seed,
            episode: i,
            initial: StateData::from_state(&initial),
            target: TargetSpec::Bloch(self.target),
            lambda_min: -self.lambda_max,
            lambda_max: self.lambda_max,
            initial_control: 0.0,
            delay_steps: 0,
            detector_bandwidth: 0.0,
            more_controls: self
                .more_bins
                .iter()
                .map(|b| ControlAxis {
                    min: b.min,
                    max: b.max,
                    initial: 0.0,
                })
                .collect(),
            target_follows_drift: self.target_follows_drift,
        })
    }

    /// The initial Bloch vector of trajectory `i` (see the module documentation).
    pub fn initial_bloch(&self, i: u64) -> [f64; 3] {
        const DOMAIN: u64 = 0x696e_6974_2d73_7461; // "init-sta"
        let mut rng = ChaCha8Rng::seed_from_u64(splitmix64(self.seed ^ DOMAIN));
        rng.set_stream(i);
        let mixed = rng.random::<f64>() < self.mixed_fraction;
        let z = 2.0 * rng.random::<f64>() - 1.0;
        let phi = std::f64::consts::TAU * rng.random::<f64>();
        let s = (1.0 - z * z).max(0.0).sqrt();
        let radius = if mixed {
            rng.random::<f64>().cbrt()
        } else {
            1.0
        };
        [radius * s * phi.cos(), radius * s * phi.sin(), radius * z]
    }
}

/// SplitMix64's finaliser: a bijective mixing of 64 bits.
fn splitmix64(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

impl DatasetConfig {
    /// Why a network trained on these data cannot serve `spec`, if it cannot: another model
    /// (qubit vs qubit + cavity), another target (the network never sees the target) or
    /// another time step. The efficiency, detuning and decay may differ: that is how
    /// robustness is tested.
    pub fn mismatch(&self, spec: &EpisodeSpec) -> Option<String> {
        let trained = self.model();
        if trained.name() != spec.model.name() {
            return Some(format!(
                "trained for the {} model, not {}",
                trained.name(),
                spec.model.name()
            ));
        }
        let TargetSpec::Bloch(t) = &spec.target else {
            return Some(format!(
                "trained for the target Bloch vector {:?}, the episode's target is not a qubit \
                 Bloch vector",
                self.target
            ));
        };
        let off = (0..3)
            .map(|i| (t[i] - self.target[i]).abs())
            .fold(0.0, f64::max);
        if off > 1e-6 {
            return Some(format!(
                "trained for the target Bloch vector {:?}, the episode asks for {t:?}",
                self.target
            ));
        }
        if (spec.dt - self.dt).abs() > 1e-9 * self.dt {
            return Some(format!(
                "trained at dt = {}, the episode has dt = {}",
                self.dt, spec.dt
            ));
        }
        if let Some(why) = super::arity_mismatch(self.channels(), self.controls(), spec) {
            return Some(why);
        }
        if spec.target_follows_drift != self.target_follows_drift {
            return Some(if self.target_follows_drift {
                "trained for a target that follows the drift, the episode's is fixed".into()
            } else {
                "trained for a fixed target, the episode's target follows the drift".into()
            });
        }
        // The teachers' episodes run the ideal loop.
        if spec.delay_steps > 0 {
            return Some(format!(
                "trained on a loop without delay, the episode's controls act {} intervals late",
                spec.delay_steps
            ));
        }
        if spec.detector_bandwidth > 0.0 {
            return Some(format!(
                "trained on an ideal detector, the episode's record comes through a detector of bandwidth {}",
                spec.detector_bandwidth
            ));
        }
        None
    }
}
