//! `qloop eval`: the transformer against its teacher and the baselines on held-out noise and
//! initial states, in the source paper's scenarios (Fig. 2 at eps = 0 and the unseen
//! eps = 0.5, both Fig. 4 examples, and random initial states); mean fidelity vs time with
//! s.e., final fidelity, times to thresholds, the inference time per step of each policy; a
//! table, a JSON report and one PNG plot per scenario. The `cavity` scenario (asked for by
//! name, as its episodes are 2000 steps long) puts the qubit + cavity model's transformer
//! against the recurrent baselines and the greedy teacher. The evaluation itself is
//! [`learning::evaluation`]; this module checks the options, prints and writes the report.

use crate::{flags, footprint};
use anyhow::{Context, Result, bail};
use clap::Args;
use learning::evaluation::qubit::{self, Options, ScenarioEval, Timing, Weights};
use learning::evaluation::scenarios::{Scenario, scenarios};
use serde::Serialize;
use std::path::PathBuf;
use std::time::Instant;

/// Options of `qloop eval`.
#[derive(Args, Clone, Debug)]
pub struct EvalArgs {
    /// Scenarios, comma-separated: fig2, fig2-eps0.5, fig4a, fig4b, random-init (the qubit,
    /// 100 steps) and cavity (the qubit + cavity model, 2000 steps) [default: the qubit ones].
    #[arg(long, value_delimiter = ',')]
    pub scenario: Vec<String>,
    /// Policies, comma-separated; `<network>@<weights>` evaluates a learned policy with other
    /// weights beside the scenario's own (e.g. transformer@qubit-fig2-optimal) [default:
    /// transformer,greedy,paqs,random,zero and the references optimal,optimal=final,park on the
    /// qubit; transformer,gru,rnn,greedy,random,zero on the cavity].
    #[arg(long, value_delimiter = ',')]
    pub policy: Vec<String>,
    /// Transformer weights for every scenario (a `qloop train` folder or a shipped model)
    /// [default: the shipped model of each scenario].
    #[arg(long)]
    pub weights: Option<String>,
    /// GRU weights (a `qloop train --policy gru` folder or a shipped model) [default: the
    /// scenario's shipped one, e.g. cavity-gru].
    #[arg(long = "gru-weights")]
    pub gru_weights: Option<String>,
    /// RNN weights (a `qloop train --policy rnn` folder or a shipped model) [default: the
    /// scenario's shipped one, e.g. cavity-rnn].
    #[arg(long = "rnn-weights")]
    pub rnn_weights: Option<String>,
    /// Trajectories per policy and scenario, >= 1 (as many as fit in the available memory)
    /// [default: 1000 on the qubit, 200 on the cavity].
    #[arg(long, allow_negative_numbers = true, value_parser = flags::whole::<u64>)]
    pub trajectories: Option<u64>,
    /// Noise seed (and seed of the random initial states); the default lies outside the
    /// seeds that `scripts/train-models.sh` trains on (1, 2, 3, 11).
    #[arg(long, default_value_t = 1_000_003, allow_negative_numbers = true, value_parser = flags::whole::<u64>)]
    pub seed: u64,
    /// Fidelity thresholds in [0, 1] whose first-passage time of the mean curve is reported.
    #[arg(long, value_delimiter = ',', default_value = "0.6,0.7,0.75", allow_hyphen_values = true, value_parser = flags::finite)]
    pub thresholds: Vec<f64>,
    /// Episodes of the single-threaded inference-time measurement (0: skip it).
    #[arg(long = "timing-episodes", default_value_t = 50, allow_negative_numbers = true, value_parser = flags::whole::<usize>)]
    pub timing_episodes: usize,
    /// Threads of the ensembles (0: all cores; at most 4 x the cores).
    #[arg(long, default_value_t = 0, allow_negative_numbers = true, value_parser = flags::whole::<usize>)]
    pub threads: usize,
    /// Folder for `eval.json` and the plots.
    #[arg(long, default_value = "runs/eval")]
    pub out: PathBuf,
    /// The policy every other is paired with, episode by episode over the same noise
    /// [default: greedy when evaluated, else the first policy].
    #[arg(long = "paired-with")]
    pub paired_with: Option<String>,
    /// Print the JSON report on stdout instead of the tables.
    #[arg(long)]
    pub json: bool,
    /// `--model ising`: the Ising chain's Table II instead (see [`super::eval_ising`]).
    #[command(flatten)]
    pub ising: super::eval_ising::IsingEvalArgs,
    /// A model file (docs/models.md) instead of the paper's scenarios: the policies that can
    /// serve its system on its episode (default greedy, paqs, random, zero), time-averaged and
    /// final fidelity, paired over the same noise.
    #[arg(long = "model-file", value_name = "FILE", conflicts_with = "scenario")]
    pub model_file: Option<PathBuf>,
    /// Set a model file's parameter, NAME=VALUE (repeatable; --model-file only).
    #[arg(long = "param", value_name = "NAME=VALUE", value_parser = physics::model_file::parse_override, requires = "model_file")]
    pub params: Vec<(String, f64)>,
}

