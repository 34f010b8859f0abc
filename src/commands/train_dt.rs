//! `qloop train --policy decision-transformer --model ising`: the decision transformer of
//! ground-state preparation, pre-trained on random control strings and iteratively refined
//! (`learning::refine`), with a progress bar of the mean energy per iteration.

use super::train::TrainArgs;
use crate::args::ModelKind;
use anyhow::{Result, bail};
use clap::Args;
use learning::DtConfig;
use learning::bins::Bins;
use learning::refine::{IsingTask, IterationReport, RefineConfig, Refined, refine, save_refined};
use physics::ModelSpec;
use serde::{Deserialize, Serialize};
use serde_json::json;

/// Options of the decision transformer's training (shared by `qloop train` and
/// `qloop eval --model ising`).
#[derive(Args, Clone, Debug, Default, Serialize, Deserialize)]
pub struct DtTrainArgs {
    /// Decision transformer: random strings of the pre-training set [default: 256].
    #[arg(long)]
    pub pretrain: Option<usize>,
    /// Decision transformer: refinement iterations [default: 10].
    #[arg(long)]
    pub iterations: Option<usize>,
    /// Decision transformer: rollouts per iteration, M [default: 48].
    #[arg(long)]
    pub rollouts: Option<usize>,
    /// Decision transformer: buffer size (the lowest energies are kept) [default: 256].
    #[arg(long)]
    pub buffer: Option<usize>,
    /// Decision transformer: optimiser steps of the pre-training [default: 600].
    #[arg(long = "pretrain-steps")]
    pub pretrain_steps: Option<usize>,
    /// Decision transformer: optimiser steps of each fine-tuning [default: 200].
    #[arg(long = "finetune-steps")]
    pub finetune_steps: Option<usize>,
    /// Decision transformer: decision segments per episode (must divide --steps) [default: 40].
    #[arg(long)]
    pub segments: Option<usize>,
    /// Decision transformer: action bins, offsets from the linear sweep (odd) [default: 17].
    #[arg(long)]
    pub bins: Option<usize>,
    /// Decision transformer: largest offset from the linear sweep [default: 4].
    #[arg(long = "max-offset")]
    pub max_offset: Option<f64>,
    /// SSE steps per episode of the chain [default: 2000].
    #[arg(long)]
    pub steps: Option<usize>,
    /// Decision transformer: sampling temperature of the refinement rollouts [default: 0.2].
    #[arg(long)]
    pub temperature: Option<f64>,
    /// Decision transformer: label each control string with its mean final energy over this
    /// many fixed noise episodes (common random numbers); 0 labels each rollout with the
    /// energy it reached on its own noise, which the measurement noise swamps [default: 16].
    #[arg(long = "label-episodes")]
    pub label_episodes: Option<usize>,
}

impl DtTrainArgs {
    /// The refinement config of chain `model` with training `seed`, `threads`, `lr`, `batch`.
    pub fn config(
        &self,
        model: ModelSpec,
        seed: u64,
        threads: usize,
        lr: f64,
        batch: usize,
    ) -> Result<RefineConfig> {
        let ModelSpec::Ising(params) = model else {
            bail!("the decision transformer is trained on --model ising");
        };
        let d = RefineConfig::default();
        let dm = DtConfig::default();
        let max = self.max_offset.unwrap_or(dm.bins.max);
        let cfg = RefineConfig {
            task: IsingTask {
                params,
                steps: self.steps.unwrap_or(d.task.steps),
                margin: d.task.margin.max(max),
            },
            model: DtConfig {
                segments: self.segments.unwrap_or(dm.segments),
                bins: Bins {
                    count: self.bins.unwrap_or(dm.bins.count),
                    min: -max,
                    max,
                },
                ..dm
            },
            pretrain: self.pretrain.unwrap_or(d.pretrain),
            iterations: self.iterations.unwrap_or(d.iterations),
            rollouts: self.rollouts.unwrap_or(d.rollouts),
            buffer: self.buffer.unwrap_or(d.buffer),
            pretrain_steps: self.pretrain_steps.unwrap_or(d.pretrain_steps),
            finetune_steps: self.finetune_steps.unwrap_or(d.finetune_steps),
            batch,
            lr,
            temperature: self.temperature.unwrap_or(d.temperature),
            label_episodes: self.label_episodes.unwrap_or(d.label_episodes),
            seed,
            threads,
            ..d
        };
        cfg.model.validate()?;
        if !cfg.task.steps.is_multiple_of(cfg.model.segments) {
            bail!(
                "--segments {} must divide --steps {}",
                cfg.model.segments,
                cfg.task.steps
            );
        }
        Ok(cfg)
    }
}

/// Trains under `cfg` with a progress bar (hidden when `show` is false) that shows the mean
/// energy of each iteration's rollouts, in units of `g`.
pub fn train_with_progress(cfg: &RefineConfig, label: &str, show: bool) -> Result<Refined> {
    let bar = if show {
        let bar = indicatif::ProgressBar::new(cfg.iterations as u64 + 1);
        let style = indicatif::ProgressStyle::with_template(&format!(
            "{{bar:30}} {{pos}}/{{len}} {label} iterations [{{elapsed_precise}}] {{msg}}"
        ))
        .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar());
        bar.set_style(style);
        bar.set_message("pre-training on random strings");
        bar
    } else {
        indicatif::ProgressBar::hidden()
    };
    let g = cfg.task.params.g;
    let on = |r: &IterationReport| {
        bar.set_message(format!(
            "iteration {}: reached E/g {:.4}, best label {:.4}, buffer {:.4}",
            r.iteration,
            r.mean_energy / g,
            r.best_energy / g,
            r.buffer_mean_energy / g
        ));
        bar.inc(1);
        tracing::info!(
            iteration = r.iteration,
            mean_energy_over_g = r.mean_energy / g,
            best_over_g = r.best_energy / g,
            buffer_mean_over_g = r.buffer_mean_energy / g,
            loss = r.loss,
            "refinement"
        );
    };
    let out = refine(cfg, &on)?;
    bar.finish_and_clear();
    Ok(out)
}

/// `qloop train --policy decision-transformer`: trains and writes `--out`.
pub fn run(args: &TrainArgs) -> Result<()> {
    let model = &args.model;
    if model.kind() != ModelKind::Ising {
        bail!("--policy decision-transformer trains on --model ising");
    }
    let (out, json_out) = (args.out.as_path(), args.json);
    let cfg = args.dt.config(
        model.spec(model.single_n()?)?,
        args.seed,
        args.threads,
        args.lr,
        args.batch,
    )?;
    let trained = train_with_progress(&cfg, "decision transformer", !json_out)?;
    save_refined(out, &trained)?;
    let r = &trained.report;
    let g = r.g;
    if json_out {
        println!(
            "{}",
            serde_json::to_string(&json!({
                "out": out.display().to_string(),
                "ground_energy": r.ground_energy,
                "iterations": r.iterations,
                "target_return": trained.net.config().target_return,
                "seconds": r.seconds,
            }))?
        );
    } else {
        println!("iteration  reached E/g (s.e.)     best label  buffer mean label  loss");
        for it in &r.iterations {
            println!(
                "{:>9}  {:>9.4} ± {:<8.4} {:>10.4} {:>17.4} {:>6.3}",
                it.iteration,
                it.mean_energy / g,
                it.sem_energy / g,
                it.best_energy / g,
                it.buffer_mean_energy / g,
                it.loss
            );
        }
        println!(
            "ground energy E0/g {:.4}; checkpoint {} ({:.1} s)",
            r.ground_energy / g,
            out.display(),
            r.seconds
        );
    }
    Ok(())
}
