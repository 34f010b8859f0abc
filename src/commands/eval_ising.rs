//! `qloop eval --model ising`: the source paper's Table II (docs/physics.md, system 3) —
//! ground-state preparation on the Ising chain for each chain length and measurement
//! normalisation: the exact ground energy of `H(lambda_T)`, the linear sweep, the best of K
//! random control strings, and the decision transformer (trained here, or loaded with
//! `--weights DIR` holding one `n<N>-<norm>` folder per row), as mean final energy ± s.e. in
//! units of g over held-out noise; a table, `ising.json` and the wall time of each row.

use super::train_dt::{DtTrainArgs, train_with_progress};
use crate::args::{ModelArgs, ModelKind, parse_norm};
use anyhow::{Context, Result, bail};
use clap::Args;
use learning::DtNet;
use learning::evaluation::ising::{RowOptions, evaluate_row, norm_name};
use learning::refine::save_refined;
use physics::models::MeasurementNorm;
use physics::presets::ISING_TABLE2;
use policies::episode::Estimate;
use serde_json::json;
use std::time::Instant;

/// The options `qloop eval` adds for `--model ising`.
#[derive(Args, Clone, Debug, Default)]
pub struct IsingEvalArgs {
    /// System: the qubit scenarios (default) or ising (Table II).
    #[arg(long, value_enum)]
    pub model: Option<ModelKind>,
    /// Ising: chain lengths in 1..=12 [default: 4,6,8].
    #[arg(long, value_delimiter = ',', allow_negative_numbers = true, value_parser = crate::flags::whole::<usize>)]
    pub n: Vec<usize>,
    /// Ising: measurement normalisations, comma-separated: collective (the paper's), per-spin
    /// (1/sqrt N), mean (1/N) [default: collective,per-spin,mean].
    #[arg(long, value_delimiter = ',', value_parser = parse_norm)]
    pub norm: Vec<MeasurementNorm>,
    /// Ising: held-out episodes per policy and row (the same noise for every policy), >= 1
    /// [default: 256].
    #[arg(long = "eval-episodes", allow_negative_numbers = true, value_parser = crate::flags::whole::<u64>)]
    pub eval_episodes: Option<u64>,
    /// Ising: K of the best-of-K random strings (the first K pre-training strings, selected
    /// on their training labels: the mean energy over the label episodes, or the energy of
    /// one noise realisation with --label-episodes 0), >= 1 [default: 64].
    #[arg(long = "best-of", allow_negative_numbers = true, value_parser = crate::flags::whole::<usize>)]
    pub best_of: Option<usize>,
    /// Ising: seed of the training (weights, strings, training noise) [default: 0].
    #[arg(long = "train-seed", allow_negative_numbers = true, value_parser = crate::flags::whole::<u64>)]
    pub train_seed: Option<u64>,
    /// Ising: the decision transformer's training sizes.
    #[command(flatten)]
    pub dt: DtTrainArgs,
}

/// What `qloop eval --model ising` takes from `qloop eval`'s options.
#[derive(Clone, Copy, Debug)]
pub struct IsingEval<'a> {
    /// The Ising options.
    pub ising: &'a IsingEvalArgs,
    /// `--weights`: a refined decision transformer to evaluate instead of refining one.
    pub weights: Option<&'a str>,
    /// `--seed`: the evaluation noise.
    pub seed: u64,
    /// `--threads` (0: all cores).
    pub threads: usize,
    /// `--out`: where the table and the refined networks go.
    pub out: &'a std::path::Path,
    /// `--json`.
    pub json: bool,
}

