//! Performance figures of the steppers, shared by `qloop bench` and `cargo bench`: each times a
//! seeded workload on one core and keeps the best of three repeats, which is the least
//! disturbed by other load. [`Figure`] and the timing helpers are used by the other crates'
//! figures too.

use crate::error::Result;
use crate::models::{IsingChain, IsingParams, Qubit, QubitCavity, QubitCavityParams, QubitParams};
use crate::qubit_batch::LaneNoise;
use crate::{LANES, Model, QubitLanes, Scheme, State, Stepper, WienerNoise, spectrum};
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
pub fn best_ns_per_call(calls: usize, mut run: impl FnMut()) -> f64 {
    (0..3)
        .map(|_| {
            let start = Instant::now();
            run();
            start.elapsed().as_nanos() as f64 / calls as f64
        })
        .fold(f64::INFINITY, f64::min)
}

/// ns per trajectory step (noise draw, record, update) of one model and scheme on one core.
pub fn ns_per_step(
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
        Some(e) => Err(e),
        None => Ok(ns),
    }
}

/// ns per trajectory step of the qubit's batched Rouchon path ([`crate::QubitBatch`]: noise
/// draws, records and updates of [`LANES`] trajectories side by side) on one core, over `steps`
/// block steps, and whether it ran the AVX2 instantiation.
pub fn batched_ns_per_step(
    model: &dyn Model,
    init: &State,
    dt: f64,
    steps: usize,
) -> Result<(f64, bool)> {
    let stepper = Stepper::new(model, Scheme::Rouchon, dt)?;
    let batch = stepper.qubit_batch().ok_or_else(|| {
        crate::PhysicsError::Numerical(format!("{} has no batched path", model.name()))
    })?;
    let start = QubitLanes::of_state(init)?;
    let ns = best_ns_per_call(steps * LANES, || {
        let mut state = start;
        let mut noise = LaneNoise::new(1, 0, dt);
        let (mut dw, mut dr) = ([0.0; LANES], [0.0; LANES]);
        for _ in 0..steps {
            noise.fill(&mut dw);
            batch.simulate(&mut state, &[0.7; LANES], &dw, &mut dr);
        }
        std::hint::black_box(&state);
    });
    Ok((ns, batch.uses_avx2()))
}

/// ns per trajectory step of a model's batched sparse path ([`crate::SparseBatch`]: noise
/// draws, records and updates of [`LANES`] trajectories side by side) on one core, over `steps`
/// block steps, and whether it ran the AVX2 instantiation.
pub fn sparse_batched_ns_per_step(
    model: &dyn Model,
    scheme: Scheme,
    init: &State,
    dt: f64,
    steps: usize,
) -> Result<(f64, bool)> {
    let stepper = Stepper::new(model, scheme, dt)?;
    let mut batch = stepper.sparse_batch().ok_or_else(|| {
        crate::PhysicsError::Numerical(format!("{} has no batched sparse path", model.name()))
    })?;
    let start = batch.lanes_of(init)?;
    let channels = batch.channels();
    let ns = best_ns_per_call(steps * LANES, || {
        let mut state = start.clone();
        let mut noise = LaneNoise::new(1, 0, dt);
        let (mut dw, mut dr) = (vec![[0.0; LANES]; channels], vec![[0.0; LANES]; channels]);
        for _ in 0..steps {
            noise.fill_channels(&mut dw);
            batch.simulate(&mut state, &[0.7; LANES], &dw, &mut dr);
        }
        std::hint::black_box(&state);
    });
    Ok((ns, batch.uses_avx2()))
}

/// The note of a batched figure: the lanes, the instruction set and the ratio to the
/// one-trajectory figure of the same run.
fn batched_note(what: &str, avx2: bool, alone: f64, batched: f64, goal: &str) -> String {
    format!(
        "{what}: per trajectory step, {LANES} trajectories side by side (AVX2 {}), incl. noise, one core{goal}; alone / batched {:.2}x, same run",
        if avx2 { "on" } else { "off" },
        alone / batched
    )
}

