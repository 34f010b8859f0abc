//! Performance figures of the physics core, shared by `qloop bench` and `cargo bench`.
//!
//! Each figure times a seeded workload on one core (or on all cores for the throughput
//! figures) and keeps the best of three repeats, which is the least disturbed by other load.

use crate::args::{ModelArgs, ModelKind};
use crate::commands::ensemble::{EnsembleArgs, compute as ensemble};
use anyhow::Result;
use physics::models::{
    IsingChain, IsingParams, Qubit, QubitCavity, QubitCavityParams, QubitParams,
};
use physics::{Model, Scheme, State, Stepper, WienerNoise, spectrum};
use serde::Serialize;
use std::time::Instant;

/// One measured figure.
#[derive(Clone, Debug, Serialize)]
pub struct Figure {
    /// Stable identifier.
    pub name: String,
    /// The measured value.
    pub value: f64,
    /// Unit of `value`.
    pub unit: String,
    /// What was measured and the goal, if any.
    pub note: String,
}

/// Best-of-three wall time per call of `f`, in nanoseconds, where one run does `calls` calls.
fn best_ns_per_call(calls: usize, mut run: impl FnMut()) -> f64 {
    (0..3)
        .map(|_| {
            let start = Instant::now();
            run();
            start.elapsed().as_nanos() as f64 / calls as f64
        })
        .fold(f64::INFINITY, f64::min)
}

/// ns per trajectory step (noise draw, record, update) of one model and scheme on one core.
fn ns_per_step(
    model: &dyn Model,
    scheme: Scheme,
    init: &State,
    dt: f64,
    steps: usize,
) -> Result<f64> {
    let mut stepper = Stepper::new(model, scheme, dt)?;
    let n = stepper.channels();
    let mut failed = None;
    let ns = best_ns_per_call(steps, || {
        let mut s = init.clone();
        let mut noise = WienerNoise::new(1, 0, dt);
        let (mut dw, mut dr) = (vec![0.0; n], vec![0.0; n]);
        for _ in 0..steps {
            noise.fill(&mut dw);
            if let Err(e) = stepper.simulate(&mut s, 0.7, &dw, &mut dr) {
                failed = Some(e);
                return;
            }
        }
        std::hint::black_box(&s);
    });
    match failed {
        Some(e) => Err(e.into()),
        None => Ok(ns),
    }
}

fn figure(name: &str, value: f64, unit: &str, note: &str) -> Figure {
    Figure {
        name: name.into(),
        value,
        unit: unit.into(),
        note: note.into(),
    }
}

/// Measures every figure; `scale` multiplies the workload sizes (1.0 for the reported figures,
/// smaller for a quick check).
pub fn physics_figures(scale: f64) -> Result<Vec<Figure>> {
    let sized = |n: f64| ((n * scale) as usize).max(10);
    let mut out = Vec::new();
    let qubit = Qubit::new(QubitParams::default())?;
    let q0 = State::from_bloch(crate::states::paper_initial_bloch())?;
    for (scheme, goal) in [(Scheme::Euler, ""), (Scheme::Rouchon, "; goal <= 50 ns")] {
        let ns = ns_per_step(&qubit, scheme, &q0, 0.03, sized(2e6))?;
        out.push(figure(
            &format!("qubit_{}_ns_per_step", scheme.name()),
            ns,
            "ns",
            &format!("one trajectory step on one core, eta = 0.7, incl. noise{goal}; QuTiP 5 smesolve ~5700 ns here"),
        ));
    }
    let cavity = QubitCavity::new(QubitCavityParams::default())?;
    let c0 = State::from_bloch([0.0, 0.0, 1.0])?
        .tensor(&State::basis(6, 0)?)
        .into_density();
    for (scheme, goal) in [(Scheme::Euler, ""), (Scheme::Rouchon, "; goal <= 2000 ns")] {
        let ns = ns_per_step(&cavity, scheme, &c0, 0.03, sized(2e5))?;
        out.push(figure(
            &format!("cavity_d6_{}_ns_per_step", scheme.name()),
            ns,
            "ns",
            &format!("qubit + cavity mode d = 6 (dim 12), one core{goal}"),
        ));
    }
    let chain = IsingChain::new(IsingParams {
        n: 8,
        ..Default::default()
    })?;
    let i0 = State::Pure(spectrum::ground_state(&chain, chain.params().lambda_0)?.ground_state);
    let ns = ns_per_step(
        &chain,
        Scheme::Sse,
        &i0,
        chain.params().duration / 2000.0,
        sized(2e4),
    )?;
    out.push(figure(
        "ising_n8_sse_ns_per_step",
        ns,
        "ns",
        "Ising chain N = 8 (dim 256), pure state, one core; goal <= 20000 ns",
    ));

    // Ensemble throughput through the full `qloop ensemble` path (probe included), 1 thread vs all.
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    let traj = sized(4000.0);
    let steps = 100;
    let args = |threads| EnsembleArgs {
        model: ModelArgs {
            model: Some(ModelKind::Qubit),
            ..Default::default()
        },
        traj: Some(traj),
        steps: Some(steps),
        threads: Some(threads),
        ..Default::default()
    };
    let mut rates = Vec::new();
    for threads in [1, cores] {
        let a = args(threads);
        let ns = best_ns_per_call(traj * steps, || {
            std::hint::black_box(ensemble(&a, false).ok());
        });
        rates.push(1e9 / ns);
    }
    out.push(figure(
        "ensemble_qubit_steps_per_s_1_thread",
        rates[0],
        "steps/s",
        "qloop ensemble, qubit Rouchon, with per-step observables, 1 thread",
    ));
    out.push(figure(
        "ensemble_qubit_steps_per_s_all_threads",
        rates[1],
        "steps/s",
        &format!(
            "same on {cores} threads; speed-up {:.2}x",
            rates[1] / rates[0]
        ),
    ));
    Ok(out)
}

/// Prints figures as an aligned table.
pub fn print_table(figures: &[Figure]) {
    for f in figures {
        println!("{:<42} {:>14.1} {:<8} {}", f.name, f.value, f.unit, f.note);
    }
}
