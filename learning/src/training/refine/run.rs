//! The refinement loop ([`refine`]): its hyper-parameters ([`RefineConfig`]), its reports
//! ([`IterationReport`], [`RefineReport`]), its result ([`Refined`]) and how that is saved
//! ([`save_refined`]).

use super::buffer::{Buffer, Trainer, mean_sem};
use super::labels::{label_in_pool, label_seed};
use super::rollout::{Actor, Rollout, random_strings, rollouts_in_pool};
use super::search::{Mutation, mutants};
use super::task::{IsingEpisodes, IsingTask};
use crate::DTYPE;
use crate::checkpoint::Layout;
use crate::decision::{Decode, DtConfig, DtNet};
use crate::error::{LearningError, Result};
use crate::training::init::seeded_var_builder;
use candle_core::Device;
use candle_nn::VarMap;
use serde::{Deserialize, Serialize};
use std::path::Path;
use std::time::Instant;

/// Hyper-parameters of [`refine`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RefineConfig {
    /// The task.
    pub task: IsingTask,
    /// The network and its action grid.
    pub model: DtConfig,
    /// Random strings of the pre-training set. Default 256.
    pub pretrain: usize,
    /// Refinement iterations. Default 10.
    pub iterations: usize,
    /// Rollouts per iteration (M). Default 48.
    pub rollouts: usize,
    /// Mutants per iteration: smooth variations of the buffer's best strings
    /// ([`mutants`](super::mutants)), played open loop and labelled like the rollouts.
    /// Default 48 (0: the network's rollouts alone, the first version, which lost to the best
    /// of 64 random strings in 6 of the 9 rows of Table II).
    pub mutants: usize,
    /// The best strings of the buffer that the mutants vary. Default 8.
    pub elite: usize,
    /// Largest amplitude of a mutation's detour, as a fraction of the largest offset.
    /// Default 0.5.
    pub mutation_scale: f64,
    /// Buffer size (best rollouts kept). Default 256.
    pub buffer: usize,
    /// Optimiser steps of pre-training. Default 600.
    pub pretrain_steps: usize,
    /// Optimiser steps of each fine-tuning. Default 200 (at 40 the network did not reproduce
    /// its best strings, and the refined policy came out worse than the best random string).
    pub finetune_steps: usize,
    /// Episodes per optimiser step. Default 32.
    pub batch: usize,
    /// RAdam learning rate. Default 1e-3.
    pub lr: f64,
    /// Gradient clipping norm. Default 1.
    pub clip_norm: f64,
    /// Sampling temperature of the refinement rollouts. Default 0.2 (at 1 the knots, drawn one
    /// by one, jitter: the rollouts came out worse than the random strings, measured on N = 4).
    pub temperature: f64,
    /// Label episodes: each string is labelled with its mean final energy over this many fixed
    /// noise episodes (module documentation); 0 labels each rollout with the energy it
    /// reached. Default 16.
    pub label_episodes: usize,
    /// Seed of the weights, the strings, the noise and the sampling. Default 0.
    pub seed: u64,
    /// Threads of the rollouts and the training. Default 1.
    pub threads: usize,
}

impl Default for RefineConfig {
    fn default() -> Self {
        Self {
            task: IsingTask::default(),
            model: DtConfig::default(),
            pretrain: 256,
            iterations: 10,
            rollouts: 48,
            mutants: 48,
            elite: 8,
            mutation_scale: 0.5,
            buffer: 256,
            pretrain_steps: 600,
            finetune_steps: 200,
            batch: 32,
            lr: 1e-3,
            clip_norm: 1.0,
            temperature: 0.2,
            label_episodes: 16,
            seed: 0,
            threads: 1,
        }
    }
}

/// One refinement iteration (iteration 0 is the pre-training on random strings).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct IterationReport {
    /// Iteration, 0 for pre-training.
    pub iteration: usize,
    /// Mean final energy this iteration's network rollouts reached on their own noise (the
    /// random strings at 0; the mutants are not counted).
    pub mean_energy: f64,
    /// Its standard error.
    pub sem_energy: f64,
    /// Lowest label in the buffer.
    pub best_energy: f64,
    /// Mean label of the buffer after adding them.
    pub buffer_mean_energy: f64,
    /// The return the rollouts were conditioned on (`null` at 0).
    pub target_return: Option<f64>,
    /// Mean training loss of the (pre- or fine-) training that followed.
    pub loss: f64,
    /// Seconds since the start.
    pub seconds: f64,
}

/// The report of [`refine`] (the report file of its checkpoint).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RefineReport {
    /// The configuration.
    pub config: RefineConfig,
    /// Exact ground energy of `H(lambda_T)`.
    pub ground_energy: f64,
    /// The energy unit `g`.
    pub g: f64,
    /// One entry per iteration, pre-training first.
    pub iterations: Vec<IterationReport>,
    /// Wall time in seconds.
    pub seconds: f64,
}

/// A trained decision transformer with its buffer and report.
pub struct Refined {
    /// The variables (save with [`save_refined`]).
    pub varmap: VarMap,
    /// The network, its config's return normalisation and target return set.
    pub net: DtNet,
    /// The final buffer.
    pub buffer: Buffer,
    /// What happened.
    pub report: RefineReport,
    /// The prepared episodes.
    pub episodes: IsingEpisodes,
}

impl std::fmt::Debug for Refined {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Refined")
            .field("report", &self.report)
            .finish_non_exhaustive()
    }
}

