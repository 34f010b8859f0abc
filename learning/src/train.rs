//! Supervised training of [`PolicyNet`] (or any [`TrainNet`], e.g. the recurrent baselines of
//! [`crate::recurrent`]) on teacher data: cross-entropy to the teacher's bin, AdamW (candle-nn)
//! or RAdam ([`RAdam`], Liu et al., ICLR 2020), gradient clipping at a global norm, a
//! validation split with early stopping, safetensors checkpoints.
//!
//! Training runs inside a rayon pool of [`TrainConfig::threads`] threads (default 1: on the
//! 2-core development machine one thread is faster, STACK.md); candle's matrix products run on
//! the pool they are called from.
//!
//! A checkpoint folder holds [`WEIGHTS_FILE`] (`VarMap::save`), [`CONFIG_FILE`] (the
//! network's config, e.g. the [`ModelConfig`]) and [`REPORT_FILE`] (the [`TrainReport`]).

use crate::config::ModelConfig;
use crate::dataset::{Dataset, DatasetConfig};
use crate::error::{LearningError, Result};
use crate::fidelity_loss::{expected_fidelity_loss, next_fidelities};
use crate::init::seeded_var_builder;
use crate::transformer::{DTYPE, PolicyNet, shift_right};
use candle_core::backprop::GradStore;
use candle_core::{Device, Tensor, Var};
use candle_nn::{AdamW, Optimizer, ParamsAdamW, VarBuilder, VarMap};
use indicatif::{ProgressBar, ProgressStyle};
use rand::SeedableRng;
use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use std::time::Instant;

/// Weights file of a checkpoint folder.
pub const WEIGHTS_FILE: &str = "model.safetensors";
/// Model config file of a checkpoint folder.
pub const CONFIG_FILE: &str = "model.json";
/// Training report file of a checkpoint folder.
pub const REPORT_FILE: &str = "train.json";

/// Hyper-parameters of [`RAdam`].
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct ParamsRAdam {
    /// Learning rate `alpha`.
    pub lr: f64,
    /// First-moment decay `beta1`.
    pub beta1: f64,
    /// Second-moment decay `beta2`.
    pub beta2: f64,
    /// Added to `sqrt(v_t)` in the adaptive step.
    pub eps: f64,
    /// Decoupled weight decay: `theta *= 1 - lr * weight_decay` before each step.
    pub weight_decay: f64,
}

impl Default for ParamsRAdam {
    /// The paper's and PyTorch's defaults: lr 1e-3, betas (0.9, 0.999), eps 1e-8, no decay.
    fn default() -> Self {
        Self {
            lr: 1e-3,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            weight_decay: 0.0,
        }
    }
}

/// Rectified Adam (Liu et al., "On the variance of the adaptive learning rate and beyond",
/// ICLR 2020, Algorithm 2). At step `t`:
///
/// ```text
/// m_t = b1 m + (1 - b1) g,   v_t = b2 v + (1 - b2) g^2,   m^_t = m_t / (1 - b1^t)
/// rho_inf = 2 / (1 - b2) - 1,   rho_t = rho_inf - 2 t b2^t / (1 - b2^t)
/// rho_t > 4:  r_t = sqrt((rho_t - 4)(rho_t - 2) rho_inf / ((rho_inf - 4)(rho_inf - 2) rho_t)),
///             theta -= lr r_t m^_t sqrt(1 - b2^t) / (sqrt(v_t) + eps)
/// else:       theta -= lr m^_t
/// ```
///
/// (the paper's threshold 4; PyTorch uses 5).
#[derive(Debug)]
pub struct RAdam {
    vars: Vec<(Var, Tensor, Tensor)>,
    step: u64,
    params: ParamsRAdam,
}

impl RAdam {
    /// The step count so far.
    pub fn steps(&self) -> u64 {
        self.step
    }
}

impl Optimizer for RAdam {
    type Config = ParamsRAdam;

    fn new(vars: Vec<Var>, params: ParamsRAdam) -> candle_core::Result<Self> {
        let vars = vars
            .into_iter()
            .filter(|v| v.dtype().is_float())
            .map(|v| {
                let m = v.zeros_like()?;
                let s = v.zeros_like()?;
                Ok((v, m, s))
            })
            .collect::<candle_core::Result<_>>()?;
        Ok(Self {
            vars,
            step: 0,
            params,
        })
    }

