//! One row of the source paper's Table II (ground-state preparation on the Ising chain,
//! [`physics::presets::ISING_TABLE2`]): the exact ground energy of `H(lambda_T)`, the linear
//! sweep, the best of K random control strings and the decision transformer, as mean final
//! energy ± s.e. in units of g over held-out noise, the decision transformer also paired
//! against the sweep on the same noise.

use crate::decision::Decode;
use crate::refine::{
    Actor, RefineConfig, Rollout, label_open_loop, label_seed, random_strings, rollouts,
};
use crate::{DtNet, LearningError, Result};
use physics::models::MeasurementNorm;
use policies::episode::Estimate;
use serde::Serialize;
use std::time::Instant;

/// Mean and s.e. of `energies / g`.
fn in_units_of_g(energies: impl IntoIterator<Item = f64>, g: f64) -> Estimate {
    Estimate::of(energies.into_iter().map(|e| e / g))
}

/// One row of the table.
#[derive(Debug, Serialize)]
pub struct Row {
    /// Chain length.
    pub n: usize,
    /// Measurement normalisation.
    pub norm: MeasurementNorm,
    /// Exact ground energy of H(lambda_T) / g.
    pub ground: f64,
    /// The linear sweep from lambda_0 to lambda_T.
    pub sweep: Estimate,
    /// The best of K random strings, selected on their training labels.
    pub best_random: Estimate,
    /// The decision transformer, greedy decoding, conditioned on its target return.
    pub decision_transformer: Estimate,
    /// E_DT - E_sweep episode by episode (the same noise streams): mean ± s.e.
    pub dt_minus_sweep: Estimate,
    /// E_DT - E_best-of-K episode by episode (the same noise streams): mean ± s.e.
    pub dt_minus_best_random: Estimate,
    /// (E_DT - E_0) / |E_0|.
    pub dt_gap_to_ground: f64,
    /// The return the decision transformer was conditioned on (-E/g).
    pub target_return: f64,
    /// Where the network's weights are.
    pub weights: String,
    /// Wall time of its training (0: loaded).
    pub train_seconds: f64,
    /// Wall time of the evaluation.
    pub eval_seconds: f64,
    /// Wall time of the row.
    pub seconds: f64,
}

/// How a row is evaluated.
#[derive(Clone, Copy, Debug)]
pub struct RowOptions {
    /// Seed of the held-out evaluation noise.
    pub seed: u64,
    /// Seed of the training (its random strings and label noise).
    pub train_seed: u64,
    /// Held-out episodes per policy.
    pub episodes: usize,
    /// K of the best-of-K random strings.
    pub best_of: usize,
    /// Threads of the rollouts.
    pub threads: usize,
}

/// The name of a normalisation on the command line and in the table.
pub fn norm_name(n: MeasurementNorm) -> &'static str {
    match n {
        MeasurementNorm::Collective => "collective",
        MeasurementNorm::PerSpin => "per-spin",
        MeasurementNorm::Mean => "mean",
    }
}

/// Evaluates the row of `cfg`'s chain with the decision transformer `net` (trained on `cfg`,
/// its weights at `weights`, in `train_seconds`).
pub fn evaluate_row(
    cfg: &RefineConfig,
    net: &DtNet,
    weights: String,
    train_seconds: f64,
    opts: RowOptions,
) -> Result<Row> {
    let start = Instant::now();
    let eps = cfg.task.episodes()?;
    let g = eps.g;
    let dcfg = net.config().clone();
    let (count, threads) = (opts.episodes, opts.threads);
    let sweep = vec![vec![dcfg.sweep_bin(); dcfg.decisions()]; count];
    let sweep = rollouts(
        &eps,
        &dcfg,
        Actor::Fixed(&sweep),
        opts.seed,
        0,
        count,
        threads,
    )?;
    let strings = random_strings(&dcfg, opts.train_seed, opts.best_of);
    let mut labelled = rollouts(
        &eps,
        &dcfg,
        Actor::Fixed(&strings),
        opts.train_seed,
        0,
        opts.best_of,
        threads,
    )?;
    if cfg.label_episodes > 0 {
        label_open_loop(
            &eps,
            &dcfg,
            &mut labelled,
            label_seed(opts.train_seed),
            cfg.label_episodes,
            threads,
        )?;
    }
    let best = labelled
        .iter()
        .min_by(|a, b| a.energy.total_cmp(&b.energy))
        .map(|r| r.actions.clone())
        .ok_or_else(|| LearningError::Config("best-of needs at least one string".into()))?;
    let best = vec![best; count];
    let random = rollouts(
        &eps,
        &dcfg,
        Actor::Fixed(&best),
        opts.seed,
        0,
        count,
        threads,
    )?;
    let dt = rollouts(
        &eps,
        &dcfg,
        Actor::Net {
            net,
            target_return: dcfg.target_return,
            decode: Decode::Greedy,
            seed: 0,
        },
        opts.seed,
        0,
        count,
        threads,
    )?;
    let energies = |v: &[Rollout]| v.iter().map(|r| r.energy).collect::<Vec<_>>();
    let dt_stats = in_units_of_g(energies(&dt), g);
    let paired = |other: &[Rollout]| {
        in_units_of_g(dt.iter().zip(other).map(|(d, o)| d.energy - o.energy), g)
    };
    let ground = eps.ground_energy / g;
    let (n, norm) = (cfg.task.params.n, cfg.task.params.norm);
    Ok(Row {
        n,
        norm,
        ground,
        sweep: in_units_of_g(energies(&sweep), g),
        best_random: in_units_of_g(energies(&random), g),
        decision_transformer: dt_stats,
        dt_minus_sweep: paired(&sweep),
        dt_minus_best_random: paired(&random),
        dt_gap_to_ground: (dt_stats.mean - ground) / ground.abs(),
        target_return: dcfg.target_return,
        weights,
        train_seconds,
        eval_seconds: start.elapsed().as_secs_f64(),
        seconds: start.elapsed().as_secs_f64() + train_seconds,
    })
}
