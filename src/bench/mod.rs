//! The `qloop bench` figures, shared with `cargo bench`: each crate measures its own (the
//! steppers in `physics::figures`, the analytic policies in `policies::figures`, the learned
//! policies and datasets in `learning::figures`, the MCAP writer in `recordings::figures`);
//! here are the groups, the ensemble throughput through the `qloop ensemble` path, and the
//! figures of the whole loop over Zenoh, which need both nodes (this is the only crate that
//! links them).
//!
//! Each figure times a seeded workload on one core (or on all cores for the throughput
//! figures) and keeps the best of three repeats, which is the least disturbed by other load.
//! Latency figures over Zenoh are percentiles of one long series (two sessions of this process
//! over TCP loopback, after a warm-up), the least of three such rounds.

use crate::args::{ModelArgs, ModelKind, TrajectoryArgs};
use crate::commands::ensemble::{EnsembleArgs, compute as ensemble};
use anyhow::{Result, bail};
pub use physics::figures::Figure;
use physics::figures::{best_ns_per_call, figure};
use physics::{EpisodeSpec, LANES};
use recordings::figures::measurement_bytes;

mod network;
mod training;

/// The physics figures: every stepper ([`physics::figures::stepper_figures`]) and the
/// ensemble throughput through the full `qloop ensemble` path.
pub fn physics_figures(scale: f64) -> Result<Vec<Figure>> {
    let sized = |n: f64| ((n * scale) as usize).max(10);
    let mut out = physics::figures::stepper_figures(scale)?;
    // Ensemble throughput through the full `qloop ensemble` path (probe included), 1 thread vs all.
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    // The workload: 10^7 trajectory steps (10 000 trajectories of 1000 steps).
    let traj = sized(10_000.0);
    let steps = 1000;
    let args = |threads, one_by_one| EnsembleArgs {
        trajectory: TrajectoryArgs {
            model: ModelArgs {
                model: Some(ModelKind::Qubit),
                ..Default::default()
            },
            steps: Some(steps),
            ..Default::default()
        },
        traj: Some(traj),
        threads: Some(threads),
        one_by_one,
        ..Default::default()
    };
    let mut rates = Vec::new();
    for (threads, one_by_one) in [(1, false), (cores, false), (1, true), (cores, true)] {
        let a = args(threads, one_by_one);
        let ns = best_ns_per_call(traj * steps, || {
            std::hint::black_box(ensemble(&a, false).ok());
        });
        rates.push(1e9 / ns);
    }
    out.push(figure(
        "ensemble_qubit_steps_per_s_1_thread",
        rates[0],
        "steps/s",
        &format!(
            "qloop ensemble, qubit Rouchon, {traj} x {steps} steps with per-step observables, 1 thread, batched ({LANES} trajectories side by side): {:.1} ns per trajectory step; goal <= 12 ns",
            1e9 / rates[0]
        ),
    ));
    out.push(figure(
        "ensemble_qubit_steps_per_s_all_threads",
        rates[1],
        "steps/s",
        &format!(
            "same on {cores} threads; speed-up {:.2}x; goal >= 120 M steps/s",
            rates[1] / rates[0]
        ),
    ));
    out.push(figure(
        "ensemble_qubit_one_by_one_steps_per_s_1_thread",
        rates[2],
        "steps/s",
        &format!(
            "the same ensemble, each trajectory stepped alone (--one-by-one), 1 thread: {:.1} ns per trajectory step; batched / alone {:.2}x, same run",
            1e9 / rates[2],
            rates[0] / rates[2]
        ),
    ));
    out.push(figure(
        "ensemble_qubit_one_by_one_steps_per_s_all_threads",
        rates[3],
        "steps/s",
        &format!(
            "same on {cores} threads; batched / alone {:.2}x",
            rates[1] / rates[3]
        ),
    ));
    Ok(out)
}

