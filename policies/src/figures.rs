//! Performance figures of the analytic policies, shared by `qloop bench` and `cargo bench`.

use crate::episode::run_episode;
use crate::{
    GreedyConfig, Observation, PaqsConfig, Policy, PolicyConfig, PolicyError, Result, build,
};
use physics::figures::{Figure, figure};
use physics::{Controls, EpisodeSpec};
use std::time::{Duration, Instant};

/// ns per `act` call of the policy `make()` builds on a recorded paper-qubit episode: the
/// episode is run once under the policy, then its `(dr, applied)` sequence is fed to `act` pass
/// after pass (a `reset` before each, not timed), `calls` calls per repeat, best of three.
pub fn policy_ns_per_step(
    name: &str,
    make: &dyn Fn() -> Box<dyn Policy>,
    calls: usize,
) -> Result<f64> {
    let spec = EpisodeSpec {
        steps: 100,
        seed: 7,
        ..physics::presets::FIG2.spec()
    };
    policy_ns_per_step_on(&spec, name, make, calls)
}

/// [`policy_ns_per_step`] on the episode `spec` (any model; every control of each answer).
pub fn policy_ns_per_step_on(
    spec: &EpisodeSpec,
    name: &str,
    make: &dyn Fn() -> Box<dyn Policy>,
    calls: usize,
) -> Result<f64> {
    let steps = spec.steps;
    let width = spec.controls();
    let mut policy = make();
    let run = run_episode(spec, policy.as_mut())?;
    let applied: Vec<Controls> = (0..steps)
        .map(|k| {
            run.applied_controls(spec, k)
                .unwrap_or(spec.initial_controls())
        })
        .collect();
    let pass = |policy: &mut dyn Policy, check: bool| -> Result<()> {
        policy.reset(spec)?;
        for (k, dr) in run.dr.iter().enumerate() {
            let lambda = policy.act_controls(&Observation {
                step: k as u64,
                dr,
                applied: applied[k],
            })?;
            let recorded = &run.controls[k * width..(k + 1) * width];
            let same = lambda
                .iter()
                .zip(recorded)
                .all(|(a, b)| a.to_bits() == b.to_bits());
            if check && !same {
                return Err(PolicyError::Unsupported {
                    policy: name.to_string(),
                    reason: format!(
                        "replayed control [{lambda}] at step {k} differs from the episode's {recorded:?}"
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
            policy.reset(spec)?;
            let start = Instant::now();
            for (k, dr) in run.dr.iter().enumerate() {
                let lambda = policy.act_controls(&Observation {
                    step: k as u64,
                    dr,
                    applied: applied[k],
                })?;
                std::hint::black_box(lambda);
            }
            total += start.elapsed();
        }
        best = best.min(total.as_nanos() as f64 / (passes * steps) as f64);
    }
    Ok(best)
}

/// The shipped heterodyne file (`systems/qubit-heterodyne.toml`): two channels, two drives.
const HETERODYNE: &str = include_str!("../../systems/qubit-heterodyne.toml");

/// `greedy_two_drives_ns_per_step`: one act of greedy over both drives of the heterodyne file
/// (the closed form on the box), and with `lookahead`.
pub fn several_control_figures(scale: f64) -> Result<Vec<Figure>> {
    let calls = ((5e4 * scale) as usize).max(100);
    let file = physics::model_file::ModelFile::parse(HETERODYNE, &[])?;
    let spec = EpisodeSpec {
        seed: 7,
        ..file.episode()?
    };
    let mut out = Vec::new();
    for (name, lookahead) in [
        ("greedy_two_drives", false),
        ("greedy_two_drives_lookahead", true),
    ] {
        let cfg = PolicyConfig::Greedy(GreedyConfig {
            lookahead,
            ..GreedyConfig::default()
        });
        let ns = policy_ns_per_step_on(&spec, name, &|| build(&cfg), calls)?;
        out.push(figure(
            &format!("{name}_ns_per_step"),
            ns,
            "ns",
            &format!(
                "one greedy{} act over the drives about x and y (filter update, a 9 x 9 grid and 3 sweeps of golden-section refinement) on a recorded episode of systems/qubit-heterodyne.toml",
                if lookahead { "=lookahead" } else { "" }
            ),
        ));
    }
    Ok(out)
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
