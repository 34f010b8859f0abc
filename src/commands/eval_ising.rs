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
use learning::decision::Decode;
use learning::refine::{
    Actor, label_open_loop, label_seed, mean_sem, random_strings, rollouts, save_refined,
};
use physics::models::MeasurementNorm;
use serde::Serialize;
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
    /// Ising: held-out episodes per policy and row, >= 1 [default: 64].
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

/// Mean and standard error, in units of g.
#[derive(Clone, Copy, Debug, Serialize)]
struct MeanSem {
    mean: f64,
    sem: f64,
}

/// One row of the table.
#[derive(Debug, Serialize)]
struct Row {
    n: usize,
    norm: MeasurementNorm,
    /// Exact ground energy of H(lambda_T) / g.
    ground: f64,
    sweep: MeanSem,
    best_random: MeanSem,
    decision_transformer: MeanSem,
    /// E_DT - E_sweep episode by episode (the same noise streams): mean ± s.e.
    dt_minus_sweep: MeanSem,
    /// (E_DT - E_0) / |E_0|.
    dt_gap_to_ground: f64,
    /// The return the decision transformer was conditioned on (-E/g).
    target_return: f64,
    weights: String,
    train_seconds: f64,
    eval_seconds: f64,
    seconds: f64,
}

fn norm_name(n: MeasurementNorm) -> &'static str {
    match n {
        MeasurementNorm::Collective => "collective",
        MeasurementNorm::PerSpin => "per-spin",
        MeasurementNorm::Mean => "mean",
    }
}

fn stats(energies: &[f64], g: f64) -> MeanSem {
    let (mean, sem) = mean_sem(energies.iter().map(|e| e / g));
    MeanSem { mean, sem }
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
        vec![4, 6, 8]
    } else {
        ia.n.clone()
    };
    let norms = if ia.norm.is_empty() {
        vec![
            MeasurementNorm::Collective,
            MeasurementNorm::PerSpin,
            MeasurementNorm::Mean,
        ]
    } else {
        ia.norm.clone()
    };
    let episodes = ia.eval_episodes.unwrap_or(64);
    let best_of = ia.best_of.unwrap_or(64);
    crate::flags::at_least("eval-episodes", episodes, 1)?;
    crate::flags::at_least("best-of", best_of as u64, 1)?;
    crate::limits::threads("threads", args.threads)?;
    for &n in &ns {
        ModelArgs {
            model: Some(ModelKind::Ising),
            n: vec![n],
            ..ModelArgs::default()
        }
        .spec(n)?;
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
            let row_start = Instant::now();
            let model = ModelArgs {
                model: Some(ModelKind::Ising),
                n: vec![n],
                norm: Some(norm),
                ..ModelArgs::default()
            };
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
            let t_eval = Instant::now();
            let eps = cfg.task.episodes()?;
            let g = eps.g;
            let dcfg = net.config().clone();
            let count = episodes as usize;
            let sweep = vec![vec![dcfg.sweep_bin(); dcfg.decisions()]; count];
            let sweep = rollouts(
                &eps,
                &dcfg,
                Actor::Fixed(&sweep),
                args.seed,
                0,
                count,
                threads,
            )?;
            let strings = random_strings(&dcfg, train_seed, best_of);
            let mut labelled = rollouts(
                &eps,
                &dcfg,
                Actor::Fixed(&strings),
                train_seed,
                0,
                best_of,
                threads,
            )?;
            if cfg.label_episodes > 0 {
                label_open_loop(
                    &eps,
                    &dcfg,
                    &mut labelled,
                    label_seed(train_seed),
                    cfg.label_episodes,
                    threads,
                )?;
            }
            let best = labelled
                .iter()
                .min_by(|a, b| a.energy.total_cmp(&b.energy))
                .map(|r| r.actions.clone())
                .context("no random strings")?;
            let best = vec![best; count];
            let random = rollouts(
                &eps,
                &dcfg,
                Actor::Fixed(&best),
                args.seed,
                0,
                count,
                threads,
            )?;
            let dt = rollouts(
                &eps,
                &dcfg,
                Actor::Net {
                    net: &net,
                    target_return: dcfg.target_return,
                    decode: Decode::Greedy,
                    seed: 0,
                },
                args.seed,
                0,
                count,
                threads,
            )?;
            let energies =
                |v: &[learning::refine::Rollout]| v.iter().map(|r| r.energy).collect::<Vec<_>>();
            let dt_stats = stats(&energies(&dt), g);
            let paired: Vec<f64> = dt
                .iter()
                .zip(&sweep)
                .map(|(d, s)| d.energy - s.energy)
                .collect();
            let ground = eps.ground_energy / g;
            let row = Row {
                n,
                norm,
                ground,
                sweep: stats(&energies(&sweep), g),
                best_random: stats(&energies(&random), g),
                decision_transformer: dt_stats,
                dt_minus_sweep: stats(&paired, g),
                dt_gap_to_ground: (dt_stats.mean - ground) / ground.abs(),
                target_return: dcfg.target_return,
                weights,
                train_seconds,
                eval_seconds: t_eval.elapsed().as_secs_f64(),
                seconds: row_start.elapsed().as_secs_f64(),
            };
            tracing::info!(n, norm = norm_name(norm), seconds = row.seconds, "row done");
            rows.push(row);
        }
    }
    let first_cfg = ia.dt.config(
        ModelArgs {
            model: Some(ModelKind::Ising),
            n: vec![ns[0]],
            ..ModelArgs::default()
        }
        .spec(ns[0])?,
        train_seed,
        threads,
        1e-3,
        32,
    )?;
    let scenarios: Vec<_> = rows
        .iter()
        .map(|r| {
            let e = |m: &MeanSem| json!({"mean": m.mean, "sem": m.sem});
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
                     "minus_sweep": e(&r.dt_minus_sweep)},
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
        "{:<11} {:>2} {:>9} {:>18} {:>18} {:>18} {:>18} {:>8} {:>8} {:>8}",
        "norm",
        "N",
        "ground",
        "linear sweep",
        format!("best of {best_of}"),
        "decision tr.",
        "DT - sweep",
        "DT gap",
        "train s",
        "total s"
    );
    for r in &rows {
        let f = |m: &MeanSem| format!("{:.4} ± {:.4}", m.mean, m.sem);
        println!(
            "{:<11} {:>2} {:>9.4} {:>18} {:>18} {:>18} {:>18} {:>7.1}% {:>8.1} {:>8.1}",
            norm_name(r.norm),
            r.n,
            r.ground,
            f(&r.sweep),
            f(&r.best_random),
            f(&r.decision_transformer),
            f(&r.dt_minus_sweep),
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
