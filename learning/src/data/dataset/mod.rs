//! Teacher trajectories for supervised training (`docs/physics.md`, "What the learned policies see"), on the qubit or on the
//! qubit coupled to a damped cavity mode ([`DatasetConfig::cavity`]; the mode starts in vacuum,
//! the record is the cavity output's, and the initial-state token is still the qubit's).
//!
//! Trajectory `i` of a [`DatasetConfig`] with seed `s`:
//! - its initial state is drawn from ChaCha8 stream `i` of `splitmix64(s ^ DOMAIN)`: with
//!   probability `mixed_fraction` a mixed state (Bloch vector uniform in the unit ball), else a
//!   pure state (uniform on the Bloch sphere);
//! - its noise is the simulator's, episode `i` of seed `s` ([`physics::EpisodeSpec`]);
//! - the teacher (greedy or PaQS, [`policies::build`]) drives the episode with
//!   the timing of one step (`docs/physics.md`): control `k` is computed from `dr_0..dr_k` and held over interval
//!   `k + 1`; interval 0 uses control 0.
//!
//! Every trajectory has its own seeds, so the data do not depend on the number of threads.
//!
//! # Driven datasets (DAgger)
//!
//! With a driver ([`generate_driven`], [`DatasetConfig::driver`]) another policy (a trained
//! network) drives the episode while the teacher, fed the same record and the controls
//! actually applied, labels every step: the data then cover the states the driver visits,
//! not only the teacher's, which is what a network needs to correct its own drift in closed
//! loop (DAgger; Ross, Gordon and Bagnell 2011). Such a dataset has an extra tensor `applied`
//! (the driver's controls); `control` and `bin` stay the teacher's labels and
//! `final_fidelity` is the driver's.
//!
//! # Files
//!
//! A dataset folder holds `metadata.json` and shards `shard-00000.safetensors`, ... . The
//! metadata is a [`Metadata`]: `format` (= [`FORMAT`]), the generating [`DatasetConfig`]
//! (teacher, eta, eps, kappa, dt, steps, bounds, target, bins, seed), the number of
//! trajectories and steps, and the shards in order with their trajectory counts. Shard `j`
//! holds trajectories `offset_j .. offset_j + n_j` as little-endian tensors:
//!
//! | name | dtype | shape | content |
//! |---|---|---|---|
//! | `rho0` | F32 | `[n, 8]` | `Re rho0` row-major (4), then `Im rho0` row-major (4) |
//! | `dr` | F32 | `[n, steps]` | record increment `dr_k` of interval `k` |
//! | `control` | F32 | `[n, steps]` | the teacher's control `k` (from `dr_0..dr_k`) |
//! | `bin` | U32 | `[n, steps]` | the bin of control `k` ([`Bins::index`]) |
//! | `final_fidelity` | F32 | `[n]` | fidelity of the true state after the last interval |
//! | `applied` | F32 | `[n, steps]` | driven datasets only: the driver's control `k` |

use crate::data::bins::Bins;
use crate::error::{LearningError, Result};
use indicatif::{ProgressBar, ProgressStyle};
use physics::models::{ModelSpec, QubitCavityParams, QubitParams};
use physics::{EpisodeSpec, Scheme, State, StateData, TargetSpec};
use policies::episode::run_episode;
use policies::{GreedyConfig, PolicyConfig, build};
use policies::{Observation, Policy, PolicyError};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use safetensors::tensor::{Dtype, SafeTensors, TensorView};
use serde::{Deserialize, Serialize};
use std::path::Path;

/// The `format` string of [`Metadata`].
pub const FORMAT: &str = "qloop-teacher-v1";

/// Name of the metadata file in a dataset folder.
pub const METADATA_FILE: &str = "metadata.json";

/// The cavity mode of a dataset on the qubit + cavity model (`docs/physics.md`, system 2). The mode
/// starts in vacuum; the dataset's `kappa` is then the cavity's decay rate.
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
    /// The teacher policy (greedy or PaQS). Default greedy.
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
}

/// Which policy drove a driven dataset ([`DatasetConfig::driver`]), as given on the command
/// line; a record of provenance (the policy itself is passed to [`generate_driven`]).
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
        let q = QubitParams::default();
        Self {
            teacher: PolicyConfig::Greedy(GreedyConfig::default()),
            eta: q.eta,
            eps: q.eps,
            kappa: q.kappa,
            dt: 0.03,
            steps: 100,
            lambda_max: 4.0,
            target: [0.0, 1.0, 0.0],
            trajectories: 1000,
            mixed_fraction: 0.5,
            seed: 0,
            bins: Bins::default(),
            shard_size: 4096,
            cavity: None,
            driver: None,
        }
    }
}

