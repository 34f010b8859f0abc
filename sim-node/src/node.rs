//! The simulator node's entry points: [`serve`] serves a run's episodes one after another,
//! [`serve_runs`] several runs at once on one session. Per episode: announce the spec and wait
//! for a ready controller (`ready`), run the steps (`episode`), publish the
//! outcome and the loop statistics.

use crate::episode::{Episode, Trace};
use crate::wiring::{Inbound, Shared, Wiring, lock, zerr};
use crate::{ClockMode, EpisodeReport, Fallback, Result, SimConfig, SimError};
use messages::convert::episode_to_wire;
use messages::{Wire, v1};
use physics::{EpisodeSpec, Simulator};
use prost::Message;
use protocol::{FallbackRule, SimSession};
use recordings::{OwnLog, SharedLog};
use std::sync::mpsc::{Receiver, Sender, channel};
use std::sync::{Arc, Mutex};
use transport::Outlet;
use zenoh::Session;

/// Serves `specs` one after another as run `cfg.keys`, recording its own traffic into `log`
/// when given, then waits for the controllers to finish (`end`). Returns one report per
/// episode.
pub fn serve(
    z: &Session,
    cfg: &SimConfig,
    specs: &[EpisodeSpec],
    log: Option<SharedLog>,
) -> Result<Vec<EpisodeReport>> {
    let log = OwnLog::new(log);
    let session = new_session(cfg);
    let history = Arc::new(Mutex::new(v1::History::default()));
    let (tx, rx): (Sender<Inbound>, Receiver<Inbound>) = channel();
    let wiring = Wiring::declare(z, &cfg.keys, &session, &history, tx, &log)?;
    let episode = Episode {
        cfg,
        rx: &rx,
        session: &session,
        log: &log,
        wiring: &wiring,
        history: &history,
    };
    let reports = specs
        .iter()
        .map(|spec| serve_episode(&episode, spec, specs.len()))
        .collect::<Result<Vec<_>>>()?;
    crate::end::wait_for_controllers(cfg, &session, &rx, &log)?;
    Ok(reports)
}

/// The protocol session of run `cfg.keys`.
fn new_session(cfg: &SimConfig) -> Shared {
    let fallback = match cfg.fallback {
        Fallback::Hold => FallbackRule::Hold,
        Fallback::Zero => FallbackRule::Zero,
    };
    let realtime = matches!(cfg.clock, ClockMode::Realtime { .. });
    Arc::new(Mutex::new(SimSession::new(
        cfg.keys.run(),
        cfg.controller.clone(),
        fallback,
        realtime,
    )))
}

/// Serves one episode of a run of `episodes`: begin, wait for a controller, run, publish.
fn serve_episode(ep: &Episode<'_>, spec: &EpisodeSpec, episodes: usize) -> Result<EpisodeReport> {
    let bytes = wire_spec(spec, ep.cfg, episodes).encode_to_vec();
    lock(ep.session)?.begin(spec.clone(), bytes.clone());
    if let Ok(mut h) = ep.history.lock() {
        *h = v1::History {
            episode: spec.episode,
            measurements: Vec::new(),
        };
    }
    crate::ready::wait_until_ready(ep.cfg, ep.session, ep.rx, ep.wiring, ep.log, &bytes)?;
    let mut sim = Simulator::new(spec.clone())?;
    let trace = ep.run(&mut sim)?;
    let outcome = lock(ep.session)?.finish(
        trace.fidelity.last().copied().unwrap_or(f64::NAN),
        sim.truth().energy,
    );
    let stats = loop_stats(spec.episode, &trace.latencies_us);
    publish(
        ep,
        &ep.wiring.outcome,
        v1::Outcome::FULL_NAME,
        outcome.encode_to_vec(),
    )?;
    publish(
        ep,
        &ep.wiring.stats,
        v1::LoopStats::FULL_NAME,
        stats.encode_to_vec(),
    )?;
    tracing::debug!(
        episode = spec.episode,
        fidelity = outcome.final_fidelity,
        missing = outcome.missing,
        rejected = outcome.rejected,
        "episode done"
    );
    Ok(report(outcome, stats, trace))
}

/// Puts `payload` on `out` and records it.
fn publish(ep: &Episode<'_>, out: &Outlet, schema: &'static str, payload: Vec<u8>) -> Result<()> {
    out.put(payload.clone()).map_err(zerr)?;
    ep.log.now(out.key(), schema, &payload);
    Ok(())
}

/// The episode's report.
fn report(outcome: v1::Outcome, stats: v1::LoopStats, trace: Trace) -> EpisodeReport {
    EpisodeReport {
        outcome,
        stats,
        fidelity: trace.fidelity,
        applied: trace.applied,
        dr: trace.dr,
        latencies_us: trace.latencies_us,
        active: trace.active,
    }
}

/// The spec as published: the physics spec plus the run's clock, fallback and size.
fn wire_spec(spec: &EpisodeSpec, cfg: &SimConfig, episodes: usize) -> v1::EpisodeSpec {
    let mut wire = episode_to_wire(spec);
    wire.run = cfg.keys.run().to_string();
    wire.episodes = u32::try_from(episodes).unwrap_or(u32::MAX);
    match cfg.clock {
        ClockMode::Lockstep { timeout } => {
            wire.clock = v1::Clock::Lockstep as i32;
            wire.timeout_us = timeout.as_micros() as u64;
        }
        ClockMode::Realtime { period } => {
            wire.clock = v1::Clock::Realtime as i32;
            wire.period_us = period.as_micros() as u64;
        }
    }
    wire.fallback = match cfg.fallback {
        Fallback::Hold => v1::Fallback::Hold,
        Fallback::Zero => v1::Fallback::Zero,
    } as i32;
    wire
}

/// Serves several runs at once on one session, one thread per run: run `i` is configured by
/// `runs[i]` and serves `specs[i]`. Returns each run's result, in order.
pub fn serve_runs(
    session: &Session,
    runs: &[SimConfig],
    specs: &[Vec<EpisodeSpec>],
    log: Option<SharedLog>,
) -> Vec<Result<Vec<EpisodeReport>>> {
    transport::runs::one_thread_per_run(
        runs.iter().zip(specs),
        |(cfg, specs)| serve(session, cfg, specs, log.clone()),
        || SimError::Zenoh("a run's thread panicked".into()),
    )
}

/// The loop statistics of an episode's round trips.
fn loop_stats(episode: u64, latencies: &[f64]) -> v1::LoopStats {
    let mut sorted = latencies.to_vec();
    sorted.sort_by(f64::total_cmp);
    let n = sorted.len();
    let pct = |p: f64| physics::stats::percentile(&sorted, p).unwrap_or(0.0);
    v1::LoopStats {
        episode,
        samples: n as u32,
        latency_mean_us: if n == 0 {
            0.0
        } else {
            sorted.iter().sum::<f64>() / n as f64
        },
        latency_p50_us: pct(0.5),
        latency_p99_us: pct(0.99),
        latency_max_us: sorted.last().copied().unwrap_or(0.0),
    }
}