    fn step(&mut self, grads: &GradStore) -> candle_core::Result<()> {
        self.step += 1;
        let p = self.params;
        let t = self.step as f64;
        let bc1 = 1.0 - p.beta1.powf(t);
        let bc2 = 1.0 - p.beta2.powf(t);
        let rho_inf = 2.0 / (1.0 - p.beta2) - 1.0;
        let rho_t = rho_inf - 2.0 * t * p.beta2.powf(t) / bc2;
        let rect = if rho_t > 4.0 {
            Some(
                ((rho_t - 4.0) * (rho_t - 2.0) * rho_inf
                    / ((rho_inf - 4.0) * (rho_inf - 2.0) * rho_t))
                    .sqrt(),
            )
        } else {
            None
        };
        for (var, m, v) in self.vars.iter_mut() {
            let Some(g) = grads.get(var.as_tensor()) else {
                continue;
            };
            let theta = if p.weight_decay > 0.0 {
                (var.as_tensor() * (1.0 - p.lr * p.weight_decay))?
            } else {
                var.as_tensor().clone()
            };
            let m_new = ((&*m * p.beta1)? + (g * (1.0 - p.beta1))?)?;
            let v_new = ((&*v * p.beta2)? + (g.sqr()? * (1.0 - p.beta2))?)?;
            let m_hat = (&m_new / bc1)?;
            let update = match rect {
                Some(r) => {
                    let denom = (v_new.sqrt()? + p.eps)?;
                    ((m_hat / denom)? * (p.lr * r * bc2.sqrt()))?
                }
                None => (m_hat * p.lr)?,
            };
            var.set(&(theta - update)?)?;
            *m = m_new;
            *v = v_new;
        }
        Ok(())
    }

    fn learning_rate(&self) -> f64 {
        self.params.lr
    }

    fn set_learning_rate(&mut self, lr: f64) {
        self.params.lr = lr;
    }
}

/// Scales the gradients of `vars` in `grads` so that their global L2 norm is at most
/// `max_norm`; returns the norm before clipping.
pub fn clip_grad_norm(grads: &mut GradStore, vars: &[Var], max_norm: f64) -> Result<f64> {
    let mut sum = 0.0f64;
    for v in vars {
        if let Some(g) = grads.get(v.as_tensor()) {
            sum += g
                .sqr()?
                .sum_all()?
                .to_dtype(candle_core::DType::F64)?
                .to_scalar::<f64>()?;
        }
    }
    let norm = sum.sqrt();
    if norm > max_norm && norm.is_finite() {
        let scale = max_norm / norm;
        for v in vars {
            if let Some(g) = grads.remove(v.as_tensor()) {
                grads.insert(v.as_tensor(), (g * scale)?);
            }
        }
    }
    Ok(norm)
}

/// Which optimiser to train with.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum OptimizerKind {
    /// candle-nn's AdamW.
    AdamW,
    /// [`RAdam`], the source paper's choice.
    #[default]
    RAdam,
}

/// Where training runs.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum TrainDevice {
    /// The CPU (the default, and what the tests use).
    #[default]
    Cpu,
    /// CUDA GPU number `n`: needs a build with the `cuda` feature and an NVIDIA GPU.
    Cuda(usize),
}

impl TrainDevice {
    /// The candle device; an error naming what is missing when CUDA is not available.
    pub fn device(self) -> Result<Device> {
        match self {
            TrainDevice::Cpu => Ok(Device::Cpu),
            TrainDevice::Cuda(n) => Device::new_cuda(n).map_err(|e| {
                LearningError::Config(format!(
                    "CUDA device {n} is not available ({e}); build with `--features cuda` on a machine with the CUDA toolkit and an NVIDIA GPU"
                ))
            }),
        }
    }
}

impl std::str::FromStr for TrainDevice {
    type Err = LearningError;

    /// `cpu`, `cuda` (GPU 0) or `cuda:N`.
    fn from_str(s: &str) -> Result<Self> {
        match s {
            "cpu" => Ok(TrainDevice::Cpu),
            "cuda" => Ok(TrainDevice::Cuda(0)),
            _ => s
                .strip_prefix("cuda:")
                .and_then(|n| n.parse().ok())
                .map(TrainDevice::Cuda)
                .ok_or_else(|| {
                    LearningError::Config(format!(
                        "unknown device {s:?} (expected cpu, cuda or cuda:N)"
                    ))
                }),
        }
    }
}