impl DatasetConfig {
    /// Checks the numbers that the episode spec does not check.
    pub fn validate(&self) -> Result<()> {
        self.bins.validate()?;
        if !matches!(
            self.teacher,
            PolicyConfig::Greedy(_) | PolicyConfig::Paqs(_)
        ) {
            return Err(LearningError::Config(format!(
                "the teacher must be greedy or paqs, got {}",
                self.teacher
            )));
        }
        if !(0.0..=1.0).contains(&self.mixed_fraction) {
            return Err(LearningError::Config(format!(
                "mixed_fraction must lie in [0, 1], got {}",
                self.mixed_fraction
            )));
        }
        if self.shard_size == 0 {
            return Err(LearningError::Config("shard_size must be positive".into()));
        }
        self.spec(0, [0.0, 0.0, 1.0])?.validate()?;
        Ok(())
    }

    /// The model of the trajectories.
    pub fn model(&self) -> ModelSpec {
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

    /// The episode spec of trajectory `i` from the qubit's initial Bloch vector `r` (times the
    /// mode's vacuum on the cavity model).
    pub fn spec(&self, i: u64, r: [f64; 3]) -> Result<EpisodeSpec> {
        let qubit = State::from_bloch(r)?;
        let initial = match &self.cavity {
            None => qubit,
            Some(mode) => qubit.tensor(&State::basis(mode.d, 0)?),
        };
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

/// The initial-state token's 8 numbers of an episode: its qubit's initial state (on the qubit
/// + cavity model the qubit's reduced state). An error for models without a qubit.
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
        other => {
            return Err(LearningError::Config(format!(
                "trained for a qubit, not the {} model",
                other.name()
            )));
        }
    };
    rho_features(&qubit)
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
        None
    }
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

/// One shard's entry in [`Metadata`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ShardInfo {
    /// File name within the dataset folder.
    pub file: String,
    /// Trajectories in the shard.
    pub trajectories: usize,
}

/// The contents of `metadata.json` (see the module documentation).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Metadata {
    /// Always [`FORMAT`].
    pub format: String,
    /// How the data were generated.
    pub config: DatasetConfig,
    /// Number of trajectories.
    pub trajectories: usize,
    /// Steps per trajectory.
    pub steps: usize,
    /// Shards in trajectory order.
    pub shards: Vec<ShardInfo>,
}

/// Teacher trajectories in memory, trajectory-major.
#[derive(Clone, Debug, PartialEq)]
pub struct Dataset {
    /// How the data were generated.
    pub config: DatasetConfig,
    /// Steps per trajectory.
    pub steps: usize,
    /// `[n * 8]`: the initial-state features ([`rho_features`]).
    pub rho0: Vec<f32>,
    /// `[n * steps]`: record increments.
    pub dr: Vec<f32>,
    /// `[n * steps]`: the teacher's controls.
    pub control: Vec<f32>,
    /// `[n * steps]`: the teacher's bins.
    pub bin: Vec<u32>,
    /// `[n]`: final fidelity of each trajectory under the policy that drove it.
    pub final_fidelity: Vec<f32>,
    /// `[n * steps]`: the controls applied; the teacher's (equal to `control`) unless a
    /// driver drove the episodes.
    pub applied: Vec<f32>,
}

impl Dataset {
    /// Number of trajectories.
    pub fn len(&self) -> usize {
        self.final_fidelity.len()
    }

    /// Whether there are no trajectories.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The trajectories `idx` (in that order) as a new dataset.
    pub fn select(&self, idx: &[usize]) -> Dataset {
        let t = self.steps;
        let mut out = Dataset {
            config: self.config.clone(),
            steps: t,
            rho0: Vec::with_capacity(idx.len() * 8),
            dr: Vec::with_capacity(idx.len() * t),
            control: Vec::with_capacity(idx.len() * t),
            bin: Vec::with_capacity(idx.len() * t),
            final_fidelity: Vec::with_capacity(idx.len()),
            applied: Vec::with_capacity(idx.len() * t),
        };
        for &i in idx {
            out.rho0.extend_from_slice(&self.rho0[i * 8..(i + 1) * 8]);
            out.dr.extend_from_slice(&self.dr[i * t..(i + 1) * t]);
            out.control
                .extend_from_slice(&self.control[i * t..(i + 1) * t]);
            out.bin.extend_from_slice(&self.bin[i * t..(i + 1) * t]);
            out.final_fidelity.push(self.final_fidelity[i]);
            out.applied
                .extend_from_slice(&self.applied[i * t..(i + 1) * t]);
        }
        out
    }

