//! Performance figures of the analytic policies, shared by `qloop bench` and `cargo bench`.

use crate::episode::run_episode;
use crate::{
    GreedyConfig, Observation, PaqsConfig, Policy, PolicyConfig, PolicyError, Result, build,
};
use physics::EpisodeSpec;
use physics::figures::{Figure, figure};
use std::time::{Duration, Instant};

/// ns per `act` call of the policy `make()` builds on a recorded paper-qubit episode: the
/// episode is run once under the policy, then its `(dr, applied)` sequence is fed to `act` pass
/// after pass (a `reset` before each, not timed), `calls` calls per repeat, best of three.
pub fn policy_ns_per_step(
    name: &str,
    make: &dyn Fn() -> Box<dyn Policy>,
    calls: usize,
) -> Result<f64> {
    let steps = 100;
    let spec = EpisodeSpec {
        steps,
        seed: 7,
        ..physics::presets::FIG2.spec()
    };
    let mut policy = make();
    let run = run_episode(&spec, policy.as_mut())?;
    let applied: Vec<f64> = (0..steps)
        .map(|k| run.applied(&spec, k).unwrap_or(spec.initial_control))
        .collect();
    let pass = |policy: &mut dyn Policy, check: bool| -> Result<()> {
        policy.reset(&spec)?;
        for (k, dr) in run.dr.iter().enumerate() {
            let lambda = policy.act(&Observation {
                step: k as u64,
                dr,
                applied: applied[k].into(),
            })?;
            if check && lambda.to_bits() != run.controls[k].to_bits() {
                return Err(PolicyError::Unsupported {
                    policy: name.to_string(),
                    reason: format!(
                        "replayed control {lambda} at step {k} differs from the episode's {}",
                        run.controls[k]
                    ),
                });
            }
            std::hint::black_box(lambda);
        }
        Ok(())
    };
    // The replay reproduces the episode's controls (so the timed passes do the same work).
    pass(policy.as_mut(), true)?;
    let passes = calls.div_ceil(steps).max(1);
    let mut best = f64::INFINITY;
    for _ in 0..3 {
        let mut total = Duration::ZERO;
        for _ in 0..passes {
            policy.reset(&spec)?;
            let start = Instant::now();
            for (k, dr) in run.dr.iter().enumerate() {
                let lambda = policy.act(&Observation {
                    step: k as u64,
                    dr,
                    applied: applied[k].into(),
                })?;
                std::hint::black_box(lambda);
            }
            total += start.elapsed();
        }
        best = best.min(total.as_nanos() as f64 / (passes * steps) as f64);
    }
    Ok(best)
}

/// `greedy_ns_per_step`, `paqs_ns_per_step` and `optimal_ns_per_step`: one act on a recorded
/// paper-qubit episode, and `optimal_solve_s`, the solve of its table;
/// returns the figures and PaQS's ns per act (the transformer's figures compare with it).
pub fn analytic_figures(scale: f64) -> Result<(Vec<Figure>, f64)> {
    let calls = ((5e5 * scale) as usize).max(100);
    let mut out = Vec::new();
    let mut paqs_ns = f64::NAN;
    for (name, cfg) in [
        ("greedy", PolicyConfig::Greedy(GreedyConfig::default())),
        ("paqs", PolicyConfig::Paqs(PaqsConfig::default())),
    ] {
        let ns = policy_ns_per_step(name, &|| build(&cfg), calls)?;
        if name == "paqs" {
            paqs_ns = ns;
        }
        out.push(figure(
            &format!("{name}_ns_per_step"),
            ns,
            "ns",
            &format!(
                "one {name} act (rule + filter update) on a recorded paper-qubit episode (dt 0.03, target +y, bounds [-4, 4]); goal <= 300 ns"
            ),
        ));
    }
    // The dynamic-programming optimum: one act (filter update and the lookahead over 65
    // controls x 5 quadrature nodes), then the solve of Fig. 2's table from scratch.
    let optimal = crate::OptimalConfig::default();
    let ns = policy_ns_per_step(
        "optimal",
        &|| build(&PolicyConfig::Optimal(optimal.clone())),
        (calls / 100).max(100),
    )?;
    out.push(figure(
        "optimal_ns_per_step",
        ns,
        "ns",
        "one optimal act (filter update + lookahead over 65 controls x 5 Gauss-Hermite nodes on the solved table) on a recorded paper-qubit episode",
    ));
    let problem = crate::optimal::problem_of(&physics::presets::FIG2.spec(), &optimal, "optimal")?;
    let grid = if scale >= 1.0 { optimal.grid } else { 15 };
    let start = Instant::now();
    std::hint::black_box(problem.solve(grid));
    out.push(figure(
        "optimal_solve_s",
        start.elapsed().as_secs_f64(),
        "s",
        &format!(
            "solving the optimal policy's table for Fig. 2 from scratch ({grid}^3 grid, 17 controls, 5 nodes, 99 backward steps, all cores; done once per setup, then read from the store)"
        ),
    ));
    Ok((out, paqs_ns))
}
