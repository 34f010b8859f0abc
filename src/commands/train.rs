//! `qloop train --policy transformer|rnn|gru`: train a feedback policy on a teacher dataset;
//! `--policy decision-transformer --model ising` trains the chain's decision transformer
//! ([`super::train_dt`]).

use crate::{flags, footprint};
use anyhow::{Context, Result, bail};
use clap::Args;
use learning::training::{OptimizerKind, TrainIo, train, train_net};
use learning::{Dataset, ModelConfig, RecurrentConfig, RecurrentKind, RecurrentNet, TrainConfig};
use serde_json::json;
use std::path::PathBuf;

/// Options of `qloop train`.
#[derive(Args, Clone, Debug)]
pub struct TrainArgs {
    /// Which policy to train: transformer, the recurrent baselines rnn and gru (on a teacher
    /// dataset), or decision-transformer (with --model ising, no dataset).
    #[arg(long, default_value = "transformer")]
    pub policy: String,
    /// Dataset folder written by `qloop dataset` (transformer, rnn, gru). Repeat to train on
    /// several, joined in the order given (same system, teacher, dt, steps and bins; e.g.
    /// teacher-driven data and DAgger data from `qloop dataset --driver`); the validation
    /// set is the tail of the joined trajectories, so from the last folder.
    #[arg(long)]
    pub data: Vec<PathBuf>,
    /// The chain of the decision transformer (--model ising --n N --norm ...).
    #[command(flatten)]
    pub model: crate::args::ModelArgs,
    /// Sizes of the decision transformer's refinement.
    #[command(flatten)]
    pub dt: super::train_dt::DtTrainArgs,
    /// Checkpoint folder (model.safetensors + model.json + train.json).
    #[arg(long, short)]
    pub out: PathBuf,
    /// Transformer size preset: default (2+2 layers, d 64), tiny or paper (6+6, d 512)
    /// [default: default].
    #[arg(long)]
    pub preset: Option<String>,
    /// Most steps per episode the network takes [default: the preset's (128 for default and
    /// tiny), or the dataset's steps where those are more]. Fine-tuning a model with a shorter
    /// context extends its learned position tables (new positions start as its last one).
    #[arg(long, allow_negative_numbers = true, value_parser = flags::whole::<usize>)]
    pub context: Option<usize>,
    /// Record increments per token: the policy decides once per stride and holds (long
    /// episodes, e.g. 10 for the 2000-step cavity episodes), >= 1 [default: 1].
    #[arg(long, allow_negative_numbers = true, value_parser = flags::whole::<usize>)]
    pub stride: Option<usize>,
    /// Hidden width of rnn and gru, >= 1 [default: 128].
    #[arg(long, allow_negative_numbers = true, value_parser = flags::whole::<usize>)]
    pub hidden: Option<usize>,
    /// Window of rnn and gru: the most record increments a control sees, >= 1 [default: 60].
    #[arg(long, allow_negative_numbers = true, value_parser = flags::whole::<usize>)]
    pub window: Option<usize>,
    /// Feed the record only, not the applied controls (the transformer's decoder tokens all
    /// become the start token): a network that sees its previous control learns to copy it,
    /// which drifts in closed loop.
    #[arg(long = "record-only")]
    pub record_only: bool,
    /// How the served policy reads its control off the logits, stored in model.json:
    /// argmax (the centre of the most likely bin) or mean (the softmax-mean control; a
    /// policy name's `=argmax` / `=mean` suffix overrides it) [default: argmax; mean on data
    /// with several controls, whose bins are read control by control: each control's own
    /// argmax, taken apart, can make a combination that a teacher switching between the
    /// corners of its box seldom applies].
    #[arg(long)]
    pub readout: Option<String>,
    /// Start from these weights (a checkpoint folder or its model.safetensors) to fine-tune.
    #[arg(long = "init-from")]
    pub init_from: Option<PathBuf>,
    /// Optimiser: radam or adamw.
    #[arg(long, default_value = "radam")]
    pub optimizer: String,
    /// Learning rate, > 0.
    #[arg(long, default_value_t = 1e-3, allow_hyphen_values = true, value_parser = flags::finite)]
    pub lr: f64,
    /// Weight of the cross-entropy to the teacher's bins, >= 0. Validation and early stopping
    /// use the cross-entropy where it is trained on; at 0 they use the training objective.
    #[arg(long = "cross-entropy-weight", default_value_t = 1.0, allow_hyphen_values = true, value_parser = flags::finite)]
    pub cross_entropy_weight: f64,
    /// Weight of the fidelity loss through the simulated next state (the paper's second
    /// loss), added to the objective, >= 0 (transformer, stride 1).
    #[arg(long = "fidelity-weight", default_value_t = 0.0, allow_hyphen_values = true, value_parser = flags::finite)]
    pub fidelity_weight: f64,
    /// Weight of the regret loss against the dynamic-programming optimum, added to the
    /// objective, >= 0 (transformer, stride 1, the bare qubit): the time-averaged fidelity
    /// the network's control distribution gives up at each decision, with the optimum's
    /// table as the critic. `--cross-entropy-weight 0 --regret-weight 1` on data driven by
    /// the network itself (`qloop dataset --driver transformer`) trains on the objective.
    #[arg(long = "regret-weight", default_value_t = 0.0, allow_hyphen_values = true, value_parser = flags::finite)]
    pub regret_weight: f64,
    /// Weight of the rotation loss, added to the objective, >= 0 (transformer, any stride,
    /// the qubit or qubit-cavity data): at each decision, the reduced fidelity the network's
    /// control distribution gives up right after its held rotation against the best bin, in
    /// the filter state of the data. It is the greedy rule's own objective, so beside the
    /// cross-entropy it weights each decision by what a wrong control costs.
    #[arg(long = "rotation-weight", default_value_t = 0.0, allow_hyphen_values = true, value_parser = flags::finite)]
    pub rotation_weight: f64,
    /// Weight of the anchor, the cross-entropy to the controls the data applied, >= 0: on
    /// data the network drove itself, a trust region that keeps it near the driving policy
    /// while --regret-weight improves it (transformer, stride 1).
    #[arg(long = "anchor-weight", default_value_t = 0.0, allow_hyphen_values = true, value_parser = flags::finite)]
    pub anchor_weight: f64,
    /// Feed the transformer's decoder its own previous controls (the argmax of this many
    /// passes without gradient) instead of the data's applied ones: a network trained on
    /// another policy's controls leans on them and drifts in closed loop (0: the data's).
    #[arg(long = "own-tokens", default_value_t = 0, allow_negative_numbers = true, value_parser = flags::whole::<usize>)]
    pub own_tokens: usize,
    /// Batch size, >= 1.
    #[arg(long, default_value_t = 32, allow_negative_numbers = true, value_parser = flags::whole::<usize>)]
    pub batch: usize,
    /// Maximum epochs, >= 1 (early stopping on the validation loss may stop sooner).
    #[arg(long, default_value_t = 100, allow_negative_numbers = true, value_parser = flags::whole::<usize>)]
    pub epochs: usize,
    /// Stop after this many optimiser steps, >= 1.
    #[arg(long = "max-steps", allow_negative_numbers = true, value_parser = flags::whole::<u64>)]
    pub max_steps: Option<u64>,
    /// Also evaluate on the validation set (and checkpoint a new best) every this many steps
    /// (0: after each epoch only; an rnn/gru epoch is every (trajectory, step) pair).
    #[arg(long = "eval-every", default_value_t = 0, allow_negative_numbers = true, value_parser = flags::whole::<usize>)]
    pub eval_every: usize,
    /// Stop after this many seconds, > 0.
    #[arg(long = "max-seconds", allow_hyphen_values = true, value_parser = flags::finite)]
    pub max_seconds: Option<f64>,
    /// Where to train: cpu, cuda or cuda:N (GPU N; needs a build with `--features cuda`).
    #[arg(long, default_value = "cpu")]
    pub device: String,
    /// Threads of the training pool with one shard, 1 to 4 x the cores (one is faster than
    /// two for small models on this machine; use --shards for more cores, each shard then on
    /// its own thread).
    #[arg(long, default_value_t = 1, allow_negative_numbers = true, value_parser = flags::whole::<usize>)]
    pub threads: usize,
    /// Shards of each batch whose gradients are computed at once, each on its own thread,
    /// and summed (data parallelism: --shards 2 runs about twice as many steps per second on
    /// two cores), 1 to the batch size and 4 x the cores. The result depends on the shards,
    /// not on the threads.
    #[arg(long, default_value_t = 1, allow_negative_numbers = true, value_parser = flags::whole::<usize>)]
    pub shards: usize,
    /// Seed of the initialisation and the batch order.
    #[arg(long, default_value_t = 0, allow_negative_numbers = true, value_parser = flags::whole::<u64>)]
    pub seed: u64,
    /// Print one JSON summary on stdout.
    #[arg(long)]
    pub json: bool,
}