    /// The trajectories of `parts` one after another, as one dataset with the first part's
    /// configuration (its `trajectories` the total, its `driver` the first driver among the
    /// parts). An error unless every part has the same system, teacher, time step, steps,
    /// bounds, target and bins: their labels must mean the same thing.
    pub fn concat(parts: &[Dataset]) -> Result<Dataset> {
        let Some(first) = parts.first() else {
            return Err(LearningError::Dataset("no datasets to join".into()));
        };
        let same = |c: &DatasetConfig| DatasetConfig {
            trajectories: 0,
            seed: 0,
            mixed_fraction: 0.0,
            shard_size: 0,
            driver: None,
            ..c.clone()
        };
        let mut out = first.clone();
        for (k, part) in parts.iter().enumerate().skip(1) {
            if part.steps != first.steps || same(&part.config) != same(&first.config) {
                return Err(LearningError::Dataset(format!(
                    "dataset {} does not match the first one: every part needs the same system, \
                     teacher, dt, steps, bounds, target and bins (first {:?}, this one {:?})",
                    k + 1,
                    first.config,
                    part.config
                )));
            }
            out.rho0.extend_from_slice(&part.rho0);
            out.dr.extend_from_slice(&part.dr);
            out.control.extend_from_slice(&part.control);
            out.bin.extend_from_slice(&part.bin);
            out.final_fidelity.extend_from_slice(&part.final_fidelity);
            out.applied.extend_from_slice(&part.applied);
            if out.config.driver.is_none() {
                out.config.driver = part.config.driver.clone();
            }
        }
        out.config.trajectories = out.len();
        Ok(out)
    }

    /// Splits off the last `ceil(fraction * n)` trajectories (at least one when `fraction > 0`
    /// and `n >= 2`) as a validation set: `(train, validation)`.
    pub fn split(&self, fraction: f64) -> (Dataset, Dataset) {
        let n = self.len();
        let mut v = ((fraction.clamp(0.0, 1.0)) * n as f64).ceil() as usize;
        if n >= 2 {
            v = v.min(n - 1);
        }
        let idx: Vec<usize> = (0..n).collect();
        (self.select(&idx[..n - v]), self.select(&idx[n - v..]))
    }

    /// Mean final fidelity of the teacher over the trajectories.
    pub fn mean_final_fidelity(&self) -> f64 {
        self.final_fidelity.iter().map(|&f| f as f64).sum::<f64>() / self.len().max(1) as f64
    }