/// A [`Figure`].
pub fn figure(name: &str, value: f64, unit: &str, note: &str) -> Figure {
    Figure {
        name: name.into(),
        value,
        unit: unit.into(),
        note: note.into(),
    }
}

/// One trajectory step of each model on one core: the qubit (Euler, Rouchon), the qubit and
/// cavity mode (d = 6), the Ising chain (N = 8, SSE); `scale` multiplies the workload sizes
/// (1.0 for the reported figures, smaller for a quick check).
pub fn stepper_figures(scale: f64) -> Result<Vec<Figure>> {
    let sized = |n: f64| ((n * scale) as usize).max(10);
    let mut out = Vec::new();
    let qubit = Qubit::new(QubitParams::default())?;
    let q0 = State::from_bloch(crate::presets::paper_initial_bloch())?;
    let mut alone = 0.0;
    for (scheme, goal) in [(Scheme::Euler, ""), (Scheme::Rouchon, "; goal <= 50 ns")] {
        let ns = ns_per_step(&qubit, scheme, &q0, 0.03, sized(2e6))?;
        alone = ns;
        out.push(figure(
            &format!("qubit_{}_ns_per_step", scheme.name()),
            ns,
            "ns",
            &format!("one trajectory step on one core, eta = 0.7, incl. noise{goal}; QuTiP 5 smesolve ~5700 ns here"),
        ));
    }
    let (batched, avx2) = batched_ns_per_step(&qubit, &q0, 0.03, sized(2e6 / LANES as f64))?;
    out.push(figure(
        "qubit_rouchon_batched_ns_per_step",
        batched,
        "ns",
        &batched_note("qubit", avx2, alone, batched, ""),
    ));
    let cavity = QubitCavity::new(QubitCavityParams::default())?;
    let c0 = State::from_bloch([0.0, 0.0, 1.0])?
        .tensor(&State::basis(6, 0)?)
        .into_density();
    for (scheme, goal) in [(Scheme::Euler, ""), (Scheme::Rouchon, "; goal <= 2000 ns")] {
        let ns = ns_per_step(&cavity, scheme, &c0, 0.03, sized(2e5))?;
        alone = ns;
        out.push(figure(
            &format!("cavity_d6_{}_ns_per_step", scheme.name()),
            ns,
            "ns",
            &format!("qubit + cavity mode d = 6 (dim 12), one core{goal}"),
        ));
    }
    let (batched, avx2) = sparse_batched_ns_per_step(
        &cavity,
        Scheme::Rouchon,
        &c0,
        0.03,
        sized(2e5 / LANES as f64),
    )?;
    out.push(figure(
        "cavity_d6_rouchon_batched_ns_per_step",
        batched,
        "ns",
        &batched_note(
            "qubit + cavity d = 6, Rouchon",
            avx2,
            alone,
            batched,
            "; goal <= 600 ns",
        ),
    ));
    let chain = IsingChain::new(IsingParams {
        n: 8,
        ..Default::default()
    })?;
    let i0 = State::Pure(spectrum::ground_state(&chain, chain.params().lambda_0)?.ground_state);
    let dt = chain.params().duration / 2000.0;
    let ns = ns_per_step(&chain, Scheme::Sse, &i0, dt, sized(2e4))?;
    out.push(figure(
        "ising_n8_sse_ns_per_step",
        ns,
        "ns",
        "Ising chain N = 8 (dim 256), pure state, one core; goal <= 20000 ns",
    ));
    let (batched, avx2) =
        sparse_batched_ns_per_step(&chain, Scheme::Sse, &i0, dt, sized(2e4 / LANES as f64))?;
    out.push(figure(
        "ising_n8_sse_batched_ns_per_step",
        batched,
        "ns",
        &batched_note("Ising N = 8, SSE", avx2, ns, batched, "; goal <= 2500 ns"),
    ));
    out.extend(split_figures(
        &chain,
        ((4.0 * scale).round() as u64).max(1),
    )?);

    Ok(out)
}

