//! Supervised training of [`PolicyNet`] (or any [`TrainNet`], e.g. the recurrent baselines of
//! [`crate::recurrent`]) on teacher data: cross-entropy to the teacher's bin, AdamW (candle-nn)
//! or RAdam ([`RAdam`], Liu et al., ICLR 2020), gradient clipping at a global norm, a
//! validation split with early stopping, safetensors checkpoints.
//!
//! Training runs inside a rayon pool of [`TrainConfig::threads`] threads (default 1: on the
//! 2-core development machine one thread is faster); candle's matrix products run on the pool
//! they are called from.
//!
//! A checkpoint folder ([`crate::checkpoint`], [`Layout::SUPERVISED`]) holds the weights
//! (`VarMap::save`), the network's config (e.g. the [`ModelConfig`]) and the [`TrainReport`].

use super::config::{Loss, TrainConfig};
use super::optim::{OptimizerKind, ParamsRAdam, RAdam, clip_grad_norm};
use crate::DTYPE;
use crate::checkpoint::{EvalPoint, Layout, TrainReport};
use crate::data::dataset::Dataset;
use crate::error::{LearningError, Result};
use crate::training::init::seeded_var_builder;
use crate::transformer::{ModelConfig, PolicyNet};
use candle_core::backprop::GradStore;
use candle_core::{Device, Tensor, Var};
use candle_nn::{AdamW, Optimizer, ParamsAdamW, VarBuilder, VarMap};
use indicatif::{ProgressBar, ProgressStyle};
use rand::SeedableRng;
use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng;
use serde::Serialize;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// A network that [`train_net`] trains: built from a [`VarBuilder`], adapted to the data, with
/// an objective over numbered samples of a dataset (a trajectory for the transformer, a
/// (trajectory, step) pair for the recurrent networks).
pub trait TrainNet: Sized + Send + Sync {
    /// Its configuration, written as the checkpoint's config file.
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
    /// The training objective on the samples `idx` of `data`: the terms of `loss` (a mean
    /// cross-entropy per control, and the fidelity and regret losses where the network has
    /// them), weighted.
    fn objective(&self, data: &Dataset, idx: &[usize], loss: &Loss, dev: &Device)
    -> Result<Tensor>;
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

fn evaluate<N: TrainNet>(
    net: &N,
    data: &Dataset,
    loss: &Loss,
    batch_size: usize,
    dev: &Device,
) -> Result<f64> {
    let idx = N::validation_samples(data);
    let n = idx.len();
    let mut sum = 0.0;
    for chunk in idx.chunks(batch_size.max(1)) {
        let l = net.objective(data, chunk, loss, dev)?.to_scalar::<f32>()? as f64;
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

/// One one-thread rayon pool per gradient shard (none for one shard), built once per
/// training run.
fn shard_pools(shards: usize) -> Result<Vec<rayon::ThreadPool>> {
    if shards <= 1 {
        return Ok(Vec::new());
    }
    (0..shards)
        .map(|_| {
            rayon::ThreadPoolBuilder::new()
                .num_threads(1)
                .build()
                .map_err(|e| LearningError::Config(format!("cannot build a shard's pool: {e}")))
        })
        .collect()
}

/// The objective of `net` on the samples `idx` and its gradients, the batch cut into one part
/// per pool of `pools` (the whole batch at once when there are none) whose gradients are
/// computed at once, each on its own thread inside its pool, and summed in order (each part's
/// mean weighted by its share: the gradient of the whole batch's mean).
///
/// A shard's rayon work (candle's matrix products in their parallel mode) stays in its own
/// one-thread pool instead of meeting the other shards' in a shared one; `qloop train` also
/// switches candle's products to their serial mode when it shards
/// (`commands::train::before_threads`), which is what makes shards fast.
fn gradients<N: TrainNet>(
    net: &N,
    data: &Dataset,
    idx: &[usize],
    loss: &Loss,
    pools: &[rayon::ThreadPool],
    dev: &Device,
) -> Result<(f64, GradStore)> {
    if pools.len() <= 1 {
        let l = net.objective(data, idx, loss, dev)?;
        return Ok((l.to_scalar::<f32>()? as f64, l.backward()?));
    }
    let total = idx.len() as f64;
    let shard = |pool: &rayon::ThreadPool, part: &[usize]| -> Result<(f64, GradStore)> {
        pool.install(|| {
            let share = part.len() as f64 / total;
            let l = net.objective(data, part, loss, dev)?.affine(share, 0.0)?;
            Ok((l.to_scalar::<f32>()? as f64, l.backward()?))
        })
    };
    let results: Vec<Result<(f64, GradStore)>> = std::thread::scope(|scope| {
        let handles: Vec<_> = idx
            .chunks(idx.len().div_ceil(pools.len()))
            .zip(pools)
            .map(|(part, pool)| scope.spawn(move || shard(pool, part)))
            .collect();
        handles
            .into_iter()
            .map(|h| {
                h.join().unwrap_or_else(|_| {
                    Err(LearningError::Config("a gradient shard panicked".into()))
                })
            })
            .collect()
    });
    let mut results = results.into_iter();
    let (mut sum, mut grads) = results
        .next()
        .ok_or_else(|| LearningError::Config("an empty batch".into()))??;
    for r in results {
        let (l, g) = r?;
        sum += l;
        grads.extend(g)?;
    }
    Ok((sum, grads))
}

fn snapshot(vars: &[(String, Var)]) -> Result<Vec<Tensor>> {
    Ok(vars
        .iter()
        .map(|(_, v)| v.as_tensor().copy())
        .collect::<candle_core::Result<_>>()?)
}

/// Writes a checkpoint (weights, config as pretty JSON, report) into `dir`, laid out as
/// [`Layout::SUPERVISED`].
pub fn save_checkpoint<C: Serialize>(
    dir: &Path,
    varmap: &VarMap,
    config: &C,
    report: &TrainReport,
) -> Result<()> {
    crate::checkpoint::save(dir, Layout::SUPERVISED, varmap, config, report)
}

/// Trains a transformer of `base` (adapted to the data by [`super::transformer::config_for`]) on
/// `data` under `cfg`. The returned weights are those of the best validation loss.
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
    let loss = cfg.loss();
    loss.validate()?;
    let val_loss_weights = cfg.validation_loss();
    if cfg.shards == 0 {
        return Err(LearningError::Config("shards must be at least 1".into()));
    }
    let pools = shard_pools(cfg.shards)?;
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
        let resized = crate::training::init::load_resizing_positions(&varmap, path)?;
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
    let initial_val_loss = evaluate(&net, &val_set, &val_loss_weights, cfg.batch_size, &device)?;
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
            let (l, mut grads) = gradients(&net, &train_set, chunk, &loss, &pools, &device)?;
            clip_grad_norm(&mut grads, &vars, cfg.clip_norm)?;
            opt.step(&grads)?;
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
                let val_loss =
                    evaluate(&net, &val_set, &val_loss_weights, cfg.batch_size, &device)?;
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
    use crate::data::dataset::{DatasetConfig, generate};

    /// The gradient summed over shards (of unequal sizes, computed in parallel) is the whole
    /// batch's, within f32 rounding.
    #[test]
    fn sharded_gradients_equal_the_whole_batchs() {
        let data = generate(
            &DatasetConfig {
                trajectories: 7,
                steps: 20,
                seed: 3,
                ..DatasetConfig::default()
            },
            false,
        )
        .unwrap();
        let config = crate::training::config_for(&ModelConfig::tiny(), &data).unwrap();
        let varmap = VarMap::new();
        let net =
            PolicyNet::new(&config, seeded_var_builder(&varmap, 4, DTYPE, &Device::Cpu)).unwrap();
        let idx: Vec<usize> = (0..7).collect();
        let loss = Loss::CROSS_ENTROPY;
        let (l1, g1) = gradients(&net, &data, &idx, &loss, &[], &Device::Cpu).unwrap();
        let pools = shard_pools(3).unwrap();
        let (l3, g3) = gradients(&net, &data, &idx, &loss, &pools, &Device::Cpu).unwrap();
        assert!((l1 - l3).abs() < 1e-5 * l1.abs(), "{l1} vs {l3}");
        let vars = varmap.all_vars();
        assert!(!vars.is_empty());
        let flat = |g: &GradStore, v: &Var| -> Vec<f32> {
            g.get(v).unwrap().flatten_all().unwrap().to_vec1().unwrap()
        };
        // Rounding is relative to the largest gradients, so the bound is too.
        let scale = vars
            .iter()
            .flat_map(|v| flat(&g1, v))
            .map(f32::abs)
            .fold(0.0f32, f32::max);
        assert!(scale > 0.0);
        for v in &vars {
            for (x, y) in flat(&g1, v).iter().zip(&flat(&g3, v)) {
                assert!(
                    (x - y).abs() <= 1e-5 * scale,
                    "{x} vs {y} (largest {scale})"
                );
            }
        }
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
                init_from: Some(dir.join(Layout::SUPERVISED.weights)),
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
            ModelConfig::load(dir.join(Layout::SUPERVISED.config)).unwrap(),
            trained.config
        );
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