/// Checks every number of the options (with the flag's name) before anything is loaded.
fn check(args: &TrainArgs) -> Result<()> {
    flags::positive("lr", args.lr)?;
    flags::non_negative("cross-entropy-weight", args.cross_entropy_weight)?;
    flags::non_negative("fidelity-weight", args.fidelity_weight)?;
    flags::non_negative("regret-weight", args.regret_weight)?;
    flags::non_negative("rotation-weight", args.rotation_weight)?;
    flags::non_negative("anchor-weight", args.anchor_weight)?;
    if args.cross_entropy_weight
        + args.fidelity_weight
        + args.regret_weight
        + args.rotation_weight
        + args.anchor_weight
        <= 0.0
    {
        bail!(
            "--cross-entropy-weight, --fidelity-weight, --regret-weight, --rotation-weight and --anchor-weight are all 0: nothing to train on"
        );
    }
    flags::at_least("batch", args.batch as u64, 1)?;
    flags::at_least("shards", args.shards as u64, 1)?;
    crate::limits::threads("shards", args.shards)?;
    if args.shards > args.batch {
        bail!("--shards {} exceeds --batch {}", args.shards, args.batch);
    }
    flags::at_least("epochs", args.epochs as u64, 1)?;
    if let Some(n) = args.max_steps {
        flags::at_least("max-steps", n, 1)?;
    }
    if let Some(s) = args.max_seconds {
        flags::seconds("max-seconds", s, false)?;
    }
    flags::at_least("threads", args.threads as u64, 1)?;
    crate::limits::threads("threads", args.threads)?;
    for (flag, v) in [
        ("context", args.context),
        ("stride", args.stride),
        ("hidden", args.hidden),
        ("window", args.window),
    ] {
        if let Some(v) = v {
            flags::at_least(flag, v as u64, 1)?;
        }
    }
    Ok(())
}

