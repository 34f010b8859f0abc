//! Performance figures of the physics core, shared by `qloop bench` and `cargo bench`.
//!
//! Each figure times a seeded workload on one core (or on all cores for the throughput
//! figures) and keeps the best of three repeats, which is the least disturbed by other load.
//! Latency figures over Zenoh are percentiles of one long series (two sessions of this process
//! over TCP loopback, after a warm-up), the least of three such rounds.

use crate::args::{ModelArgs, ModelKind};
use crate::commands::ensemble::{EnsembleArgs, compute as ensemble};
use anyhow::{Context, Result, anyhow, bail};
use controller_node::node::{ControllerConfig, serve as serve_controller};
use learning::{
    FastRecurrent, RecurrentConfig, RecurrentKind, RecurrentNet, Simd, TransformerPolicy,
};
use messages::keys::RunKeys;
use messages::{Wire, v1};
use physics::models::{
    IsingChain, IsingParams, Qubit, QubitCavity, QubitCavityParams, QubitParams,
};
use physics::{EpisodeSpec, Model, Scheme, State, Stepper, WienerNoise, spectrum};
use policies::episode::run_episode;
use policies::{GreedyConfig, PaqsConfig, PolicyConfig, build};
use policies::{Observation, Policy};
use prost::Message;
use recordings::McapLog;
use serde::Serialize;
use sim_node::{ClockMode, Fallback, SimConfig, serve as serve_sim};
use std::sync::mpsc::{RecvTimeoutError, channel};
use std::time::{Duration, Instant};
use zenoh::qos::CongestionControl;
use zenoh::{Session, Wait};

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
    let q0 = State::from_bloch(physics::presets::paper_initial_bloch())?;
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

/// The groups of figures, in the order `qloop bench` runs them.
pub const GROUPS: [&str; 6] = ["physics", "policy", "dataset", "loop", "load", "mcap"];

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
        out.push(dataset_figure(scale)?);
    }
    if want("loop") {
        out.extend(loop_figures(scale)?);
    }
    if want("load") {
        out.extend(load_figures(scale)?);
    }
    if want("mcap") {
        out.push(mcap_figure(scale)?);
    }
    Ok(out)
}