/// The whole report (`eval.json`).
#[derive(Debug, Serialize)]
struct Report {
    seed: u64,
    scenarios: Vec<ScenarioEval>,
    inference: Vec<Timing>,
    seconds: f64,
}

fn print_tables(report: &Report) {
    for sc in &report.scenarios {
        println!(
            "\n{} — {} ({} trajectories per policy, weights: {})",
            sc.name,
            sc.about,
            sc.trajectories,
            if sc.weights.is_empty() {
                "none".to_string()
            } else {
                sc.weights
                    .iter()
                    .map(|(p, w)| format!("{p} {w}"))
                    .collect::<Vec<_>>()
                    .join(", ")
            }
        );
        let thr: String = sc
            .thresholds
            .iter()
            .map(|t| format!(" {:>10}", format!("t(F>={t})")))
            .collect();
        let against = sc
            .policies
            .iter()
            .find_map(|p| p.paired.as_ref().map(|q| q.against.clone()))
            .unwrap_or_default();
        // The policy column fits the longest name (`transformer@<folder>`, `greedy=hold:10+whole`).
        let w = sc
            .policies
            .iter()
            .map(|p| p.policy.chars().count())
            .max()
            .unwrap_or(0)
            .max(14);
        println!(
            "{:<w$} {:>17} {:>17} {:>17} {:>17} {:>10}{thr}",
            "policy",
            "time-avg F",
            "final F",
            format!("avg - {against}"),
            format!("final - {against}"),
            "late mean"
        );
        let pm = |m: &policies::episode::Estimate| format!("{:.4} ± {:.4}", m.mean, m.sem);
        let signed = |m: &policies::episode::Estimate| format!("{:+.4} ± {:.4}", m.mean, m.sem);
        for p in &sc.policies {
            let times: String = p
                .time_to_threshold
                .iter()
                .map(|t| match t {
                    Some(t) => format!(" {t:>10.2}"),
                    None => format!(" {:>10}", "-"),
                })
                .collect();
            let (da, df) = match &p.paired {
                Some(q) => (signed(&q.average_fidelity), signed(&q.final_fidelity)),
                None => ("-".to_string(), "-".to_string()),
            };
            println!(
                "{:<w$} {:>17} {:>17} {:>17} {:>17} {:>10.4}{times}",
                p.policy,
                pm(&p.average_fidelity),
                pm(&p.final_fidelity),
                da,
                df,
                p.late_fidelity
            );
        }
        println!("plot: {}", sc.plot);
    }
    if !report.inference.is_empty() {
        println!("\ninference time per step (act, one thread, same run)");
        println!(
            "{:<12} {:<12} {:>8} {:>10} {:>10} {:>10}",
            "scenario", "policy", "steps", "p50 [us]", "p99 [us]", "mean [us]"
        );
        for t in &report.inference {
            println!(
                "{:<12} {:<12} {:>8} {:>10.3} {:>10.3} {:>10.3}",
                t.scenario, t.policy, t.steps, t.p50_us, t.p99_us, t.mean_us
            );
        }
    }
    println!(
        "\n'time-avg F': the fidelity averaged over t_1..t_N, episode by episode (the objective of \
         optimal); 'final F': at t_N (the objective of optimal=final; park is the open-loop \
         schedule that a final fidelity rewards); 'avg - X', 'final - X': paired differences to \
         policy X over the same noise; 'late mean': the mean fidelity curve averaged over the \
         second half of the episode; t(F>=x): first time the mean curve reaches x."
    );
}