/// Entry point of `qloop eval --model ising`.
pub fn run(args: IsingEval<'_>) -> Result<()> {
    let start = Instant::now();
    let ia = args.ising;
    let ns = if ia.n.is_empty() {
        ISING_TABLE2.ns.to_vec()
    } else {
        ia.n.clone()
    };
    let norms = if ia.norm.is_empty() {
        ISING_TABLE2.norms.to_vec()
    } else {
        ia.norm.clone()
    };
    let episodes = ia.eval_episodes.unwrap_or(256);
    let best_of = ia.best_of.unwrap_or(64);
    crate::flags::at_least("eval-episodes", episodes, 1)?;
    crate::flags::at_least("best-of", best_of as u64, 1)?;
    crate::limits::threads("threads", args.threads)?;
    for &n in &ns {
        ModelArgs::ising(n, None).spec(n)?;
    }
    let train_seed = ia.train_seed.unwrap_or(0);
    if args.seed == train_seed {
        bail!("the evaluation --seed must differ from --train-seed (held-out noise)");
    }
    let threads = args.threads.max(1);
    let show = !args.json && std::io::IsTerminal::is_terminal(&std::io::stderr());
    std::fs::create_dir_all(args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    let mut rows = Vec::new();
    for &norm in &norms {
        for &n in &ns {
            let model = ModelArgs::ising(n, Some(norm));
            let cfg = ia
                .dt
                .config(model.spec(n)?, train_seed, threads, 1e-3, 32)?;
            let name = format!("n{n}-{}", norm_name(norm));
            let (net, weights, train_seconds) = match args.weights {
                Some(dir) => {
                    let path = std::path::Path::new(dir).join(&name);
                    let net = DtNet::load(&path)
                        .with_context(|| format!("loading {}", path.display()))?;
                    (net, path.display().to_string(), 0.0)
                }
                None => {
                    let t0 = Instant::now();
                    let trained =
                        train_with_progress(&cfg, &format!("N={n} {}", norm_name(norm)), show)?;
                    let path = args.out.join("ising").join(&name);
                    save_refined(&path, &trained)?;
                    (
                        trained.net,
                        path.display().to_string(),
                        t0.elapsed().as_secs_f64(),
                    )
                }
            };
            let row = evaluate_row(
                &cfg,
                &net,
                weights,
                train_seconds,
                RowOptions {
                    seed: args.seed,
                    train_seed,
                    episodes: episodes as usize,
                    best_of,
                    threads,
                },
            )?;
            tracing::info!(n, norm = norm_name(norm), seconds = row.seconds, "row done");
            rows.push(row);
        }
    }
    let first_cfg = ia.dt.config(
        ModelArgs::ising(ns[0], None).spec(ns[0])?,
        train_seed,
        threads,
        1e-3,
        32,
    )?;
    let scenarios: Vec<_> = rows
        .iter()
        .map(|r| {
            let e = |m: &Estimate| json!({"mean": m.mean, "sem": m.sem});
            json!({
                "name": format!("ising-n{}-{}", r.n, norm_name(r.norm)),
                "model": "ising", "eta": 1.0, "traj": episodes,
                "steps": first_cfg.task.steps,
                "dt": first_cfg.task.params.duration / first_cfg.task.steps as f64,
                "ground_energy": r.ground,
                "policies": [
                    {"policy": "sweep", "final_energy": e(&r.sweep)},
                    {"policy": format!("best-of-{best_of}-random"), "final_energy": e(&r.best_random)},
                    {"policy": "decision-transformer", "final_energy": e(&r.decision_transformer),
                     "minus_sweep": e(&r.dt_minus_sweep),
                     "minus_best_random": e(&r.dt_minus_best_random)},
                ],
            })
        })
        .collect();
    let report = json!({
        "units": "energies in units of g",
        "seed": args.seed,
        "train_seed": train_seed,
        "episodes": episodes,
        "best_of": best_of,
        "training": first_cfg,
        "rows": rows,
        "scenarios": scenarios,
        "seconds": start.elapsed().as_secs_f64(),
    });
    let path = args.out.join("ising.json");
    std::fs::write(&path, serde_json::to_string_pretty(&report)?)
        .with_context(|| format!("writing {}", path.display()))?;
    if args.json {
        println!("{}", serde_json::to_string(&report)?);
        return Ok(());
    }
    println!(
        "Table II: final energy <H(lambda_T)>/g, mean ± s.e. over {episodes} held-out episodes (seed {})",
        args.seed
    );
    println!(
        "{:<11} {:>2} {:>9} {:>18} {:>18} {:>18} {:>18} {:>18} {:>8} {:>8} {:>8}",
        "norm",
        "N",
        "ground",
        "linear sweep",
        format!("best of {best_of}"),
        "decision tr.",
        "DT - sweep",
        format!("DT - best of {best_of}"),
        "DT gap",
        "train s",
        "total s"
    );
    for r in &rows {
        let f = |m: &Estimate| format!("{:.4} ± {:.4}", m.mean, m.sem);
        println!(
            "{:<11} {:>2} {:>9.4} {:>18} {:>18} {:>18} {:>18} {:>18} {:>7.1}% {:>8.1} {:>8.1}",
            norm_name(r.norm),
            r.n,
            r.ground,
            f(&r.sweep),
            f(&r.best_random),
            f(&r.decision_transformer),
            f(&r.dt_minus_sweep),
            f(&r.dt_minus_best_random),
            100.0 * r.dt_gap_to_ground,
            r.train_seconds,
            r.seconds
        );
    }
    println!(
        "report: {}   ({:.1} s)",
        path.display(),
        start.elapsed().as_secs_f64()
    );
    Ok(())
}