/// Trajectories (of 1000 steps) of the dataset figure at `scale`.
fn dataset_trajectories(scale: f64) -> usize {
    ((1000.0 * scale) as usize).max(20)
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

/// ns per `act` call of the policy `make()` builds on a recorded paper-qubit episode: the
/// episode is run once under the policy, then its `(dr, applied)` sequence is fed to `act` pass
/// after pass (a `reset` before each, not timed), `calls` calls per repeat, best of three.
fn policy_ns_per_step(name: &str, make: &dyn Fn() -> Box<dyn Policy>, calls: usize) -> Result<f64> {
    let steps = 100;
    let spec = paper_qubit_spec(steps, 7, 0)?;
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
                applied: applied[k],
            })?;
            if check && lambda.to_bits() != run.controls[k].to_bits() {
                bail!(
                    "{name}: replayed control {lambda} at step {k} differs from the episode's {}",
                    run.controls[k]
                );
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

/// `greedy_ns_per_step`, `paqs_ns_per_step`, the shipped transformer's step on each
/// instruction set, and its ratio to PaQS (the paper's timing comparison).
fn policy_figures(scale: f64) -> Result<Vec<Figure>> {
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
    let shipped = learning::registry::load_transformer(None)?;
    let cfg = shipped.net().config().clone();
    let size = format!(
        "{}+{} layers, d_model {}, ff {}",
        cfg.encoder_layers, cfg.decoder_layers, cfg.d_model, cfg.ff
    );
    let t_calls = ((2e4 * scale) as usize).max(100);
    let mut simd_ns = Vec::new();
    for simd in [Simd::Avx2Fma, Simd::Portable] {
        if !simd.available() {
            continue;
        }
        let net = shipped.net().clone().with_simd(simd)?;
        let data = shipped.trained_on().cloned();
        let make = || -> Box<dyn Policy> {
            Box::new(TransformerPolicy::new(net.clone()).with_training_data(data.clone()))
        };
        let ns = policy_ns_per_step("transformer", &make, t_calls)?;
        simd_ns.push((simd, ns));
        let (tag, goal) = match simd {
            Simd::Avx2Fma => ("", "; goal <= 20 us"),
            Simd::Portable => ("_portable", ""),
        };
        out.push(figure(
            &format!("transformer{tag}_us_per_step"),
            ns / 1e3,
            "us",
            &format!(
                "one act of the shipped transformer ({size}; {simd:?} kernels), mean over 100-step episodes{goal}"
            ),
        ));
    }
    if let Some((_, ns)) = simd_ns.first() {
        out.push(figure(
            "transformer_over_paqs_step_ratio",
            ns / paqs_ns,
            "x",
            "transformer act / PaQS act, same run (the paper's laptop: PaQS with a gradient solver 19.05 s vs transformer 0.23 s per 100 steps)",
        ));
    }
    out.extend(recurrent_figures(scale)?);
    Ok(out)
}

/// `rnn_us_per_step` and `gru_us_per_step`: one step of [`FastRecurrent`] (the paper's sizes,
/// hidden 128, window 60, seeded random weights: none are shipped) with a full window, best of
/// three runs of a long episode; and the candle forward pass of the same window (batch 1).
fn recurrent_figures(scale: f64) -> Result<Vec<Figure>> {
    let steps = ((2e4 * scale) as usize).max(100);
    let mut out = Vec::new();
    for kind in [RecurrentKind::Rnn, RecurrentKind::Gru] {
        let cfg = RecurrentConfig::of(kind);
        let (vm, net) = RecurrentNet::seeded(&cfg, 1)?;
        let fast = FastRecurrent::from_varmap(&cfg, &vm)?;
        let w = cfg.window;
        let mut noise = WienerNoise::new(3, 0, 0.03);
        let mut dr = vec![0.0; 3 * steps + w];
        noise.fill(&mut dr);
        let dr: Vec<f32> = dr.iter().map(|&d| d as f32).collect();
        let mut state = fast.new_state();
        fast.start(&mut state, &[0.5, 0.0, 0.0, 0.5, 0.0, 0.0, 0.0, 0.0]);
        // Fill the window first; each timed run continues the episode with full windows.
        for &d in &dr[..w] {
            fast.step(&mut state, d, 0.0);
        }
        let mut run = 0;
        let ns = best_ns_per_call(steps, || {
            for &d in &dr[w + run * steps..w + (run + 1) * steps] {
                std::hint::black_box(fast.step(&mut state, d, 1.0));
            }
            run += 1;
        });
        let name = kind.name();
        out.push(figure(
            &format!("{name}_us_per_step"),
            ns / 1e3,
            "us",
            &format!(
                "one act of the {name} fast path (hidden {}, window {w}: every open window advanced each step; {:?} kernels), random weights",
                cfg.hidden,
                fast.simd()
            ),
        ));
        let rho0 = [0.5, 0.0, 0.0, 0.5, 0.0, 0.0, 0.0, 0.0];
        let applied = vec![1.0f32; w];
        let calls = (steps / 20).max(10);
        let mut failed = None;
        let candle_ns = best_ns_per_call(calls, || {
            for _ in 0..calls {
                match net.window_logits(&rho0, &dr[..w], &applied) {
                    Ok(l) => {
                        std::hint::black_box(l);
                    }
                    Err(e) => failed = Some(e),
                }
            }
        });
        if let Some(e) = failed {
            return Err(e.into());
        }
        out.push(figure(
            &format!("{name}_candle_us_per_step"),
            candle_ns / 1e3,
            "us",
            &format!(
                "the same window through the candle forward pass (batch 1), against {name}_us_per_step"
            ),
        ));
    }
    Ok(out)
}

/// Seconds to generate (all cores) and write a teacher dataset of the paper's scale, 200
/// initial states x 1000 trajectories x 1000 steps, extrapolated from a measured slice.
fn dataset_figure(scale: f64) -> Result<Figure> {
    let n = dataset_trajectories(scale);
    let cfg = learning::DatasetConfig {
        trajectories: n,
        steps: 1000,
        seed: 5,
        ..learning::DatasetConfig::default()
    };
    let dir = std::env::temp_dir().join(format!("qloop-bench-data-{}", std::process::id()));
    let _guard = RemoveOnDrop(dir.clone());
    let start = Instant::now();
    let data = learning::dataset::generate(&cfg, false)?;
    let generated = start.elapsed().as_secs_f64();
    data.save(&dir)?;
    let total = start.elapsed().as_secs_f64();
    let factor = 200_000.0 / n as f64;
    Ok(figure(
        "dataset_paper_scale_s",
        total * factor,
        "s",
        &format!(
            "qloop dataset at 200 x 1000 trajectories x 1000 steps (greedy, all cores), extrapolated from {n} trajectories: generation {:.0} s + writing {:.0} s; {:.1} GB",
            generated * factor,
            (total - generated) * factor,
            200_000.0 * 1000.0 * 16.0 / 1e9
        ),
    ))
}

/// The `p` quantile of sorted `v` (nearest rank, as the simulator's loop statistics).
fn percentile(sorted: &[f64], p: f64) -> f64 {
    match sorted.len() {
        0 => f64::NAN,
        n => sorted[((p * (n - 1) as f64).round() as usize).min(n - 1)],
    }
}

fn zerr(e: impl std::fmt::Display) -> anyhow::Error {
    anyhow!("zenoh: {e}")
}

/// The controller id of the loop benchmark (also the `controller` field of the ping-pong's pongs,
/// so both carry payloads of the same size).
const BENCH_CONTROLLER: &str = "bench-zero";

/// A `Measurement` of step `step` with one record increment, as the simulator publishes it.
fn measurement_bytes(step: u64, dr: f64) -> Vec<u8> {
    v1::Measurement {
        episode: 1,
        step,
        t: (step + 1) as f64 * 0.03,
        dr: vec![dr],
        applied: Some(0.0),
        active: BENCH_CONTROLLER.into(),
        spec_digest: 0x5eed_5eed_5eed_5eed,
    }
    .encode_to_vec()
}

/// Lockstep loop latencies: `sim_node::serve` and `controller_node::node::serve` (zero policy)
/// on sessions `sim` and `ctrl`; a warm-up episode of `warm` steps, then one of `steps` steps
/// whose loop statistics are returned, with the count of missing controls. `round` makes the
/// run's keys distinct from other rounds'.
fn lockstep_loop(
    sim: &Session,
    ctrl: &Session,
    steps: usize,
    warm: usize,
    round: usize,
) -> Result<(v1::LoopStats, u32)> {
    let keys = RunKeys::new("qloop", &format!("bench-loop-{round}"))?;
    let ccfg = ControllerConfig {
        keys: keys.clone(),
        id: BENCH_CONTROLLER.into(),
        shadow: false,
        episodes: Some(2),
        idle: Some(Duration::from_secs(5)),
    };
    let session = ctrl.clone();
    let controller = std::thread::spawn(move || {
        serve_controller(&session, &ccfg, build(&PolicyConfig::Zero), None)
    });
    let scfg = SimConfig {
        keys,
        clock: ClockMode::Lockstep {
            timeout: Duration::from_secs(1),
        },
        fallback: Fallback::Hold,
        start_timeout: Duration::from_secs(10),
        controller: Some(BENCH_CONTROLLER.into()),
    };
    let specs = [
        paper_qubit_spec(warm, 11, 0)?,
        paper_qubit_spec(steps, 11, 1)?,
    ];
    let reports = serve_sim(sim, &scfg, &specs, None);
    let served = controller
        .join()
        .map_err(|_| anyhow!("loop benchmark: controller thread panicked"))?;
    let reports = reports.context("loop benchmark: simulator")?;
    served.map_err(|e| anyhow!("loop benchmark: controller: {e}"))?;
    let last = reports
        .last()
        .ok_or_else(|| anyhow!("loop benchmark: no episode served"))?;
    Ok((last.stats, last.outcome.missing))
}

/// Raw Zenoh round trips from session `a` to `b` and back with the loop's payloads: a
/// `Measurement` ping, answered in `b`'s subscriber callback by a `Control` pong (`put().wait()`,
/// `Block`, express). `warm` round trips, then `n` timed ones (publish on `a` to the pong's arrival
/// in `a`'s callback, as the simulator times the loop). Returns the sorted latencies in us and
/// the count of lost pings (each wait is bounded by 1 s). `round` makes the keys distinct from
/// other rounds'.
fn pingpong(
    a: &Session,
    b: &Session,
    n: usize,
    warm: usize,
    round: usize,
) -> Result<(Vec<f64>, u64)> {
    let (ping_key, pong_key) = (
        format!("qloop/bench/{round}/ping"),
        format!("qloop/bench/{round}/pong"),
    );
    let pong_pub = b
        .declare_publisher(pong_key.clone())
        .congestion_control(CongestionControl::Block)
        .express(true)
        .wait()
        .map_err(zerr)?;
    let _responder = b
        .declare_subscriber(ping_key.as_str())
        .callback(move |s| {
            let payload = s.payload().to_bytes();
            let step = v1::Measurement::decode_bytes(&payload).map_or(0, |m| m.step);
            let pong = v1::Control {
                episode: 1,
                step,
                lambda: vec![0.0],
                controller: BENCH_CONTROLLER.into(),
            }
            .encode_to_vec();
            if let Err(e) = pong_pub.put(pong).wait() {
                tracing::warn!(error = %e, "bench: cannot answer ping");
            }
        })
        .wait()
        .map_err(zerr)?;
    let (tx, rx) = channel::<(u64, Instant)>();
    let _pongs = a
        .declare_subscriber(pong_key.as_str())
        .callback(move |s| {
            let at = Instant::now();
            if let Ok(c) = v1::Control::decode_bytes(&s.payload().to_bytes()) {
                let _ = tx.send((c.step, at));
            }
        })
        .wait()
        .map_err(zerr)?;
    let ping_pub = a
        .declare_publisher(ping_key.clone())
        .congestion_control(CongestionControl::Block)
        .express(true)
        .wait()
        .map_err(zerr)?;
    // Declarations propagate asynchronously: ping until a pong comes back (bounded).
    let deadline = Instant::now() + Duration::from_secs(10);
    let probe = u64::MAX / 2;
    loop {
        ping_pub
            .put(measurement_bytes(probe, 0.1))
            .wait()
            .map_err(zerr)?;
        if rx.recv_timeout(Duration::from_millis(100)).is_ok() {
            break;
        }
        if Instant::now() > deadline {
            bail!("ping-pong benchmark: no pong within 10 s");
        }
    }
    std::thread::sleep(Duration::from_millis(50));
    while rx.try_recv().is_ok() {}
    let mut noise = WienerNoise::new(5, 0, 0.03);
    let (mut lat, mut lost) = (Vec::with_capacity(n), 0u64);
    for i in 0..(warm + n) as u64 {
        let ping = measurement_bytes(i, noise.standard_normal() * 0.03f64.sqrt());
        let sent = Instant::now();
        ping_pub.put(ping).wait().map_err(zerr)?;
        let timeout = sent + Duration::from_secs(1);
        loop {
            match rx.recv_timeout(timeout.saturating_duration_since(Instant::now())) {
                Ok((step, at)) if step == i => {
                    if i >= warm as u64 {
                        lat.push(at.duration_since(sent).as_secs_f64() * 1e6);
                    }
                    break;
                }
                Ok(_) => continue,
                Err(RecvTimeoutError::Timeout) => {
                    lost += 1;
                    break;
                }
                Err(RecvTimeoutError::Disconnected) => {
                    bail!("ping-pong benchmark: pong subscriber closed")
                }
            }
        }
    }
    if lat.is_empty() {
        bail!("ping-pong benchmark: every ping was lost");
    }
    lat.sort_by(f64::total_cmp);
    Ok((lat, lost))
}

/// What one load run measured.
struct Load {
    lost: u64,
    latencies_us: Vec<f64>,
    steps: usize,
    seconds: f64,
}

/// `policies.len()` lockstep runs at once, `episodes` of `steps` steps of the paper's qubit
/// each, served by one simulator session (one thread per run) and one controller session (one
/// policy per run), two sessions of this process over TCP loopback.
fn load_run(
    policies: Vec<Box<dyn Policy>>,
    id: &str,
    episodes: usize,
    steps: usize,
) -> Result<Load> {
    let runs = policies.len();
    let endpoint = transport::loopback_endpoint(transport::free_loopback_port()?);
    let sim_session = transport::ZenohOptions::listening(&endpoint)
        .open()
        .map_err(zerr)?;
    let ctrl_session = transport::ZenohOptions::connecting(&endpoint)
        .open()
        .map_err(zerr)?;
    let keys: Vec<RunKeys> = (0..runs)
        .map(|i| RunKeys::new("qloop", &format!("load-{i}")))
        .collect::<std::result::Result<_, _>>()?;
    let sims: Vec<SimConfig> = keys
        .iter()
        .map(|k| SimConfig {
            keys: k.clone(),
            clock: ClockMode::Lockstep {
                timeout: Duration::from_secs(5),
            },
            fallback: Fallback::Hold,
            start_timeout: Duration::from_secs(30),
            controller: Some(id.into()),
        })
        .collect();
    let ctrls: Vec<ControllerConfig> = keys
        .iter()
        .map(|k| ControllerConfig {
            keys: k.clone(),
            id: id.into(),
            shadow: false,
            episodes: Some(episodes as u64),
            idle: Some(Duration::from_secs(60)),
        })
        .collect();
    let specs: Vec<Vec<EpisodeSpec>> = (0..runs as u64)
        .map(|i| {
            (0..episodes as u64)
                .map(|e| paper_qubit_spec(steps, 100 + i, e))
                .collect::<Result<Vec<_>>>()
        })
        .collect::<Result<_>>()?;
    let start = Instant::now();
    let (reports, served) = std::thread::scope(|scope| {
        let ctrl = scope
            .spawn(|| controller_node::node::serve_runs(&ctrl_session, &ctrls, policies, None));
        let reports = sim_node::serve_runs(&sim_session, &sims, &specs, None);
        (reports, ctrl.join())
    });
    let seconds = start.elapsed().as_secs_f64();
    let _ = ctrl_session.close().wait();
    let _ = sim_session.close().wait();
    let served = served.map_err(|_| anyhow!("controller threads panicked"))?;
    for r in served {
        r.map_err(zerr)?;
    }
    let mut load = Load {
        lost: 0,
        latencies_us: Vec::new(),
        steps: 0,
        seconds,
    };
    for r in reports {
        for e in r.map_err(zerr)? {
            load.lost += (e.outcome.missing + e.outcome.rejected) as u64;
            load.steps += e.applied.len();
            load.latencies_us.extend(e.latencies_us);
        }
    }
    load.latencies_us.sort_by(f64::total_cmp);
    Ok(load)
}

/// The load test: 100 lockstep runs x 1000 steps at once under PaQS (steps lost, round-trip
/// percentiles over every step of every run); and 100 runs of the shipped transformer with and
/// without the batching thread (aggregate steps per second).
fn load_figures(scale: f64) -> Result<Vec<Figure>> {
    let runs = 100usize;
    let steps = ((1000.0 * scale) as usize).max(50);
    let paqs: Vec<Box<dyn Policy>> = (0..runs)
        .map(|_| build(&PolicyConfig::Paqs(PaqsConfig::default())))
        .collect();
    let l = load_run(paqs, "paqs", 1, steps)?;
    let note = format!(
        "{runs} lockstep runs x {steps} steps at once (one sim session, one thread per run; one controller session, one PaQS per run; TCP loopback); {} steps in {:.1} s",
        l.steps, l.seconds
    );
    let mut out = vec![
        figure(
            "load_lost_steps",
            l.lost as f64,
            "steps",
            &format!("{note}: missing + rejected controls; goal 0"),
        ),
        figure(
            "load_p50_us",
            percentile(&l.latencies_us, 0.5),
            "us",
            "same, round trip over every step of every run, median",
        ),
        figure(
            "load_p99_us",
            percentile(&l.latencies_us, 0.99),
            "us",
            "same, 99th percentile",
        ),
        figure(
            "load_steps_per_s",
            l.steps as f64 / l.seconds,
            "steps/s",
            "same, aggregate loop steps per second",
        ),
    ];
    let net = learning::registry::load_transformer(None)?;
    let t_steps = 100.min(net.net().config().context);
    let episodes = ((5.0 * scale).round() as usize).max(1);
    let mut rates = Vec::new();
    for batched in [true, false] {
        let server = if batched {
            Some(learning::BatchServer::start(net.net().clone())?)
        } else {
            None
        };
        let policies: Vec<Box<dyn Policy>> = (0..runs)
            .map(|_| {
                let p = net.clone();
                Box::new(match &server {
                    Some(s) => p.with_server(s.clone()),
                    None => p,
                }) as Box<dyn Policy>
            })
            .collect();
        let l = load_run(policies, "transformer", episodes, t_steps)?;
        rates.push(l.steps as f64 / l.seconds);
        let (name, how) = if batched {
            (
                "load_transformer_batched_steps_per_s",
                "one batching thread steps every run's network",
            )
        } else {
            (
                "load_transformer_unbatched_steps_per_s",
                "each run steps its own network in its subscriber callback",
            )
        };
        out.push(figure(
            name,
            rates[rates.len() - 1],
            "steps/s",
            &format!(
                "{runs} lockstep runs x {episodes} episodes x {t_steps} steps of the shipped transformer at once; {how}; p50 {:.0} us, p99 {:.0} us; {} lost",
                percentile(&l.latencies_us, 0.5),
                percentile(&l.latencies_us, 0.99),
                l.lost
            ),
        ));
    }
    out.push(figure(
        "load_transformer_batched_over_unbatched",
        rates[0] / rates[1],
        "x",
        "aggregate steps per second, batched / unbatched, same run",
    ));
    Ok(out)
}

/// Loop round trip over Zenoh against a raw ping-pong of the same payloads, on two sessions of
/// this process over TCP loopback. Three rounds, each a lockstep episode and a ping-pong of the
/// same length (alternating which goes first); each percentile is the least of the three rounds
/// (the least disturbed by other load, as the best-of-three timings above).
fn loop_figures(scale: f64) -> Result<Vec<Figure>> {
    let n = ((5000.0 * scale) as usize).max(50);
    let warm = (n / 10).max(20);
    let rounds = 3;
    let port = transport::free_loopback_port()?;
    let endpoint = transport::loopback_endpoint(port);
    let a = transport::ZenohOptions::listening(&endpoint)
        .open()
        .map_err(zerr)?;
    let b = transport::ZenohOptions::connecting(&endpoint)
        .open()
        .map_err(zerr)?;
    let measured = (|| -> Result<_> {
        let mut loops = Vec::new();
        let mut pings = Vec::new();
        for round in 0..rounds {
            if round % 2 == 0 {
                loops.push(lockstep_loop(&a, &b, n, warm, round)?);
                pings.push(pingpong(&a, &b, n, warm, round)?);
            } else {
                pings.push(pingpong(&a, &b, n, warm, round)?);
                loops.push(lockstep_loop(&a, &b, n, warm, round)?);
            }
        }
        Ok((loops, pings))
    })();
    let _ = b.close().wait();
    let _ = a.close().wait();
    let (loops, pings) = measured?;
    let least = |v: &[f64]| v.iter().copied().fold(f64::INFINITY, f64::min);
    let list = |v: &[f64]| {
        v.iter()
            .map(|x| format!("{x:.1}"))
            .collect::<Vec<_>>()
            .join(", ")
    };
    let l50s: Vec<f64> = loops.iter().map(|(s, _)| s.latency_p50_us).collect();
    let l99s: Vec<f64> = loops.iter().map(|(s, _)| s.latency_p99_us).collect();
    let p50s: Vec<f64> = pings.iter().map(|(v, _)| percentile(v, 0.5)).collect();
    let p99s: Vec<f64> = pings.iter().map(|(v, _)| percentile(v, 0.99)).collect();
    let (l50, l99, pp50, pp99) = (least(&l50s), least(&l99s), least(&p50s), least(&p99s));
    let samples = loops.iter().map(|(s, _)| s.samples).min().unwrap_or(0);
    let missing: u32 = loops.iter().map(|(_, m)| m).sum();
    let lost: u64 = pings.iter().map(|(_, l)| l).sum();
    let pp_samples = pings.iter().map(|(v, _)| v.len()).min().unwrap_or(0);
    let loop_max = loops
        .iter()
        .map(|(s, _)| s.latency_max_us)
        .fold(0.0, f64::max);
    let pp_max = pings
        .iter()
        .filter_map(|(v, _)| v.last().copied())
        .fold(0.0, f64::max);
    Ok(vec![
        figure(
            "loop_p50_us",
            l50,
            "us",
            &format!(
                "lockstep sim-node <-> controller-node (zero policy) over Zenoh TCP loopback, measurement published -> control received; median of {samples} steps after {warm} warm-up steps, least of {rounds} rounds [{}]; {missing} missing",
                list(&l50s)
            ),
        ),
        figure(
            "loop_p99_us",
            l99,
            "us",
            &format!(
                "same, 99th percentile, least of {rounds} rounds [{}]; max {loop_max:.1} us",
                list(&l99s)
            ),
        ),
        figure(
            "zenoh_pingpong_p50_us",
            pp50,
            "us",
            &format!(
                "raw Zenoh ping-pong, same sessions and payloads (Measurement {} B / Control {} B, no timing attachment), answered by put().wait() in the subscriber callback; median of {pp_samples}, least of {rounds} rounds [{}]; {lost} lost",
                measurement_bytes(n as u64, 0.1).len(),
                v1::Control {
                    episode: 1,
                    step: n as u64,
                    lambda: vec![0.0],
                    controller: BENCH_CONTROLLER.into()
                }
                .encoded_len(),
                list(&p50s)
            ),
        ),
        figure(
            "zenoh_pingpong_p99_us",
            pp99,
            "us",
            &format!(
                "same, 99th percentile, least of {rounds} rounds [{}]; max {pp_max:.1} us",
                list(&p99s)
            ),
        ),
        figure(
            "loop_over_pingpong_p50",
            l50 / pp50,
            "ratio",
            "loop_p50_us / zenoh_pingpong_p50_us; goal <= 1.5",
        ),
        figure(
            "loop_over_pingpong_p99",
            l99 / pp99,
            "ratio",
            "loop_p99_us / zenoh_pingpong_p99_us; goal <= 3",
        ),
    ])
}

/// Removes a file when dropped (the benchmark's temporary recording).
struct RemoveOnDrop(std::path::PathBuf);

impl Drop for RemoveOnDrop {
    fn drop(&mut self) {
        let _ = if self.0.is_dir() {
            std::fs::remove_dir_all(&self.0)
        } else {
            std::fs::remove_file(&self.0)
        };
    }
}

/// `mcap_write_msgs_per_s`: `McapLog` create, `n` Measurement messages on one topic, finish.
fn mcap_figure(scale: f64) -> Result<Figure> {
    let n = mcap_messages(scale);
    let mut noise = WienerNoise::new(9, 0, 0.03);
    let payloads: Vec<Vec<u8>> = (0..n as u64)
        .map(|k| measurement_bytes(k, noise.standard_normal() * 0.03f64.sqrt()))
        .collect();
    let bytes: usize = payloads.iter().map(Vec::len).sum();
    let topic = "qloop/run/bench/measurement";
    let mut best = f64::INFINITY;
    for rep in 0..3 {
        let path =
            std::env::temp_dir().join(format!("qloop-bench-{}-{rep}.mcap", std::process::id()));
        let _guard = RemoveOnDrop(path.clone());
        let start = Instant::now();
        let mut log = McapLog::create(&path)?;
        for (k, p) in payloads.iter().enumerate() {
            let t = 1_000_000_000 + k as u64 * 30_000_000;
            log.write(topic, v1::Measurement::FULL_NAME, p, t, t)?;
        }
        log.finish()?;
        best = best.min(start.elapsed().as_secs_f64());
    }
    Ok(figure(
        "mcap_write_msgs_per_s",
        n as f64 / best,
        "msgs/s",
        &format!(
            "recordings::McapLog (zstd chunks): create, {n} distinct Measurement messages ({:.1} B each) on one topic, finish; best of 3",
            bytes as f64 / n as f64
        ),
    ))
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