    /// Writes `metadata.json` and the shards into `dir` (created if missing).
    pub fn save(&self, dir: impl AsRef<Path>) -> Result<Metadata> {
        let dir = dir.as_ref();
        std::fs::create_dir_all(dir).map_err(|e| LearningError::io(dir, e))?;
        let (n, t) = (self.len(), self.steps);
        let size = self.config.shard_size.max(1);
        let mut shards = Vec::new();
        for (j, start) in (0..n).step_by(size).enumerate() {
            let end = (start + size).min(n);
            let m = end - start;
            let file = format!("shard-{j:05}.safetensors");
            let path = dir.join(&file);
            let rho0 = f32_bytes(&self.rho0[start * 8..end * 8]);
            let dr = f32_bytes(&self.dr[start * t..end * t]);
            let control = f32_bytes(&self.control[start * t..end * t]);
            let bin: Vec<u8> = self.bin[start * t..end * t]
                .iter()
                .flat_map(|b| b.to_le_bytes())
                .collect();
            let fid = f32_bytes(&self.final_fidelity[start..end]);
            let st = |e: safetensors::SafeTensorError| LearningError::Safetensors {
                path: path.display().to_string(),
                reason: e.to_string(),
            };
            let mut views = vec![
                (
                    "rho0",
                    TensorView::new(Dtype::F32, vec![m, 8], &rho0).map_err(st)?,
                ),
                (
                    "dr",
                    TensorView::new(Dtype::F32, vec![m, t], &dr).map_err(st)?,
                ),
                (
                    "control",
                    TensorView::new(Dtype::F32, vec![m, t], &control).map_err(st)?,
                ),
                (
                    "bin",
                    TensorView::new(Dtype::U32, vec![m, t], &bin).map_err(st)?,
                ),
                (
                    "final_fidelity",
                    TensorView::new(Dtype::F32, vec![m], &fid).map_err(st)?,
                ),
            ];
            let applied;
            if self.config.driver.is_some() {
                applied = f32_bytes(&self.applied[start * t..end * t]);
                views.push((
                    "applied",
                    TensorView::new(Dtype::F32, vec![m, t], &applied).map_err(st)?,
                ));
            }
            safetensors::tensor::serialize_to_file(views, None, &path).map_err(st)?;
            shards.push(ShardInfo {
                file,
                trajectories: m,
            });
        }
        let meta = Metadata {
            format: FORMAT.to_string(),
            config: self.config.clone(),
            trajectories: n,
            steps: t,
            shards,
        };
        let path = dir.join(METADATA_FILE);
        let text =
            serde_json::to_string_pretty(&meta).map_err(|e| LearningError::json(&path, e))?;
        std::fs::write(&path, text).map_err(|e| LearningError::io(&path, e))?;
        Ok(meta)
    }

    /// Reads a dataset folder written by [`Dataset::save`], checking shapes and dtypes.
    pub fn load(dir: impl AsRef<Path>) -> Result<Dataset> {
        let dir = dir.as_ref();
        let path = dir.join(METADATA_FILE);
        let text = std::fs::read_to_string(&path).map_err(|e| LearningError::io(&path, e))?;
        let meta: Metadata =
            serde_json::from_str(&text).map_err(|e| LearningError::json(&path, e))?;
        if meta.format != FORMAT {
            return Err(LearningError::Dataset(format!(
                "{} has format {:?}, expected {FORMAT:?}",
                path.display(),
                meta.format
            )));
        }
        let t = meta.steps;
        let mut out = Dataset {
            config: meta.config.clone(),
            steps: t,
            rho0: Vec::new(),
            dr: Vec::new(),
            control: Vec::new(),
            bin: Vec::new(),
            final_fidelity: Vec::new(),
            applied: Vec::new(),
        };
        for shard in &meta.shards {
            let path = dir.join(&shard.file);
            let bytes = std::fs::read(&path).map_err(|e| LearningError::io(&path, e))?;
            let st = SafeTensors::deserialize(&bytes).map_err(|e| LearningError::Safetensors {
                path: path.display().to_string(),
                reason: e.to_string(),
            })?;
            let m = shard.trajectories;
            let get = |name: &str, dtype: Dtype, shape: Vec<usize>| -> Result<&[u8]> {
                let view = st.tensor(name).map_err(|e| LearningError::Safetensors {
                    path: path.display().to_string(),
                    reason: e.to_string(),
                })?;
                if view.dtype() != dtype || view.shape() != shape.as_slice() {
                    return Err(LearningError::Dataset(format!(
                        "{}: tensor {name} is {:?} {:?}, expected {dtype:?} {shape:?}",
                        path.display(),
                        view.dtype(),
                        view.shape()
                    )));
                }
                Ok(view.data())
            };
            out.rho0
                .extend(f32_from(get("rho0", Dtype::F32, vec![m, 8])?));
            out.dr.extend(f32_from(get("dr", Dtype::F32, vec![m, t])?));
            out.control
                .extend(f32_from(get("control", Dtype::F32, vec![m, t])?));
            out.bin.extend(
                get("bin", Dtype::U32, vec![m, t])?
                    .chunks_exact(4)
                    .map(|c| u32::from_le_bytes([c[0], c[1], c[2], c[3]])),
            );
            out.final_fidelity
                .extend(f32_from(get("final_fidelity", Dtype::F32, vec![m])?));
            if meta.config.driver.is_some() {
                out.applied
                    .extend(f32_from(get("applied", Dtype::F32, vec![m, t])?));
            } else {
                let start = out.control.len() - m * t;
                out.applied.extend_from_slice(&out.control[start..]);
            }
        }
        if out.len() != meta.trajectories {
            return Err(LearningError::Dataset(format!(
                "metadata announces {} trajectories, shards hold {}",
                meta.trajectories,
                out.len()
            )));
        }
        if let Some(&b) = out
            .bin
            .iter()
            .find(|&&b| b as usize >= out.config.bins.count)
        {
            return Err(LearningError::Dataset(format!(
                "bin {b} out of range for {} bins",
                out.config.bins.count
            )));
        }
        Ok(out)
    }
}

