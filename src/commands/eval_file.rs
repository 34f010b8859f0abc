//! `qloop eval --model-file F`: the policies that can serve a model file's system, on its
//! episode (the file's dt, steps, states, bounds), over held-out noise: the time-averaged and
//! the final fidelity with their standard errors, and each policy's paired difference to the
//! reference policy over the same noise (episode `k` runs on noise stream `k` for every policy).

use crate::args::{EpisodeArgs, ModelArgs};
use anyhow::{Result, bail};
use physics::EpisodeSpec;
use policies::episode::{EnsembleSummary, Estimate, run_ensemble};
use serde_json::json;
use std::path::PathBuf;

/// The policies compared on a model file by default: the filter-based rules and the baselines
/// (those that cannot serve the file's system are left out with a note).
pub const FILE_COMPARED: &[&str] = &["greedy", "greedy=lookahead", "paqs", "random", "zero"];

/// What `qloop eval --model-file` needs of the command line.
pub struct FileEval<'a> {
    /// `--model-file`.
    pub model_file: &'a PathBuf,
    /// `--param`.
    pub params: &'a [(String, f64)],
    /// `--steps` (default: the file's).
    pub steps: Option<usize>,
    /// `--policy` (empty: [`FILE_COMPARED`], leaving out those that cannot serve the model).
    pub policies: &'a [String],
    /// `--trajectories` (default 500).
    pub trajectories: Option<u64>,
    /// `--seed`.
    pub seed: u64,
    /// `--threads`.
    pub threads: usize,
    /// `--paired-with` (default: greedy when evaluated, else the first policy).
    pub paired_with: Option<&'a str>,
    /// `--json`.
    pub json: bool,
}

/// One policy's row.
struct Row {
    policy: String,
    summary: EnsembleSummary,
}

fn show(e: Estimate) -> String {
    format!("{:.4} ± {:.4}", e.mean, e.sem)
}

/// Runs the evaluation and prints it.
pub fn run(e: FileEval<'_>) -> Result<()> {
    let args = EpisodeArgs {
        trajectory: crate::args::TrajectoryArgs {
            model: ModelArgs {
                model_file: Some(e.model_file.clone()),
                params: e.params.to_vec(),
                ..ModelArgs::default()
            },
            seed: Some(e.seed),
            steps: e.steps,
            ..Default::default()
        },
        ..Default::default()
    };
    let first: EpisodeSpec = args.episodes(1)?.first;
    let episodes = e.trajectories.unwrap_or(500);
    crate::flags::at_least("trajectories", episodes, 1)?;
    let defaults = e.policies.is_empty();
    let names: Vec<String> = if defaults {
        FILE_COMPARED.iter().map(|s| s.to_string()).collect()
    } else {
        e.policies.to_vec()
    };
    let mut rows = Vec::new();
    for name in &names {
        // `<network>@<weights>`: a learned policy with those weights (a `qloop train` folder).
        let (base, weights) = match name.split_once('@') {
            Some((p, w)) => (p, Some(w)),
            None => (name.as_str(), None),
        };
        let make = || learning::policy_by_name(base, weights);
        let mut probe = make()?;
        if let Err(err) =
            policies::check_controls(probe.as_ref(), &first).and_then(|()| probe.reset(&first))
        {
            if defaults {
                eprintln!("note: {name} is left out: {err}");
                continue;
            }
            bail!("--policy {name}: {err}");
        }
        let summary = run_ensemble(
            |k| EpisodeSpec {
                episode: k,
                ..first.clone()
            },
            episodes,
            || make().expect("built once above"),
            e.threads,
        )?;
        rows.push(Row {
            policy: name.clone(),
            summary,
        });
    }
    if rows.is_empty() {
        bail!("none of the policies can serve this model");
    }
    let reference = e
        .paired_with
        .map(str::to_string)
        .or_else(|| {
            rows.iter()
                .any(|r| r.policy == "greedy")
                .then(|| "greedy".into())
        })
        .unwrap_or_else(|| rows[0].policy.clone());
    let Some(base) = rows.iter().position(|r| r.policy == reference) else {
        bail!("--paired-with {reference}: not among the evaluated policies");
    };
    let paired: Vec<(Option<Estimate>, Option<Estimate>)> = rows
        .iter()
        .map(|r| {
            (
                r.summary.paired(&rows[base].summary, |x| x.average),
                r.summary.paired(&rows[base].summary, |x| x.last),
            )
        })
        .collect();
    if e.json {
        let out: Vec<_> = rows
            .iter()
            .zip(&paired)
            .map(|(r, (pa, pl))| {
                json!({
                    "policy": r.policy,
                    "average_fidelity": r.summary.average_fidelity(),
                    "final_fidelity": r.summary.final_fidelity(),
                    "paired_average": pa,
                    "paired_final": pl,
                    "mean_fidelity": r.summary.fidelity.mean,
                })
            })
            .collect();
        println!(
            "{}",
            serde_json::to_string(&json!({
                "model": first.model.name(),
                "episodes": episodes,
                "seed": e.seed,
                "steps": first.steps,
                "dt": first.dt,
                "paired_with": reference,
                "policies": out,
            }))?
        );
        return Ok(());
    }
    println!(
        "qloop eval: {} ({} episodes x {} steps of dt = {}, seed {}), paired with {reference} over the same noise",
        first.model.name(),
        episodes,
        first.steps,
        first.dt,
        e.seed
    );
    println!(
        "{:<22} {:>18} {:>18} {:>20} {:>20}",
        "policy", "average fidelity", "final fidelity", "paired average", "paired final"
    );
    for (r, (pa, pl)) in rows.iter().zip(&paired) {
        let p = |x: &Option<Estimate>| {
            x.map_or("-".to_string(), |x| {
                format!("{:+.4} ± {:.4}", x.mean, x.sem)
            })
        };
        println!(
            "{:<22} {:>18} {:>18} {:>20} {:>20}",
            r.policy,
            show(r.summary.average_fidelity()),
            show(r.summary.final_fidelity()),
            p(pa),
            p(pl)
        );
    }
    Ok(())
}