/// Process set-up of `qloop train`, called first in `main`, before any thread starts.
///
/// With `--shards` above 1 the shards are the parallelism, and candle's matrix products must
/// then run serially inside each shard: in candle's parallel mode two concurrent shards ran
/// slower together than one (`qloop bench --only train`). Candle reads the mode from
/// `RAYON_NUM_THREADS` at every product, so it is set to 1 here unless the user set it; the
/// training pools name their thread counts, which that variable does not change.
pub fn before_threads(args: &TrainArgs) {
    if args.shards > 1 && std::env::var_os("RAYON_NUM_THREADS").is_none() {
        // SAFETY: called from `main` before any thread is spawned, so nothing reads the
        // environment concurrently.
        unsafe { std::env::set_var("RAYON_NUM_THREADS", "1") };
    }
}

/// Entry point of `qloop train`.
pub fn run(args: TrainArgs) -> Result<()> {
    check(&args)?;
    if args.policy == "decision-transformer" {
        return super::train_dt::run(super::train_dt::DtTrain {
            dt: &args.dt,
            model: &args.model,
            seed: args.seed,
            threads: args.threads,
            lr: args.lr,
            batch: args.batch,
            out: &args.out,
            json: args.json,
        });
    }
    let recurrent = match args.policy.as_str() {
        "transformer" => None,
        "rnn" => Some(RecurrentKind::Rnn),
        "gru" => Some(RecurrentKind::Gru),
        other => bail!(
            "training {other:?} is not built (expected --policy transformer, rnn, gru or decision-transformer)"
        ),
    };
    let transformer_only = [
        ("preset", args.preset.is_some()),
        ("stride", args.stride.is_some()),
        ("context", args.context.is_some()),
    ];
    let recurrent_only = [
        ("hidden", args.hidden.is_some()),
        ("window", args.window.is_some()),
    ];
    let (misplaced, owner) = match recurrent {
        None => (&recurrent_only[..], "--policy rnn and gru"),
        Some(_) => (&transformer_only[..], "--policy transformer"),
    };
    if let Some((flag, _)) = misplaced.iter().find(|(_, set)| *set) {
        bail!(
            "--{flag} applies to {owner} only, not --policy {}",
            args.policy
        );
    }
    let mut model = match args.preset.as_deref().unwrap_or("default") {
        "default" => ModelConfig::default(),
        "tiny" => ModelConfig::tiny(),
        "paper" => ModelConfig::paper(),
        other => bail!("unknown preset {other:?} (expected default, tiny or paper)"),
    };
    let optimizer = match args.optimizer.as_str() {
        "radam" => OptimizerKind::RAdam,
        "adamw" => OptimizerKind::AdamW,
        other => bail!("unknown optimizer {other:?} (expected radam or adamw)"),
    };
    if args.data.is_empty() {
        bail!(
            "--policy {} needs --data DIR (from `qloop dataset`)",
            args.policy
        );
    }
    crate::limits::check_memory(
        footprint::files_in(&args.data).saturating_mul(2),
        "loading and joining the --data folders",
        "the --data folders (or train on fewer at once)",
    )?;
    let parts = args
        .data
        .iter()
        .map(|dir| Dataset::load(dir).with_context(|| format!("reading dataset {}", dir.display())))
        .collect::<Result<Vec<_>>>()?;
    let data = Dataset::concat(&parts).context("joining the --data folders")?;
    drop(parts);
    let readout: learning::bins::Readout = match &args.readout {
        Some(r) => r.parse()?,
        None if data.controls() > 1 => learning::bins::Readout::Mean,
        None => learning::bins::Readout::Argmax,
    };
    model.stride = args.stride.unwrap_or(1);
    model.readout = readout;
    model.control_input = !args.record_only;
    model.context = args
        .context
        .unwrap_or(model.context.max(model.tokens(data.steps)));
    let cfg = TrainConfig {
        optimizer,
        lr: args.lr,
        cross_entropy_weight: args.cross_entropy_weight,
        fidelity_weight: args.fidelity_weight,
        regret_weight: args.regret_weight,
        rotation_weight: args.rotation_weight,
        anchor_weight: args.anchor_weight,
        own_tokens: args.own_tokens,
        shards: args.shards,
        batch_size: args.batch,
        epochs: args.epochs,
        seed: args.seed,
        threads: args.threads,
        max_seconds: args.max_seconds,
        max_steps: args.max_steps,
        eval_every: args.eval_every,
        progress: !args.json,
        device: args.device.parse()?,
        ..TrainConfig::default()
    };
    let init_from = args.init_from.map(|p| {
        if p.is_dir() {
            p.join("model.safetensors")
        } else {
            p
        }
    });
    let io = TrainIo {
        init_from,
        checkpoint_dir: Some(args.out.clone()),
    };
    let report = match recurrent {
        None => train(&data, &model, &cfg, &io)?.report,
        Some(kind) => {
            let defaults = RecurrentConfig::default();
            let base = RecurrentConfig {
                kind,
                hidden: args.hidden.unwrap_or(defaults.hidden),
                window: args.window.unwrap_or(defaults.window),
                readout,
                control_input: !args.record_only,
                ..RecurrentConfig::default()
            };
            train_net::<RecurrentNet>(&data, &base, &cfg, &io)?.report
        }
    };
    let r = &report;
    let best = r.best.and_then(|i| r.curve.get(i));
    if args.json {
        println!(
            "{}",
            serde_json::to_string(
                &json!({"out": args.out.display().to_string(), "steps": r.steps, "step_ms": r.step_ms,
                "initial_val_loss": r.initial_val_loss, "best_val_loss": best.map(|b| b.val_loss), "stopped": r.stopped})
            )?
        );
    } else {
        println!(
            "{} steps ({:.1} ms each), validation loss {:.4} -> {}; stopped: {}; checkpoint {}",
            r.steps,
            r.step_ms,
            r.initial_val_loss,
            best.map_or("-".into(), |b| format!("{:.4}", b.val_loss)),
            r.stopped,
            args.out.display()
        );
    }
    Ok(())
}