fn f32_bytes(x: &[f32]) -> Vec<u8> {
    x.iter().flat_map(|v| v.to_le_bytes()).collect()
}

fn f32_from(bytes: &[u8]) -> impl Iterator<Item = f32> + '_ {
    bytes
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
}

/// One generated trajectory.
struct Trajectory {
    rho0: [f32; 8],
    dr: Vec<f32>,
    control: Vec<f32>,
    bin: Vec<u32>,
    final_fidelity: f32,
    applied: Vec<f32>,
}

/// A driven episode's policy: the driver's controls are applied, the teacher (fed the same
/// record and the applied controls, so its filter tracks the driven state) labels each step.
struct Labelled {
    driver: Box<dyn Policy>,
    teacher: Box<dyn Policy>,
    labels: Vec<f64>,
}

impl Policy for Labelled {
    fn name(&self) -> &str {
        self.driver.name()
    }

    fn reset(&mut self, spec: &EpisodeSpec) -> std::result::Result<(), PolicyError> {
        self.labels.clear();
        self.teacher.reset(spec)?;
        self.driver.reset(spec)
    }

    fn act(&mut self, obs: &Observation<'_>) -> std::result::Result<f64, PolicyError> {
        self.labels.push(self.teacher.act(obs)?);
        self.driver.act(obs)
    }
}

fn trajectory(
    cfg: &DatasetConfig,
    driver: Option<&DriverFactory<'_>>,
    i: usize,
) -> Result<Trajectory> {
    let r = cfg.initial_bloch(i as u64);
    let spec = cfg.spec(i as u64, r)?;
    let rho0 = rho_features(&State::from_bloch(r)?)?;
    let mut teacher = build(&cfg.teacher);
    let (run, labels) = match driver {
        None => {
            let run = run_episode(&spec, teacher.as_mut())?;
            let labels = run.controls.clone();
            (run, labels)
        }
        Some(make) => {
            let mut both = Labelled {
                driver: make(),
                teacher,
                labels: Vec::with_capacity(cfg.steps),
            };
            let run = run_episode(&spec, &mut both)?;
            (run, both.labels)
        }
    };
    Ok(Trajectory {
        rho0,
        dr: run.dr.iter().map(|d| d[0] as f32).collect(),
        control: labels.iter().map(|&c| c as f32).collect(),
        bin: labels.iter().map(|&c| cfg.bins.index(c) as u32).collect(),
        final_fidelity: run.final_fidelity() as f32,
        applied: run.controls.iter().map(|&c| c as f32).collect(),
    })
}

/// Generates the dataset of `cfg` on rayon's pool (all cores unless configured otherwise),
/// with a progress bar on stderr when `progress` is set. The result does not depend on the
/// number of threads.
pub fn generate(cfg: &DatasetConfig, progress: bool) -> Result<Dataset> {
    generate_driven(cfg, None, progress)
}