/// Pre-trains on random strings and refines (see the module documentation); `on_iteration`
/// sees each iteration's report as it finishes.
pub fn refine(
    cfg: &RefineConfig,
    on_iteration: &(dyn Fn(&IterationReport) + Sync),
) -> Result<Refined> {
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(cfg.threads.max(1))
        .build()
        .map_err(|e| LearningError::Config(format!("cannot build a training pool: {e}")))?;
    pool.install(|| refine_in_pool(cfg, on_iteration))
}

fn refine_in_pool(
    cfg: &RefineConfig,
    on_iteration: &(dyn Fn(&IterationReport) + Sync),
) -> Result<Refined> {
    let start = Instant::now();
    cfg.model.validate()?;
    if !(cfg.mutation_scale.is_finite() && cfg.mutation_scale >= 0.0) {
        return Err(LearningError::Config(format!(
            "mutation_scale must be finite and >= 0, got {}",
            cfg.mutation_scale
        )));
    }
    if cfg.pretrain == 0 || cfg.buffer == 0 {
        return Err(LearningError::Config(
            "pretrain and buffer must be positive".into(),
        ));
    }
    let eps = cfg.task.episodes()?;
    let g = eps.g;
    let label = |rs: &mut [Rollout], dcfg: &DtConfig| -> Result<()> {
        if cfg.label_episodes > 0 {
            label_in_pool(&eps, dcfg, rs, label_seed(cfg.seed), cfg.label_episodes)?;
        }
        Ok(())
    };
    let strings = random_strings(&cfg.model, cfg.seed, cfg.pretrain);
    let mut first = rollouts_in_pool(
        &eps,
        &cfg.model,
        Actor::Fixed(&strings),
        cfg.seed,
        0,
        cfg.pretrain,
    )?;
    let (e_mean, e_sem) = mean_sem(first.iter().map(|r| r.reached));
    label(&mut first, &cfg.model)?;
    let (r_mean, _) = mean_sem(first.iter().map(|r| -r.energy / g));
    let r_sd = (first
        .iter()
        .map(|r| (-r.energy / g - r_mean).powi(2))
        .sum::<f64>()
        / first.len() as f64)
        .sqrt();
    let mut model = cfg.model.clone();
    model.rtg_shift = r_mean;
    model.rtg_scale = r_sd.max(1e-3);
    let mut buffer = if cfg.label_episodes > 0 {
        Buffer::distinct(cfg.buffer)
    } else {
        Buffer::new(cfg.buffer)
    };
    buffer.add(first);
    let varmap = VarMap::new();
    let mut net = DtNet::new(
        &model,
        seeded_var_builder(&varmap, cfg.seed, DTYPE, &Device::Cpu),
    )?;
    let mut trainer = Trainer::new(&varmap, cfg.lr, cfg.clip_norm, cfg.batch, cfg.seed)?;
    let loss = trainer.train(&net, &buffer.items, g, cfg.pretrain_steps)?;
    let mut iterations = vec![IterationReport {
        iteration: 0,
        mean_energy: e_mean,
        sem_energy: e_sem,
        best_energy: buffer.items[0].energy,
        buffer_mean_energy: buffer.mean_energy(),
        target_return: None,
        loss,
        seconds: start.elapsed().as_secs_f64(),
    }];
    on_iteration(&iterations[0]);
    let mut next_episode = cfg.pretrain as u64;
    for it in 1..=cfg.iterations {
        let target = -buffer.items[0].energy / g;
        let mut new = rollouts_in_pool(
            &eps,
            net.config(),
            Actor::Net {
                net: &net,
                target_return: target,
                decode: Decode::Sample {
                    temperature: cfg.temperature,
                },
                seed: cfg.seed.wrapping_add(it as u64),
            },
            cfg.seed,
            next_episode,
            cfg.rollouts,
        )?;
        next_episode += cfg.rollouts as u64;
        let (mean, sem) = mean_sem(new.iter().map(|r| r.reached));
        label(&mut new, net.config())?;
        let strings = mutants(
            &buffer.items,
            net.config(),
            Mutation {
                count: cfg.mutants,
                elite: cfg.elite,
                scale: cfg.mutation_scale,
            },
            cfg.seed,
            it,
        );
        if !strings.is_empty() {
            let mut varied = rollouts_in_pool(
                &eps,
                net.config(),
                Actor::Fixed(&strings),
                cfg.seed,
                next_episode,
                strings.len(),
            )?;
            next_episode += strings.len() as u64;
            label(&mut varied, net.config())?;
            new.extend(varied);
        }
        buffer.add(new);
        let loss = trainer.train(&net, &buffer.items, g, cfg.finetune_steps)?;
        let rep = IterationReport {
            iteration: it,
            mean_energy: mean,
            sem_energy: sem,
            best_energy: buffer.items[0].energy,
            buffer_mean_energy: buffer.mean_energy(),
            target_return: Some(target),
            loss,
            seconds: start.elapsed().as_secs_f64(),
        };
        on_iteration(&rep);
        iterations.push(rep);
    }
    model.target_return = -buffer.items[0].energy / g;
    net = DtNet::new(
        &model,
        candle_nn::VarBuilder::from_varmap(&varmap, DTYPE, &Device::Cpu),
    )?;
    Ok(Refined {
        varmap,
        net,
        buffer,
        report: RefineReport {
            config: cfg.clone(),
            ground_energy: eps.ground_energy,
            g,
            iterations,
            seconds: start.elapsed().as_secs_f64(),
        },
        episodes: eps,
    })
}

/// Writes the weights, the config and the report into `dir`, laid out as
/// [`Layout::DECISION`].
pub fn save_refined(dir: &Path, refined: &Refined) -> Result<()> {
    crate::checkpoint::save(
        dir,
        Layout::DECISION,
        &refined.varmap,
        refined.net.config(),
        &refined.report,
    )
}
