//! `qloop train --policy decision-transformer --model ising`: the decision transformer of
//! ground-state preparation, pre-trained on random control strings and iteratively refined
//! (`learning::refine`), with a progress bar of the mean energy per iteration.

use crate::args::{ModelArgs, ModelKind};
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
    /// Decision transformer: random strings of the pre-training set, >= 1 [default: 256].
    #[arg(long, allow_negative_numbers = true, value_parser = crate::flags::whole::<usize>)]
    pub pretrain: Option<usize>,
    /// Decision transformer: refinement iterations [default: 10].
    #[arg(long, allow_negative_numbers = true, value_parser = crate::flags::whole::<usize>)]
    pub iterations: Option<usize>,
    /// Decision transformer: rollouts per iteration, M >= 1 [default: 48].
    #[arg(long, allow_negative_numbers = true, value_parser = crate::flags::whole::<usize>)]
    pub rollouts: Option<usize>,
    /// Decision transformer: mutants per iteration, smooth variations of the buffer's best
    /// strings played open loop and labelled like the rollouts (0: the network's rollouts
    /// alone) [default: 48].
    #[arg(long, allow_negative_numbers = true, value_parser = crate::flags::whole::<usize>)]
    pub mutants: Option<usize>,
    /// Decision transformer: the best strings of the buffer that the mutants vary, >= 1
    /// [default: 8].
    #[arg(long, allow_negative_numbers = true, value_parser = crate::flags::whole::<usize>)]
    pub elite: Option<usize>,
    /// Decision transformer: largest amplitude of a mutant's detour from its elite string, as a
    /// fraction of --max-offset, >= 0 [default: 0.5].
    #[arg(long = "mutation-scale", allow_hyphen_values = true, value_parser = crate::flags::finite)]
    pub mutation_scale: Option<f64>,
    /// Decision transformer: buffer size (the lowest energies are kept), >= 1 [default: 256].
    #[arg(long, allow_negative_numbers = true, value_parser = crate::flags::whole::<usize>)]
    pub buffer: Option<usize>,
    /// Decision transformer: optimiser steps of the pre-training [default: 600].
    #[arg(long = "pretrain-steps", allow_negative_numbers = true, value_parser = crate::flags::whole::<usize>)]
    pub pretrain_steps: Option<usize>,
    /// Decision transformer: optimiser steps of each fine-tuning [default: 200].
    #[arg(long = "finetune-steps", allow_negative_numbers = true, value_parser = crate::flags::whole::<usize>)]
    pub finetune_steps: Option<usize>,
    /// Decision transformer: decision segments per episode, >= 2 (must divide --steps)
    /// [default: 40].
    #[arg(long, allow_negative_numbers = true, value_parser = crate::flags::whole::<usize>)]
    pub segments: Option<usize>,
    /// Decision transformer: action bins, offsets from the linear sweep (odd, >= 3) [default: 17].
    #[arg(long, allow_negative_numbers = true, value_parser = crate::flags::whole::<usize>)]
    pub bins: Option<usize>,
    /// Decision transformer: largest offset from the linear sweep, > 0 [default: 4].
    #[arg(long = "max-offset", allow_hyphen_values = true, value_parser = crate::flags::finite)]
    pub max_offset: Option<f64>,
    /// SSE steps per episode of the chain, 1..=4294967295 [default: 2000] (with `qloop eval
    /// --model-file`, the file's episode length [default: the file's]).
    #[arg(long, allow_negative_numbers = true, value_parser = crate::flags::whole::<usize>)]
    pub steps: Option<usize>,
    /// Decision transformer: sampling temperature of the refinement rollouts, >= 0 [default: 0.2].
    #[arg(long, allow_hyphen_values = true, value_parser = crate::flags::finite)]
    pub temperature: Option<f64>,
    /// Decision transformer: label each control string with its mean final energy over this
    /// many fixed noise episodes (common random numbers); 0 labels each rollout with the
    /// energy it reached on its own noise, which the measurement noise swamps [default: 16].
    #[arg(long = "label-episodes", allow_negative_numbers = true, value_parser = crate::flags::whole::<usize>)]
    pub label_episodes: Option<usize>,
}

impl DtTrainArgs {
    /// Checks every number given (with the flag's name).
    fn check(&self) -> Result<()> {
        use crate::flags;
        let at_least = |flag: &str, v: Option<usize>, min: u64| {
            v.map_or(Ok(()), |v| flags::at_least(flag, v as u64, min))
        };
        at_least("pretrain", self.pretrain, 1)?;
        at_least("rollouts", self.rollouts, 1)?;
        at_least("buffer", self.buffer, 1)?;
        at_least("elite", self.elite, 1)?;
        at_least("segments", self.segments, 2)?;
        at_least("bins", self.bins, 3)?;
        if let Some(b) = self.bins
            && b % 2 == 0
        {
            bail!(
                "invalid value {b} for --bins: must be odd (offset 0, the sweep itself, is the middle bin)"
            );
        }
        if let Some(steps) = self.steps {
            flags::count(
                "steps",
                steps as u64,
                1,
                physics::MAX_STEPS as u64,
                "an episode's steps are a uint32 on the wire",
            )?;
        }
        if let Some(m) = self.max_offset {
            flags::positive("max-offset", m)?;
        }
        if let Some(m) = self.mutation_scale {
            flags::non_negative("mutation-scale", m)?;
        }
        if let Some(t) = self.temperature {
            flags::non_negative("temperature", t)?;
        }
        Ok(())
    }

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
        self.check()?;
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
            mutants: self.mutants.unwrap_or(d.mutants),
            elite: self.elite.unwrap_or(d.elite),
            mutation_scale: self.mutation_scale.unwrap_or(d.mutation_scale),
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
        let strings =
            cfg.pretrain as u128 + cfg.buffer as u128 + cfg.rollouts as u128 + cfg.mutants as u128;
        crate::limits::check_memory(
            crate::footprint::rollouts(strings, cfg.model.segments as u128),
            &format!(
                "the decision transformer's {strings} control strings x {} segments",
                cfg.model.segments
            ),
            "--pretrain, --buffer, --rollouts, --mutants or --segments",
        )?;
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

/// What `qloop train --policy decision-transformer` takes from `qloop train`'s options.
#[derive(Clone, Copy, Debug)]
pub struct DtTrain<'a> {
    /// The decision transformer's options.
    pub dt: &'a DtTrainArgs,
    /// The model flags (`--model ising` and its parameters).
    pub model: &'a ModelArgs,
    /// `--seed`.
    pub seed: u64,
    /// `--threads` (0: all cores).
    pub threads: usize,
    /// `--lr`.
    pub lr: f64,
    /// `--batch`.
    pub batch: usize,
    /// `--out`.
    pub out: &'a std::path::Path,
    /// `--json`.
    pub json: bool,
}

/// `qloop train --policy decision-transformer`: trains and writes `--out`.
pub fn run(args: DtTrain<'_>) -> Result<()> {
    let model = args.model;
    if model.kind() != ModelKind::Ising {
        bail!("--policy decision-transformer trains on --model ising");
    }
    let (out, json_out) = (args.out, args.json);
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