/// [`generate`], with the episodes driven by a policy from `driver` (one per trajectory)
/// while the teacher labels them (the module documentation's driven datasets). `driver` must
/// be given exactly when `cfg.driver` names one. Deterministic when the driver is.
pub fn generate_driven(
    cfg: &DatasetConfig,
    driver: Option<&DriverFactory<'_>>,
    progress: bool,
) -> Result<Dataset> {
    cfg.validate()?;
    if driver.is_some() != cfg.driver.is_some() {
        return Err(LearningError::Config(
            "a driven dataset needs both the driver policy and its name in the config".into(),
        ));
    }
    let n = cfg.trajectories;
    let bar = if progress {
        let bar = ProgressBar::new(n as u64);
        if let Ok(style) = ProgressStyle::with_template(
            "{msg} [{elapsed_precise}] {wide_bar} {pos}/{len} ({per_sec}, eta {eta})",
        ) {
            bar.set_style(style);
        }
        bar.set_message(match &cfg.driver {
            None => format!("teacher {}", cfg.teacher),
            Some(d) => format!("driver {}, teacher {}", d.policy, cfg.teacher),
        });
        bar
    } else {
        ProgressBar::hidden()
    };
    let trajs: Vec<Trajectory> = (0..n)
        .into_par_iter()
        .map(|i| {
            let t = trajectory(cfg, driver, i);
            bar.inc(1);
            t
        })
        .collect::<Result<_>>()?;
    bar.finish_and_clear();
    let t = cfg.steps;
    let mut out = Dataset {
        config: cfg.clone(),
        steps: t,
        rho0: Vec::with_capacity(n * 8),
        dr: Vec::with_capacity(n * t),
        control: Vec::with_capacity(n * t),
        bin: Vec::with_capacity(n * t),
        final_fidelity: Vec::with_capacity(n),
        applied: Vec::with_capacity(n * t),
    };
    for tr in trajs {
        out.rho0.extend_from_slice(&tr.rho0);
        out.dr.extend(tr.dr);
        out.control.extend(tr.control);
        out.bin.extend(tr.bin);
        out.final_fidelity.push(tr.final_fidelity);
        out.applied.extend(tr.applied);
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn small() -> DatasetConfig {
        DatasetConfig {
            trajectories: 24,
            steps: 30,
            shard_size: 10,
            seed: 5,
            ..DatasetConfig::default()
        }
    }

    #[test]
    fn generation_is_thread_independent_and_round_trips() {
        let cfg = small();
        let one = rayon::ThreadPoolBuilder::new()
            .num_threads(1)
            .build()
            .unwrap()
            .install(|| generate(&cfg, false))
            .unwrap();
        let two = rayon::ThreadPoolBuilder::new()
            .num_threads(2)
            .build()
            .unwrap()
            .install(|| generate(&cfg, false))
            .unwrap();
        assert_eq!(one, two);
        assert_eq!(one.len(), 24);
        assert_eq!(one.dr.len(), 24 * 30);
        let dir = std::env::temp_dir().join(format!("qloop-dataset-test-{}", std::process::id()));
        let meta = one.save(&dir).unwrap();
        assert_eq!(meta.shards.len(), 3);
        assert_eq!(meta.shards[2].trajectories, 4);
        let back = Dataset::load(&dir).unwrap();
        assert_eq!(back, one);
        std::fs::remove_dir_all(&dir).unwrap();
        // Bins are the nearest centres of the teacher's controls, which lie within bounds.
        for (&c, &b) in one.control.iter().zip(&one.bin) {
            assert!(c.abs() <= 4.0);
            assert!(
                (cfg.bins.centre(b as usize) - c as f64).abs() <= cfg.bins.width() / 2.0 + 1e-6
            );
        }
        // The greedy teacher acts: not all controls are zero.
        assert!(one.control.iter().any(|&c| c.abs() > 0.1));
    }

    /// A driven dataset applies the driver's controls and labels each step with what the
    /// teacher computes from the same record and those controls: replaying the driver alone
    /// (same seed, so the same record) and feeding a fresh teacher its observations gives the
    /// stored labels. It round-trips with `applied`, joins a teacher dataset of the same
    /// system, refuses one of another, and cannot train a transformer that reads controls.
    #[test]
    fn driven_datasets_label_the_drivers_path_with_the_teacher() {
        let driver = PolicyConfig::Constant(policies::ConstantConfig { lambda: 1.5 });
        let cfg = DatasetConfig {
            driver: Some(Driver {
                policy: driver.to_string(),
                weights: None,
            }),
            ..small()
        };
        let make = || build(&driver);
        let data = generate_driven(&cfg, Some(&make), false).unwrap();
        assert!(generate_driven(&cfg, None, false).is_err());
        assert!(generate_driven(&small(), Some(&make), false).is_err());
        let t = cfg.steps;
        for i in [0usize, 7, 23] {
            let spec = cfg.spec(i as u64, cfg.initial_bloch(i as u64)).unwrap();
            let mut alone = build(&driver);
            let run = run_episode(&spec, alone.as_mut()).unwrap();
            let mut teacher = build(&cfg.teacher);
            teacher.reset(&spec).unwrap();
            let mut lambda = spec.initial_control;
            for k in 0..t {
                assert_eq!(data.dr[i * t + k], run.dr[k][0] as f32);
                assert_eq!(data.applied[i * t + k], run.controls[k] as f32);
                let label = teacher
                    .act(&Observation {
                        step: k as u64,
                        dr: &run.dr[k],
                        applied: lambda,
                    })
                    .unwrap();
                assert_eq!(
                    data.control[i * t + k],
                    label as f32,
                    "trajectory {i} step {k}"
                );
                assert_eq!(data.bin[i * t + k], cfg.bins.index(label) as u32);
                lambda = run.controls[k];
            }
            assert_eq!(data.final_fidelity[i], run.final_fidelity() as f32);
        }
        // The constant driver applies 1.5 throughout; the greedy labels vary.
        assert!(data.applied.iter().all(|&c| c == 1.5));
        assert!(data.control.iter().any(|&c| (c - 1.5).abs() > 0.1));
        let dir = std::env::temp_dir().join(format!("qloop-driven-test-{}", std::process::id()));
        data.save(&dir).unwrap();
        let back = Dataset::load(&dir).unwrap();
        std::fs::remove_dir_all(&dir).unwrap();
        assert_eq!(back, data);
        let taught = generate(&small(), false).unwrap();
        assert_eq!(taught.applied, taught.control);
        let joined = Dataset::concat(&[taught.clone(), data.clone()]).unwrap();
        assert_eq!(joined.len(), 48);
        assert_eq!(joined.config.trajectories, 48);
        assert_eq!(joined.config.driver, cfg.driver);
        let mut first_driven = data.select(&[0]);
        first_driven.config = joined.config.clone();
        assert_eq!(joined.select(&[24]), first_driven);
        let other = generate(
            &DatasetConfig {
                eta: 0.5,
                trajectories: 2,
                ..small()
            },
            false,
        )
        .unwrap();
        assert!(Dataset::concat(&[taught, other]).is_err());
        let reads_controls = crate::ModelConfig::tiny();
        let e = crate::training::config_for(&reads_controls, &data).unwrap_err();
        assert!(e.to_string().contains("--record-only"), "{e}");
        let record_only = crate::ModelConfig {
            control_input: false,
            context: 64,
            ..crate::ModelConfig::tiny()
        };
        assert!(crate::training::config_for(&record_only, &data).is_ok());
    }

    #[test]
    fn initial_states_are_valid_and_mixed_as_configured() {
        let cfg = DatasetConfig {
            mixed_fraction: 0.5,
            ..small()
        };
        let (mut pure, mut mixed) = (0, 0);
        let mut mean = [0.0; 3];
        let n = 4000;
        for i in 0..n {
            let r = cfg.initial_bloch(i);
            let len = (r[0] * r[0] + r[1] * r[1] + r[2] * r[2]).sqrt();
            assert!(len <= 1.0 + 1e-12);
            if (len - 1.0).abs() < 1e-12 {
                pure += 1;
            } else {
                mixed += 1;
            }
            for k in 0..3 {
                mean[k] += r[k] / n as f64;
            }
            let f = rho_features(&State::from_bloch(r).unwrap()).unwrap();
            // Tr rho = 1, Hermitian: rho01 = conj(rho10).
            assert!((f[0] + f[3] - 1.0).abs() < 1e-6);
            assert!((f[1] - f[2]).abs() < 1e-6 && (f[5] + f[6]).abs() < 1e-6);
        }
        // Binomial(4000, 1/2): 5 standard deviations are ~158.
        assert!((pure as i64 - mixed as i64).abs() < 316, "{pure} {mixed}");
        // Isotropic: each mean component has standard error < 1/sqrt(3 n) ~ 0.009.
        for m in mean {
            assert!(m.abs() < 0.05, "{mean:?}");
        }
        let all_pure = DatasetConfig {
            mixed_fraction: 0.0,
            ..small()
        };
        let r = all_pure.initial_bloch(7);
        assert!(((r[0] * r[0] + r[1] * r[1] + r[2] * r[2]).sqrt() - 1.0).abs() < 1e-12);
    }

    #[test]
    fn bad_configs_are_rejected() {
        for cfg in [
            DatasetConfig {
                teacher: PolicyConfig::Zero,
                ..small()
            },
            DatasetConfig {
                mixed_fraction: 1.5,
                ..small()
            },
            DatasetConfig {
                dt: -1.0,
                ..small()
            },
            DatasetConfig {
                shard_size: 0,
                ..small()
            },
        ] {
            assert!(generate(&cfg, false).is_err(), "{cfg:?}");
        }
    }
}