/// Training hyper-parameters (defaults after the source paper: RAdam, lr 1e-3, 100 epochs,
/// early stopping on validation loss, clipping at norm 1).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TrainConfig {
    /// Optimiser. Default RAdam.
    pub optimizer: OptimizerKind,
    /// Learning rate. Default 1e-3.
    pub lr: f64,
    /// Decoupled weight decay. Default 0.
    pub weight_decay: f64,
    /// Samples per batch ([`TrainNet::samples`]: trajectories for the transformer, (trajectory,
    /// step) pairs for the recurrent networks). Default 32.
    pub batch_size: usize,
    /// Most epochs. Default 100.
    pub epochs: usize,
    /// Stop after this many epochs without a better validation loss. Default 5.
    pub patience: usize,
    /// Fraction of trajectories held out for validation (the last ones). Default 0.1.
    pub val_fraction: f64,
    /// Global gradient-norm clip. Default 1.
    pub clip_norm: f64,
    /// Weight of the fidelity loss ([`crate::fidelity_loss`]) added to the cross-entropy
    /// during training; 0 (the default) trains on cross-entropy alone. Validation and early
    /// stopping always use the cross-entropy.
    pub fidelity_weight: f64,
    /// Seed of the batch order. Default 0.
    pub seed: u64,
    /// Threads of the training pool. Default 1.
    pub threads: usize,
    /// Stop after this many seconds of training (checked after each step). Default none.
    pub max_seconds: Option<f64>,
    /// Stop after this many optimiser steps (deterministic, unlike `max_seconds`). Default
    /// none.
    pub max_steps: Option<u64>,
    /// Evaluate (and maybe stop) every this many optimiser steps as well as after each epoch;
    /// 0: after epochs only. Default 0.
    pub eval_every: usize,
    /// Show a progress bar on stderr. Default false.
    pub progress: bool,
    /// Where to train. Default the CPU.
    #[serde(default)]
    pub device: TrainDevice,
}

impl Default for TrainConfig {
    fn default() -> Self {
        Self {
            optimizer: OptimizerKind::RAdam,
            lr: 1e-3,
            weight_decay: 0.0,
            batch_size: 32,
            epochs: 100,
            patience: 5,
            val_fraction: 0.1,
            clip_norm: 1.0,
            fidelity_weight: 0.0,
            seed: 0,
            threads: 1,
            max_seconds: None,
            max_steps: None,
            eval_every: 0,
            progress: false,
            device: TrainDevice::Cpu,
        }
    }
}

/// One evaluation point of a training run.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EvalPoint {
    /// Optimiser steps so far.
    pub step: u64,
    /// Epochs started so far (1 in the first epoch).
    pub epoch: usize,
    /// Mean training loss of the steps since the previous point.
    pub train_loss: f64,
    /// Validation loss (mean cross-entropy per control).
    pub val_loss: f64,
    /// Seconds since training began.
    pub seconds: f64,
}

/// What a training run did.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TrainReport {
    /// Validation loss of the initial weights.
    pub initial_val_loss: f64,
    /// The evaluation points, in order.
    pub curve: Vec<EvalPoint>,
    /// Index into `curve` of the best validation loss (whose weights were kept).
    pub best: Option<usize>,
    /// Optimiser steps taken.
    pub steps: u64,
    /// Mean wall time of one optimiser step (forward, backward, clip, update), ms.
    pub step_ms: f64,
    /// Why training stopped: `epochs`, `patience`, `time` (`max_seconds`) or `steps`
    /// (`max_steps`).
    pub stopped: String,
    /// Threads of the training pool.
    pub threads: usize,
    /// How the training data were generated (teacher, eta, eps, dt, target, ...); serving
    /// checks an episode's target and time step against it.
    #[serde(default)]
    pub data: Option<DatasetConfig>,
}

impl TrainReport {
    /// The best validation loss reached (the initial one if no point improved on it).
    pub fn best_val_loss(&self) -> f64 {
        match self.best {
            Some(i) => self.curve[i].val_loss,
            None => self.initial_val_loss,
        }
    }
}

/// A network that [`train_net`] trains: built from a [`VarBuilder`], adapted to the data, with
/// an objective over numbered samples of a dataset (a trajectory for the transformer, a
/// (trajectory, step) pair for the recurrent networks).
pub trait TrainNet: Sized + Send {
    /// Its configuration, written as [`CONFIG_FILE`].
    type Config: Clone + std::fmt::Debug + Serialize + Send + Sync;
    /// `base` adapted to `data` (its bins and input scales), checked.
    fn config_for(base: &Self::Config, data: &Dataset) -> Result<Self::Config>;
    /// The network of `config` with weights from `vb`.
    fn build(config: &Self::Config, vb: VarBuilder) -> Result<Self>;
    /// Number of samples in `data`: batches are drawn from `0..samples(data)`.
    fn samples(data: &Dataset) -> usize;
    /// The samples whose mean objective is the validation loss (all of them by default).
    fn validation_samples(data: &Dataset) -> Vec<usize> {
        (0..Self::samples(data)).collect()
    }
    /// The training objective on the samples `idx` of `data`: a mean cross-entropy per
    /// control, plus `fidelity_weight` times the fidelity loss where the network has one.
    fn objective(
        &self,
        data: &Dataset,
        idx: &[usize],
        fidelity_weight: f64,
        dev: &Device,
    ) -> Result<Tensor>;
}