/// Entry point of `qloop eval`.
pub fn run(args: EvalArgs) -> Result<()> {
    if let Some(model_file) = &args.model_file {
        if args.ising.model.is_some() {
            bail!("--model-file evaluates the file's system; leave out --model");
        }
        let i = &args.ising;
        for (given, flag) in [
            (!i.n.is_empty(), "--n"),
            (!i.norm.is_empty(), "--norm"),
            (i.eval_episodes.is_some(), "--eval-episodes"),
            (i.best_of.is_some(), "--best-of"),
            (i.train_seed.is_some(), "--train-seed"),
        ] {
            if given {
                bail!(
                    "{flag} belongs to --model ising; a model file's evaluation takes --trajectories, --steps, --param and --policy"
                );
            }
        }
        return super::eval_file::run(super::eval_file::FileEval {
            model_file,
            params: &args.params,
            steps: i.dt.steps,
            policies: &args.policy,
            trajectories: args.trajectories,
            seed: args.seed,
            threads: crate::limits::threads("threads", args.threads)?,
            paired_with: args.paired_with.as_deref(),
            json: args.json,
        });
    }
    if args.ising.model == Some(crate::args::ModelKind::Ising) {
        return super::eval_ising::run(super::eval_ising::IsingEval {
            ising: &args.ising,
            weights: args.weights.as_deref(),
            seed: args.seed,
            threads: args.threads,
            out: &args.out,
            json: args.json,
        });
    }
    let start = Instant::now();
    if let Some(n) = args.trajectories {
        flags::at_least("trajectories", n, 1)?;
    }
    for &t in &args.thresholds {
        flags::float(
            "thresholds",
            t,
            (0.0..=1.0).contains(&t),
            "a fidelity threshold lies in [0, 1]",
        )?;
    }
    let threads = crate::limits::threads("threads", args.threads)?;
    let all = scenarios();
    let chosen: Vec<Scenario> = if args.scenario.is_empty() {
        all.iter().copied().filter(|s| !s.cavity).collect()
    } else {
        args.scenario
            .iter()
            .map(|n| {
                all.iter().copied().find(|s| s.name == n).with_context(|| {
                    format!(
                        "unknown scenario {n:?} (expected one of {})",
                        all.iter().map(|s| s.name).collect::<Vec<_>>().join(", ")
                    )
                })
            })
            .collect::<Result<_>>()?
    };
    let policies_of = |sc: &Scenario| -> Vec<String> {
        if args.policy.is_empty() {
            sc.policies.iter().map(|p| p.to_string()).collect()
        } else {
            args.policy.clone()
        }
    };
    if let Some(r) = &args.paired_with
        && let Some(sc) = chosen.iter().find(|sc| !policies_of(sc).contains(r))
    {
        bail!(
            "--paired-with {r}: not among the policies of scenario {} ({})",
            sc.name,
            policies_of(sc).join(", ")
        );
    }
    for sc in &chosen {
        let trajectories = args.trajectories.unwrap_or(sc.trajectories);
        let row = 3 * sc.steps as u128 + 2;
        crate::limits::check_memory(
            footprint::parallel_ensemble(trajectories.into(), row, threads as u128),
            &format!(
                "qloop eval of {trajectories} trajectories x {} steps ({})",
                sc.steps, sc.name
            ),
            "--trajectories",
        )?;
    }
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    let bar = crate::progress::progress_bar(
        chosen.iter().map(|sc| policies_of(sc).len() as u64).sum(),
        "ensembles (scenario x policy)",
        !args.json && std::io::IsTerminal::is_terminal(&std::io::stderr()),
    );
    let weights = Weights {
        transformer: args.weights.clone(),
        gru: args.gru_weights.clone(),
        rnn: args.rnn_weights.clone(),
    };
    let opts = Options {
        trajectories: args.trajectories,
        seed: args.seed,
        thresholds: &args.thresholds,
        threads: args.threads,
        out: &args.out,
        weights: &weights,
        reference: args.paired_with.as_deref(),
    };
    let mut results = Vec::new();
    for sc in &chosen {
        results.push(qubit::evaluate(&opts, sc, &policies_of(sc), &|| {
            bar.inc(1)
        })?);
    }
    bar.finish_and_clear();
    let mut inference = Vec::new();
    if args.timing_episodes > 0 {
        // One timing per system: on fig2 for the qubit, on the scenario itself for the cavity.
        if let Some(sc) = chosen.iter().find(|s| !s.cavity) {
            inference.extend(qubit::inference_times(
                &opts,
                &all[0],
                &policies_of(sc),
                args.timing_episodes,
            )?);
        }
        if let Some(sc) = chosen.iter().find(|s| s.cavity) {
            let episodes = args.timing_episodes.div_ceil(20);
            inference.extend(qubit::inference_times(
                &opts,
                sc,
                &policies_of(sc),
                episodes,
            )?);
        }
    }
    let report = Report {
        seed: args.seed,
        scenarios: results,
        inference,
        seconds: start.elapsed().as_secs_f64(),
    };
    let path = args.out.join("eval.json");
    std::fs::write(&path, serde_json::to_string_pretty(&report)?)
        .with_context(|| format!("writing {}", path.display()))?;
    if args.json {
        println!("{}", serde_json::to_string(&report)?);
    } else {
        print_tables(&report);
        println!("report: {}   ({:.1} s)", path.display(), report.seconds);
    }
    Ok(())
}