/// For each `(scheme, steps)` of `runs` (`steps` dividing `2^fine`): the mean over `paths`
/// records of the final state's infidelity against a reference SSE on `2^fine` steps, on the
/// record that reference produced (each scheme filters it at its own step), and the mean
/// seconds per episode. `lambda_T` is held over `T` from the ground state of `H(lambda_0)`.
pub fn strong_errors(
    chain: &IsingChain,
    runs: &[(Scheme, usize)],
    fine: u32,
    paths: u64,
) -> Result<Vec<(f64, f64)>> {
    let fine_steps = 1usize << fine;
    let p = chain.params();
    let (t, lambda) = (p.duration, p.lambda_t);
    let init = State::Pure(spectrum::ground_state(chain, p.lambda_0)?.ground_state);
    let mut out = vec![(0.0, 0.0); runs.len()];
    for path in 0..paths {
        let fdt = t / fine_steps as f64;
        let mut noise = WienerNoise::new(5, path, fdt);
        let mut reference = Stepper::new(chain, Scheme::Sse, fdt)?;
        let mut truth = init.clone();
        let mut record = vec![0.0; fine_steps];
        let (mut dw, mut dr) = ([0.0], [0.0]);
        for r in record.iter_mut() {
            noise.fill(&mut dw);
            reference.simulate(&mut truth, lambda, &dw, &mut dr)?;
            *r = dr[0];
        }
        let State::Pure(want) = &truth else {
            unreachable!("the SSE integrates state vectors")
        };
        for ((err, secs), &(scheme, steps)) in out.iter_mut().zip(runs) {
            let mut stepper = Stepper::new(chain, scheme, t / steps as f64)?;
            let mut s = init.clone();
            let start = Instant::now();
            for chunk in record.chunks(fine_steps / steps) {
                stepper.step(&mut s, lambda, &[chunk.iter().sum()])?;
            }
            *secs += start.elapsed().as_secs_f64() / paths as f64;
            let State::Pure(got) = &s else {
                unreachable!("a pure-state scheme integrates state vectors")
            };
            *err += (1.0 - want.dotc(got).norm_sqr()) / paths as f64;
        }
    }
    Ok(out)
}

/// The strong error of the Ising chain's final state (infidelity against the SSE on `2^15`
/// steps, on the record that reference produced, `lambda_T` held over `T`, mean over `paths`
/// records) and the time per episode: the first-order map at 2048 steps (the paper's step)
/// against the split scheme at 128 and 256, same run.
pub fn split_figures(chain: &IsingChain, paths: u64) -> Result<Vec<Figure>> {
    let p = chain.params();
    let runs = [
        (Scheme::Sse, 2048),
        (Scheme::SseSplit, 128),
        (Scheme::SseSplit, 256),
    ];
    let measured = strong_errors(chain, &runs, 15, paths)?;
    let err: [f64; 3] = std::array::from_fn(|k| measured[k].0);
    let secs: [f64; 3] = std::array::from_fn(|k| measured[k].1);
    let ms = secs.map(|s| s * 1e3);
    Ok(vec![
        figure(
            "ising_n8_sse_2048_steps_infidelity",
            err[0],
            "",
            &format!(
                "Ising N = {}, first-order map at 2048 steps: final-state infidelity against the SSE on 2^15 steps on the same record ({paths} records), {:.1} ms per episode",
                p.n, ms[0]
            ),
        ),
        figure(
            "ising_n8_sse_split_128_steps_infidelity",
            err[1],
            "",
            &format!(
                "the same with sse-split at 128 steps, {:.1} ms per episode: map / split error {:.1}x at {:.2}x the time, same run",
                ms[1],
                err[0] / err[1],
                ms[1] / ms[0]
            ),
        ),
        figure(
            "ising_n8_sse_split_256_steps_infidelity",
            err[2],
            "",
            &format!(
                "the same with sse-split at 256 steps, {:.1} ms per episode: map / split error {:.1}x at {:.2}x the time, same run",
                ms[2],
                err[0] / err[2],
                ms[2] / ms[0]
            ),
        ),
    ])
}