impl TrainNet for PolicyNet {
    type Config = ModelConfig;

    fn config_for(base: &ModelConfig, data: &Dataset) -> Result<ModelConfig> {
        config_for(base, data)
    }

    fn build(config: &ModelConfig, vb: VarBuilder) -> Result<Self> {
        PolicyNet::new(config, vb)
    }

    /// One sample per trajectory.
    fn samples(data: &Dataset) -> usize {
        data.len()
    }

    fn objective(
        &self,
        data: &Dataset,
        idx: &[usize],
        fidelity_weight: f64,
        dev: &Device,
    ) -> Result<Tensor> {
        objective(self, data, idx, fidelity_weight, dev)
    }
}

/// A trained network with its weights.
pub struct TrainedNet<N: TrainNet> {
    /// The weights (the best on validation).
    pub varmap: VarMap,
    /// The network over `varmap`.
    pub net: N,
    /// Its configuration.
    pub config: N::Config,
    /// How training went.
    pub report: TrainReport,
}

/// A trained transformer.
pub type Trained = TrainedNet<PolicyNet>;

impl<N: TrainNet> std::fmt::Debug for TrainedNet<N> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Trained")
            .field("config", &self.config)
            .field("report", &self.report)
            .finish_non_exhaustive()
    }
}

/// Where and from what to train.
#[derive(Clone, Debug, Default)]
pub struct TrainIo {
    /// Start from the weights of this safetensors file (fine-tuning) instead of a fresh
    /// initialisation; every weight of the model must be in it.
    pub init_from: Option<PathBuf>,
    /// Write a checkpoint here at each new best validation loss and at the end.
    pub checkpoint_dir: Option<PathBuf>,
}

/// The model config for `data`: `base` with the data's bins and `dr_scale = 1 / sqrt(dt s)`
/// for the stride `s` (a token's noise has unit variance); an error if the trajectories are
/// longer than the context or not a whole number of strides, or if the data are driven
/// ([`crate::dataset::Driver`]) and the network would read its applied controls (its decoder
/// tokens are teacher labels, which a driver did not apply).
pub fn config_for(base: &ModelConfig, data: &Dataset) -> Result<ModelConfig> {
    if base.control_input && data.config.driver.is_some() {
        return Err(LearningError::Config(
            "driven data label the teacher's controls along another policy's path, so a \
             transformer's decoder tokens (the previous labels) are not the controls applied: \
             train it record only (--record-only)"
                .into(),
        ));
    }
    let cfg = ModelConfig {
        bins: data.config.bins,
        dr_scale: 1.0 / (data.config.dt * base.stride.max(1) as f64).sqrt(),
        ..base.clone()
    };
    cfg.validate()?;
    if !data.steps.is_multiple_of(cfg.stride) {
        return Err(LearningError::Config(format!(
            "trajectories of {} steps are not a whole number of strides of {}",
            data.steps, cfg.stride
        )));
    }
    if cfg.tokens(data.steps) > cfg.context {
        return Err(LearningError::Config(format!(
            "trajectories of {} steps ({} tokens at stride {}) exceed the context of {}",
            data.steps,
            cfg.tokens(data.steps),
            cfg.stride,
            cfg.context
        )));
    }
    Ok(cfg)
}

/// One batch as tensors for a network of stride `stride`: `rho0 [B, 8]`, record tokens
/// `dr [B, T]`, decoder tokens `[B, T]`, targets `[B T]` with `T = steps / stride`.
///
/// At stride 1 the target of step `k` is the teacher's bin. At stride `s > 1` token `j` carries
/// the sum of increments `j s .. (j + 1) s - 1`; its decision, made at step `k = (j + 1) s - 1`,
/// is held over the next `s` intervals, where the teacher applied its controls `k .. k + s - 1`
/// (fewer at the end of the episode). The target is the bin of their mean: the same total
/// rotation. (The teacher's control at step `k` alone would be a one-step rotation, which held
/// for `s` steps overshoots.) The decoder's tokens are the previous targets, shifted right.
pub fn batch(data: &Dataset, idx: &[usize], stride: usize, device: &Device) -> Result<[Tensor; 4]> {
    let sub = data.select(idx);
    let s = stride.max(1);
    let steps = data.steps;
    let (b, t) = (idx.len(), steps / s);
    let (dr, bins) = if s == 1 {
        (sub.dr, sub.bin)
    } else {
        let dr = sub
            .dr
            .chunks_exact(steps)
            .flat_map(|row| row.chunks_exact(s).take(t).map(|c| c.iter().sum::<f32>()))
            .collect();
        let grid = data.config.bins;
        let bins = sub
            .control
            .chunks_exact(steps)
            .flat_map(|row| {
                (0..t).map(move |j| {
                    let held = &row[(j + 1) * s - 1..((j + 2) * s - 1).min(steps)];
                    let mean = held.iter().map(|&c| c as f64).sum::<f64>() / held.len() as f64;
                    grid.index(mean) as u32
                })
            })
            .collect();
        (dr, bins)
    };
    let prev = shift_right(&bins, t, data.config.bins.count);
    Ok([
        Tensor::from_vec(sub.rho0, (b, 8), device)?,
        Tensor::from_vec(dr, (b, t), device)?,
        Tensor::from_vec(prev, (b, t), device)?,
        Tensor::from_vec(bins, b * t, device)?,
    ])
}

