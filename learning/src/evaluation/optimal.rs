//! How fine the dynamic program of the optimal policy must be ([`policies::optimal`]): the
//! predicted value of its table, the Monte Carlo value of its policy and its paired gain over
//! greedy on the same noise, for one resolution and for each refinement of one parameter at a
//! time (`qloop optimal`). The defaults are fine enough when no refinement moves the Monte
//! Carlo value beyond its error.

use super::scenarios::Scenario;
use crate::Result;
use policies::episode::{Estimate, run_ensemble};
use policies::optimal::bellman::Objective;
use policies::optimal::predicted_value;
use policies::{Greedy, GreedyConfig, Optimal, OptimalConfig, Policy};
use serde::Serialize;
use std::time::Instant;

/// One resolution's results.
#[derive(Debug, Serialize)]
pub struct Row {
    /// The resolution (and objective).
    pub config: OptimalConfig,
    /// The table's value of episode 0's initial state (the time-averaged fidelity over
    /// `t_1..t_N`, or the final fidelity).
    pub predicted: f64,
    /// The policy's Monte Carlo value of the same objective.
    pub monte_carlo: Estimate,
    /// The policy minus greedy, episode by episode over the same noise.
    pub minus_greedy: Estimate,
    /// Wall time of solving the table.
    pub solve_seconds: f64,
    /// Wall time of the two ensembles.
    pub monte_carlo_seconds: f64,
}

/// The base resolution and its one-at-a-time refinements: `grids[0]`, `controls[0]`, ... form
/// the base; each further entry of one list gives a row that changes only that parameter.
#[derive(Clone, Debug)]
pub struct Resolutions {
    /// Grid points per axis.
    pub grids: Vec<usize>,
    /// Controls of the recursion.
    pub controls: Vec<usize>,
    /// Gauss-Hermite nodes.
    pub nodes: Vec<usize>,
    /// Controls searched at each step.
    pub online: Vec<usize>,
}

impl Resolutions {
    /// The configs of the rows, for `objective`.
    pub fn configs(&self, objective: Objective) -> Vec<OptimalConfig> {
        let d = OptimalConfig::default();
        let first = |v: &[usize], default: usize| v.first().copied().unwrap_or(default);
        let base = OptimalConfig {
            objective,
            grid: first(&self.grids, d.grid),
            controls: first(&self.controls, d.controls),
            nodes: first(&self.nodes, d.nodes),
            online_controls: first(&self.online, d.online_controls),
        };
        let mut out = vec![base.clone()];
        let rest = |v: &[usize]| v.iter().skip(1).copied().collect::<Vec<_>>();
        out.extend(rest(&self.grids).into_iter().map(|grid| OptimalConfig {
            grid,
            ..base.clone()
        }));
        out.extend(
            rest(&self.controls)
                .into_iter()
                .map(|controls| OptimalConfig {
                    controls,
                    ..base.clone()
                }),
        );
        out.extend(rest(&self.nodes).into_iter().map(|nodes| OptimalConfig {
            nodes,
            ..base.clone()
        }));
        out.extend(
            rest(&self.online)
                .into_iter()
                .map(|online_controls| OptimalConfig {
                    online_controls,
                    ..base.clone()
                }),
        );
        out
    }
}

/// Each of `configs` on scenario `sc`: `trajectories` episodes of noise seed `seed`, on
/// `threads` threads (0: all cores). `done` is called after each row.
pub fn convergence(
    sc: &Scenario,
    configs: &[OptimalConfig],
    trajectories: u64,
    seed: u64,
    threads: usize,
    done: &dyn Fn(&Row),
) -> Result<Vec<Row>> {
    let first = sc.spec(seed, 0)?;
    first.validate()?;
    let spec_for = |k: u64| sc.spec(seed, k).expect("validated by the first spec");
    let greedy = run_ensemble(
        spec_for,
        trajectories,
        || Box::new(Greedy::new(GreedyConfig::default())) as Box<dyn Policy>,
        threads,
    )?;
    let mut rows = Vec::new();
    for config in configs {
        let t0 = Instant::now();
        let predicted = predicted_value(&first, config)?;
        let solve_seconds = t0.elapsed().as_secs_f64();
        let t1 = Instant::now();
        let make = || Box::new(Optimal::new(config.clone())) as Box<dyn Policy>;
        let ours = run_ensemble(spec_for, trajectories, make, threads)?;
        let value = |r: &policies::episode::Returns| match config.objective {
            Objective::Average => r.average,
            Objective::Final => r.last,
        };
        let minus = ours
            .paired(&greedy, value)
            .expect("two ensembles of the same size");
        let row = Row {
            config: config.clone(),
            predicted,
            monte_carlo: Estimate::of(ours.returns.iter().map(value)),
            minus_greedy: minus,
            solve_seconds,
            monte_carlo_seconds: t1.elapsed().as_secs_f64(),
        };
        done(&row);
        rows.push(row);
    }
    Ok(rows)
}
