//! `qloop optimal`: how fine the dynamic program of the optimal policy must be. For one
//! scenario and objective, the table's predicted value, the policy's Monte Carlo value and its
//! paired gain over greedy on the same noise, at the base resolution and at each refinement of
//! one parameter (grid, controls, quadrature nodes, controls searched per step). The policy's
//! defaults are where no refinement moves the Monte Carlo value beyond its error. The work is
//! [`learning::evaluation::optimal`]; this module checks the options and prints.

use crate::flags;
use anyhow::{Context, Result};
use clap::Args;
use learning::evaluation::optimal::{Resolutions, Row, convergence};
use learning::evaluation::scenarios::scenarios;
use policies::optimal::bellman::Objective;
use serde_json::json;
use std::time::Instant;

/// Options of `qloop optimal`.
#[derive(Args, Clone, Debug)]
pub struct OptimalArgs {
    /// Scenario: fig2, fig2-eps0.5, fig4a, fig4b or random-init (the bare qubit).
    #[arg(long, default_value = "fig2")]
    pub scenario: String,
    /// Objective: average (time-averaged fidelity) or final (fidelity at the final time).
    #[arg(long, default_value = "average", value_parser = str::parse::<Objective>)]
    pub objective: Objective,
    /// Grid points per axis, comma-separated: the first is the base, each other one a row
    /// that changes only the grid.
    #[arg(long, value_delimiter = ',', default_value = "31,21,41", allow_negative_numbers = true, value_parser = flags::whole::<usize>)]
    pub grid: Vec<usize>,
    /// Controls of the recursion, comma-separated (the first is the base).
    #[arg(long, value_delimiter = ',', default_value = "17,33", allow_negative_numbers = true, value_parser = flags::whole::<usize>)]
    pub controls: Vec<usize>,
    /// Gauss-Hermite nodes of the record's noise, comma-separated (the first is the base).
    #[arg(long, value_delimiter = ',', default_value = "5,7", allow_negative_numbers = true, value_parser = flags::whole::<usize>)]
    pub nodes: Vec<usize>,
    /// Controls searched at each step, comma-separated (the first is the base).
    #[arg(long = "online-controls", value_delimiter = ',', default_value = "65,129", allow_negative_numbers = true, value_parser = flags::whole::<usize>)]
    pub online_controls: Vec<usize>,
    /// Trajectories of each Monte Carlo estimate, >= 2.
    #[arg(long, default_value_t = 1000, allow_negative_numbers = true, value_parser = flags::whole::<u64>)]
    pub trajectories: u64,
    /// Noise seed (the same noise for every row and for greedy).
    #[arg(long, default_value_t = 1_000_003, allow_negative_numbers = true, value_parser = flags::whole::<u64>)]
    pub seed: u64,
    /// Threads (0: all cores; at most 4 x the cores).
    #[arg(long, default_value_t = 0, allow_negative_numbers = true, value_parser = flags::whole::<usize>)]
    pub threads: usize,
    /// Print one JSON object instead of the table.
    #[arg(long)]
    pub json: bool,
}

/// One row of the table.
fn print_row(r: &Row) {
    let c = &r.config;
    println!(
        "{:>5} {:>9} {:>6} {:>7}   {:>9.4}   {:.4} ± {:.4}   {:+.4} ± {:.4}   {:>7.1} {:>7.1}",
        c.grid,
        c.controls,
        c.nodes,
        c.online_controls,
        r.predicted,
        r.monte_carlo.mean,
        r.monte_carlo.sem,
        r.minus_greedy.mean,
        r.minus_greedy.sem,
        r.solve_seconds,
        r.monte_carlo_seconds
    );
}

/// Entry point of `qloop optimal`.
pub fn run(args: OptimalArgs) -> Result<()> {
    let start = Instant::now();
    flags::at_least("trajectories", args.trajectories, 2)?;
    let threads = crate::limits::threads("threads", args.threads)?;
    let all = scenarios();
    let qubit: Vec<&str> = all.iter().filter(|s| !s.cavity).map(|s| s.name).collect();
    let sc = all
        .iter()
        .find(|s| s.name == args.scenario && !s.cavity)
        .with_context(|| {
            format!(
                "unknown scenario {:?} (expected one of {})",
                args.scenario,
                qubit.join(", ")
            )
        })?;
    let configs = Resolutions {
        grids: args.grid.clone(),
        controls: args.controls.clone(),
        nodes: args.nodes.clone(),
        online: args.online_controls.clone(),
    }
    .configs(args.objective);
    for c in &configs {
        c.validate("optimal")
            .map_err(|e| anyhow::anyhow!("invalid resolution: {e}"))?;
    }
    let objective = match args.objective {
        Objective::Average => "time-averaged fidelity over t_1..t_N",
        Objective::Final => "final fidelity",
    };
    if !args.json {
        println!(
            "{}: {objective}, {} trajectories of seed {} per row (greedy on the same noise)",
            sc.name, args.trajectories, args.seed
        );
        println!(
            "{:>5} {:>9} {:>6} {:>7}   {:>9}   {:>15}   {:>16}   {:>7} {:>7}",
            "grid",
            "controls",
            "nodes",
            "online",
            "predicted",
            "Monte Carlo",
            "minus greedy",
            "solve s",
            "MC s"
        );
    }
    let show = !args.json;
    let rows = convergence(sc, &configs, args.trajectories, args.seed, threads, &|r| {
        if show {
            print_row(r);
        }
    })?;
    if args.json {
        println!(
            "{}",
            serde_json::to_string(&json!({
                "scenario": sc.name,
                "objective": args.objective,
                "trajectories": args.trajectories,
                "seed": args.seed,
                "rows": rows,
                "seconds": start.elapsed().as_secs_f64(),
            }))?
        );
    } else {
        println!(
            "predicted: the table's value at episode 0's initial state; the Monte Carlo value \
             converges to it from below as the grid is refined (the value is convex in the \
             Bloch vector, so interpolating it overestimates)   ({:.1} s)",
            start.elapsed().as_secs_f64()
        );
    }
    Ok(())
}