/// The groups of figures, in the order `qloop bench` runs them.
pub const GROUPS: [&str; 7] = [
    "physics", "policy", "dataset", "train", "loop", "load", "mcap",
];

/// Every figure of the groups named in `only` (all of [`GROUPS`] when empty).
pub fn figures(scale: f64, only: &[String]) -> Result<Vec<Figure>> {
    if let Some(bad) = only.iter().find(|g| !GROUPS.contains(&g.as_str())) {
        bail!(
            "unknown figure group {bad:?} (expected one of {})",
            GROUPS.join(", ")
        );
    }
    let want = |g: &str| only.is_empty() || only.iter().any(|o| o == g);
    let mut out = Vec::new();
    if want("physics") {
        out.extend(physics_figures(scale)?);
    }
    if want("policy") {
        out.extend(policy_figures(scale)?);
    }
    if want("dataset") {
        out.extend(learning::figures::dataset_figures(dataset_trajectories(
            scale,
        ))?);
        out.extend(learning::figures::label_figures(
            ((32.0 * scale) as usize).max(8),
        )?);
    }
    if want("train") {
        out.extend(training::training_figures(((40.0 * scale) as u64).max(3))?);
    }
    if want("loop") {
        out.extend(network::loop_figures(scale)?);
    }
    if want("load") {
        out.extend(network::load_figures(scale)?);
    }
    if want("mcap") {
        out.push(recordings::figures::mcap_figure(mcap_messages(scale))?);
    }
    Ok(out)
}

/// Trajectories (of 1000 steps) of the dataset figure at `scale`.
fn dataset_trajectories(scale: f64) -> usize {
    ((10_000.0 * scale) as usize).max(20)
}

/// Messages of the MCAP figure at `scale` (all encoded before the timing).
fn mcap_messages(scale: f64) -> usize {
    ((5e5 * scale) as usize).max(1000)
}

/// The memory the largest workloads of the groups in `only` (all when empty) hold at
/// `scale`: the dataset figure's trajectories or the MCAP figure's encoded messages.
pub fn memory(scale: f64, only: &[String]) -> u128 {
    let want = |g: &str| only.is_empty() || only.iter().any(|o| o == g);
    let dataset = match want("dataset") {
        true => crate::footprint::dataset(dataset_trajectories(scale) as u128, 1000),
        false => 0,
    };
    let mcap = match want("mcap") {
        true => crate::footprint::byte_buffers(
            mcap_messages(scale) as u128,
            measurement_bytes(0, 0.0).len(),
        ),
        false => 0,
    };
    dataset.max(mcap)
}

/// The paper's qubit scenario: default qubit, dt = 0.03, initial Bloch vector
/// `(2 sqrt(35) / 12, 0, 1 / 6)`, target `+y`, bounds `[-4, 4]`.
fn paper_qubit_spec(steps: usize, seed: u64, episode: u64) -> Result<EpisodeSpec> {
    Ok(EpisodeSpec {
        steps,
        seed,
        episode,
        ..physics::presets::FIG2.spec()
    })
}

/// The analytic policies' figures, the shipped transformer's (with its ratio to PaQS, the
/// paper's timing comparison) and the recurrent baselines'.
fn policy_figures(scale: f64) -> Result<Vec<Figure>> {
    let (mut out, paqs_ns) = policies::figures::analytic_figures(scale)?;
    out.extend(policies::figures::several_control_figures(scale)?);
    out.extend(learning::figures::transformer_figures(scale, paqs_ns)?);
    out.extend(learning::figures::recurrent_figures(scale)?);
    out.extend(learning::figures::several_controls_figures(scale)?);
    Ok(out)
}

/// Prints figures as an aligned table.
pub fn print_table(figures: &[Figure]) {
    for f in figures {
        // Ratios and other small values need more than one decimal.
        let digits = if f.value.abs() < 10.0 { 3 } else { 1 };
        println!(
            "{:<42} {:>14.digits$} {:<8} {}",
            f.name, f.value, f.unit, f.note
        );
    }
}