/// Mean cross-entropy per control of `net` on the trajectories `idx` of `data`.
pub fn loss_on(net: &PolicyNet, data: &Dataset, idx: &[usize]) -> Result<Tensor> {
    objective(net, data, idx, 0.0, &Device::Cpu)
}

/// The training objective on the trajectories `idx` of `data`: the mean cross-entropy plus
/// `fidelity_weight` times the fidelity loss ([`crate::fidelity_loss`]; skipped at 0).
pub fn objective(
    net: &PolicyNet,
    data: &Dataset,
    idx: &[usize],
    fidelity_weight: f64,
    dev: &Device,
) -> Result<Tensor> {
    let stride = net.config().stride;
    if fidelity_weight != 0.0 && stride != 1 {
        return Err(LearningError::Config(
            "the fidelity loss is built for stride 1".into(),
        ));
    }
    let [rho0, dr, prev, target] = batch(data, idx, stride, dev)?;
    let logits = net.forward(&rho0, &dr, &prev)?;
    let (b, t, n) = logits.dims3()?;
    let ce = candle_nn::loss::cross_entropy(&logits.reshape((b * t, n))?, &target)?;
    if fidelity_weight == 0.0 {
        return Ok(ce);
    }
    let table = next_fidelities(data, idx)?;
    let fl = expected_fidelity_loss(&logits, &table, dev)?;
    Ok((ce + fl.affine(fidelity_weight, 0.0)?)?)
}

fn evaluate<N: TrainNet>(net: &N, data: &Dataset, batch_size: usize, dev: &Device) -> Result<f64> {
    let idx = N::validation_samples(data);
    let n = idx.len();
    let mut sum = 0.0;
    for chunk in idx.chunks(batch_size.max(1)) {
        let l = net.objective(data, chunk, 0.0, dev)?.to_scalar::<f32>()? as f64;
        sum += l * chunk.len() as f64;
    }
    Ok(sum / n.max(1) as f64)
}

enum Opt {
    AdamW(AdamW),
    RAdam(RAdam),
}

impl Opt {
    fn step(&mut self, grads: &GradStore) -> candle_core::Result<()> {
        match self {
            Opt::AdamW(o) => o.step(grads),
            Opt::RAdam(o) => o.step(grads),
        }
    }
}

fn snapshot(vars: &[(String, Var)]) -> Result<Vec<Tensor>> {
    Ok(vars
        .iter()
        .map(|(_, v)| v.as_tensor().copy())
        .collect::<candle_core::Result<_>>()?)
}

/// Writes a checkpoint (weights, config as pretty JSON, report) into `dir`.
pub fn save_checkpoint<C: Serialize>(
    dir: &Path,
    varmap: &VarMap,
    config: &C,
    report: &TrainReport,
) -> Result<()> {
    std::fs::create_dir_all(dir).map_err(|e| LearningError::io(dir, e))?;
    varmap.save(dir.join(WEIGHTS_FILE))?;
    let path = dir.join(CONFIG_FILE);
    let text = serde_json::to_string_pretty(config).map_err(|e| LearningError::json(&path, e))?;
    std::fs::write(&path, text).map_err(|e| LearningError::io(&path, e))?;
    let path = dir.join(REPORT_FILE);
    let text = serde_json::to_string_pretty(report).map_err(|e| LearningError::json(&path, e))?;
    std::fs::write(&path, text).map_err(|e| LearningError::io(&path, e))
}

/// Trains a transformer of `base` (adapted to the data by [`config_for`]) on `data` under
/// `cfg`. The returned weights are those of the best validation loss.
pub fn train(
    data: &Dataset,
    base: &ModelConfig,
    cfg: &TrainConfig,
    io: &TrainIo,
) -> Result<Trained> {
    train_net::<PolicyNet>(data, base, cfg, io)
}

/// Trains a network `N` of `base` (adapted to the data by [`TrainNet::config_for`]) on `data`
/// under `cfg`: batches of [`TrainConfig::batch_size`] samples, an epoch over every training
/// sample. The returned weights are those of the best validation loss.
pub fn train_net<N: TrainNet>(
    data: &Dataset,
    base: &N::Config,
    cfg: &TrainConfig,
    io: &TrainIo,
) -> Result<TrainedNet<N>> {
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(cfg.threads.max(1))
        .build()
        .map_err(|e| LearningError::Config(format!("cannot build a training pool: {e}")))?;
    pool.install(|| train_in_pool::<N>(data, base, cfg, io))
}

fn train_in_pool<N: TrainNet>(
    data: &Dataset,
    base: &N::Config,
    cfg: &TrainConfig,
    io: &TrainIo,
) -> Result<TrainedNet<N>> {
    let config = N::config_for(base, data)?;
    if cfg.batch_size == 0
        || cfg.lr.is_nan()
        || cfg.lr <= 0.0
        || cfg.clip_norm.is_nan()
        || cfg.clip_norm <= 0.0
    {
        return Err(LearningError::Config(
            "batch_size, lr and clip_norm must be positive".into(),
        ));
    }
    if !(cfg.fidelity_weight.is_finite() && cfg.fidelity_weight >= 0.0) {
        return Err(LearningError::Config(format!(
            "fidelity_weight must be finite and non-negative, got {}",
            cfg.fidelity_weight
        )));
    }
    let (train_set, val_set) = data.split(cfg.val_fraction);
    if train_set.is_empty() || val_set.is_empty() {
        return Err(LearningError::Dataset(format!(
            "{} trajectories are too few for a training and a validation set",
            data.len()
        )));
    }
    let device = cfg.device.device()?;
    let varmap = VarMap::new();
    let net = N::build(
        &config,
        seeded_var_builder(&varmap, cfg.seed, DTYPE, &device),
    )?;
    if let Some(path) = &io.init_from {
        let resized = crate::init::load_resizing_positions(&varmap, path)?;
        if !resized.is_empty() {
            tracing::info!(?resized, "position tables resized to the context");
        }
    }
    let mut named: Vec<(String, Var)> = varmap
        .data()
        .lock()
        .map_err(|_| LearningError::Config("the VarMap lock is poisoned".into()))?
        .iter()
        .map(|(k, v)| (k.clone(), v.clone()))
        .collect();
    named.sort_by(|a, b| a.0.cmp(&b.0));
    let vars: Vec<Var> = named.iter().map(|(_, v)| v.clone()).collect();
    let mut opt = match cfg.optimizer {
        OptimizerKind::AdamW => Opt::AdamW(AdamW::new(
            vars.clone(),
            ParamsAdamW {
                lr: cfg.lr,
                weight_decay: cfg.weight_decay,
                ..ParamsAdamW::default()
            },
        )?),
        OptimizerKind::RAdam => Opt::RAdam(RAdam::new(
            vars.clone(),
            ParamsRAdam {
                lr: cfg.lr,
                weight_decay: cfg.weight_decay,
                ..ParamsRAdam::default()
            },
        )?),
    };
    let start = Instant::now();
    let initial_val_loss = evaluate(&net, &val_set, cfg.batch_size, &device)?;
    let mut report = TrainReport {
        initial_val_loss,
        curve: Vec::new(),
        best: None,
        steps: 0,
        step_ms: 0.0,
        stopped: "epochs".into(),
        threads: cfg.threads.max(1),
        data: Some(data.config.clone()),
    };
    let mut best_val = initial_val_loss;
    let mut best_weights = snapshot(&named)?;
    let mut since_best = 0usize;
    let mut step_time = 0.0f64;
    let (mut acc, mut acc_n) = (0.0f64, 0usize);
    let n_train = N::samples(&train_set);
    let batches_per_epoch = n_train.div_ceil(cfg.batch_size);
    let bar = if cfg.progress {
        let bar = ProgressBar::new((cfg.epochs * batches_per_epoch) as u64);
        if let Ok(style) =
            ProgressStyle::with_template("[{elapsed_precise}] {wide_bar} {pos}/{len} {msg}")
        {
            bar.set_style(style);
        }
        bar
    } else {
        ProgressBar::hidden()
    };
    let mut order: Vec<usize> = (0..n_train).collect();
    'epochs: for epoch in 1..=cfg.epochs {
        let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed);
        rng.set_stream(epoch as u64);
        order.shuffle(&mut rng);
        for (j, chunk) in order.chunks(cfg.batch_size).enumerate() {
            let t0 = Instant::now();
            let loss = net.objective(&train_set, chunk, cfg.fidelity_weight, &device)?;
            let mut grads = loss.backward()?;
            clip_grad_norm(&mut grads, &vars, cfg.clip_norm)?;
            opt.step(&grads)?;
            let l = loss.to_scalar::<f32>()? as f64;
            step_time += t0.elapsed().as_secs_f64();
            report.steps += 1;
            acc += l;
            acc_n += 1;
            bar.inc(1);
            let last = j + 1 == batches_per_epoch;
            let out_of_time = cfg
                .max_seconds
                .is_some_and(|s| start.elapsed().as_secs_f64() >= s);
            let out_of_steps = cfg.max_steps.is_some_and(|m| report.steps >= m);
            let timed_out = out_of_time || out_of_steps;
            let periodic = cfg.eval_every > 0 && report.steps.is_multiple_of(cfg.eval_every as u64);
            if last || periodic || timed_out {
                let val_loss = evaluate(&net, &val_set, cfg.batch_size, &device)?;
                report.curve.push(EvalPoint {
                    step: report.steps,
                    epoch,
                    train_loss: acc / acc_n.max(1) as f64,
                    val_loss,
                    seconds: start.elapsed().as_secs_f64(),
                });
                bar.set_message(format!(
                    "epoch {epoch} train {:.4} val {val_loss:.4}",
                    acc / acc_n.max(1) as f64
                ));
                (acc, acc_n) = (0.0, 0);
                if val_loss < best_val {
                    best_val = val_loss;
                    best_weights = snapshot(&named)?;
                    report.best = Some(report.curve.len() - 1);
                    since_best = 0;
                    if let Some(dir) = &io.checkpoint_dir {
                        save_checkpoint(dir, &varmap, &config, &report)?;
                    }
                } else {
                    since_best += 1;
                }
                if timed_out {
                    report.stopped = if out_of_steps { "steps" } else { "time" }.into();
                    break 'epochs;
                }
                if since_best >= cfg.patience.max(1) {
                    report.stopped = "patience".into();
                    break 'epochs;
                }
            }
        }
    }
    bar.finish_and_clear();
    for ((_, var), w) in named.iter().zip(&best_weights) {
        var.set(w)?;
    }
    report.step_ms = 1e3 * step_time / report.steps.max(1) as f64;
    if let Some(dir) = &io.checkpoint_dir {
        save_checkpoint(dir, &varmap, &config, &report)?;
    }
    Ok(TrainedNet {
        varmap,
        net,
        config,
        report,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dataset::{DatasetConfig, generate};

    /// RAdam against the hand-computed steps of `L = |w|^2` from `w = (1, -2)`, lr 0.1: steps
    /// 1-4 are un-rectified (`rho_t` = 1.0, 2.0, 3.0, 3.997), so `w_1 = w_0 - lr g = (0.8, -1.6)`;
    /// step 5 (`rho_5` = 4.996) is the first rectified one. The values were computed with an
    /// independent scalar script of the paper's Algorithm 2.
    #[test]
    fn radam_matches_hand_computed_steps() {
        let w = Var::new(&[1.0f32, -2.0], &Device::Cpu).unwrap();
        let mut opt = RAdam::new(
            vec![w.clone()],
            ParamsRAdam {
                lr: 0.1,
                ..ParamsRAdam::default()
            },
        )
        .unwrap();
        let expect = [
            (1, [0.8, -1.6]),
            (4, [0.32282963331003045, -0.6456592666200609]),
            (5, [0.3212968315684456, -0.6441264647992041]),
            (6, [0.31909110651202366, -0.6419203009636433]),
        ];
        let mut k = 0;
        for t in 1..=6u64 {
            let loss = w.as_tensor().sqr().unwrap().sum_all().unwrap();
            opt.backward_step(&loss).unwrap();
            assert_eq!(opt.steps(), t);
            if expect[k].0 == t {
                let got: Vec<f32> = w.as_tensor().to_vec1().unwrap();
                for (g, e) in got.iter().zip(expect[k].1) {
                    assert!(
                        (*g as f64 - e).abs() < 1e-6,
                        "step {t}: {got:?} vs {:?}",
                        expect[k].1
                    );
                }
                k += 1;
            }
        }
        assert_eq!(k, expect.len());
    }

    #[test]
    fn clipping_scales_to_the_global_norm() {
        let a = Var::new(&[3.0f32], &Device::Cpu).unwrap();
        let b = Var::new(&[4.0f32], &Device::Cpu).unwrap();
        // L = a^2 / 2 + b^2 / 2: gradients (3, 4), global norm 5.
        let loss = ((a.as_tensor().sqr().unwrap() + b.as_tensor().sqr().unwrap()).unwrap() * 0.5)
            .unwrap()
            .sum_all()
            .unwrap();
        let mut g = loss.backward().unwrap();
        let vars = vec![a.clone(), b.clone()];
        let n = clip_grad_norm(&mut g, &vars, 1.0).unwrap();
        assert!((n - 5.0).abs() < 1e-6);
        let ga: Vec<f32> = g.get(a.as_tensor()).unwrap().to_vec1().unwrap();
        let gb: Vec<f32> = g.get(b.as_tensor()).unwrap().to_vec1().unwrap();
        assert!((ga[0] - 0.6).abs() < 1e-6 && (gb[0] - 0.8).abs() < 1e-6);
        // Below the threshold nothing changes.
        let n2 = clip_grad_norm(&mut g, &vars, 10.0).unwrap();
        assert!((n2 - 1.0).abs() < 1e-6);
        let ga: Vec<f32> = g.get(a.as_tensor()).unwrap().to_vec1().unwrap();
        assert!((ga[0] - 0.6).abs() < 1e-6);
    }

    #[test]
    fn tiny_training_lowers_the_loss_and_checkpoints_round_trip() {
        let data = generate(
            &DatasetConfig {
                trajectories: 80,
                steps: 40,
                seed: 11,
                ..DatasetConfig::default()
            },
            false,
        )
        .unwrap();
        let dir = std::env::temp_dir().join(format!("qloop-train-test-{}", std::process::id()));
        let cfg = TrainConfig {
            lr: 3e-3,
            batch_size: 16,
            epochs: 1000,
            patience: 1000,
            val_fraction: 0.2,
            max_steps: Some(100),
            max_seconds: Some(15.0),
            eval_every: 10,
            ..TrainConfig::default()
        };
        let trained = train(
            &data,
            &ModelConfig::tiny(),
            &cfg,
            &TrainIo {
                init_from: None,
                checkpoint_dir: Some(dir.clone()),
            },
        )
        .unwrap();
        let r = &trained.report;
        eprintln!(
            "initial val {:.4}, best {:.4}, {} steps at {:.1} ms",
            r.initial_val_loss,
            r.best_val_loss(),
            r.steps,
            r.step_ms
        );
        for p in &r.curve {
            eprintln!(
                "step {} train {:.4} val {:.4}",
                p.step, p.train_loss, p.val_loss
            );
        }
        // ln 51 = 3.93 for a uniform guess; the teacher's bins are far from uniform.
        assert!(r.steps >= 20, "{r:?}");
        assert!(r.best_val_loss() < r.initial_val_loss - 0.5, "{r:?}");
        let first_train = r.curve[0].train_loss;
        let last_train = r.curve.last().unwrap().train_loss;
        assert!(last_train < first_train, "{first_train} -> {last_train}");
        // Fine-tuning from the checkpoint starts at its validation loss.
        let again = train(
            &data,
            &ModelConfig::tiny(),
            &TrainConfig {
                epochs: 1,
                max_steps: Some(1),
                ..cfg.clone()
            },
            &TrainIo {
                init_from: Some(dir.join(WEIGHTS_FILE)),
                checkpoint_dir: None,
            },
        )
        .unwrap();
        assert!(
            (again.report.initial_val_loss - r.best_val_loss()).abs() < 1e-5,
            "{} vs {}",
            again.report.initial_val_loss,
            r.best_val_loss()
        );
        assert_eq!(
            ModelConfig::load(dir.join(CONFIG_FILE)).unwrap(),
            trained.config
        );
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn devices_parse_and_cuda_without_the_feature_is_a_clear_error() {
        assert_eq!("cpu".parse::<TrainDevice>().unwrap(), TrainDevice::Cpu);
        assert_eq!("cuda".parse::<TrainDevice>().unwrap(), TrainDevice::Cuda(0));
        assert_eq!(
            "cuda:2".parse::<TrainDevice>().unwrap(),
            TrainDevice::Cuda(2)
        );
        assert!("gpu".parse::<TrainDevice>().is_err());
        assert!("cuda:x".parse::<TrainDevice>().is_err());
        if !candle_core::utils::cuda_is_available() {
            let e = TrainDevice::Cuda(0).device().unwrap_err().to_string();
            assert!(e.contains("--features cuda"), "{e}");
        }
    }
}
