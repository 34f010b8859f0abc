//! The simulator's episode loop over Zenoh.

use crate::control_check::{ControlCheck, Rejection};
use crate::{Result, SimError};
use messages::convert::episode_to_wire;
use messages::keys::RunKeys;
use messages::v1;
use messages::{Wire, keys};
use physics::{EpisodeSpec, Simulator};
use prost::Message;
use recordings::SharedLog;
use std::collections::BTreeMap;
use std::sync::mpsc::{Receiver, RecvTimeoutError, Sender, channel};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use zenoh::qos::CongestionControl;
use zenoh::{Session, Wait};

/// How the simulator paces steps.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum ClockMode {
    /// Wait for the control of each step (up to `timeout`, then the fallback, counted as
    /// missing): results do not depend on network timing.
    Lockstep {
        /// How long to wait for one control.
        timeout: Duration,
    },
    /// One step per `period`: measurement `k` is published at tick `k + 1` and interval `k + 1`
    /// is integrated at tick `k + 2` with control `k` if it has arrived; if not, that interval
    /// runs on the fallback (counted as missing) and control `k`, when it comes, is applied
    /// from the next interval on (counted as late).
    Realtime {
        /// The step period.
        period: Duration,
    },
}

/// What to apply when a control is missing.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Fallback {
    /// Keep the last applied control.
    Hold,
    /// Apply 0 (clipped to the bounds).
    Zero,
}

/// Configuration of the simulator node.
#[derive(Clone, Debug)]
pub struct SimConfig {
    /// The run's keys.
    pub keys: RunKeys,
    /// Pacing.
    pub clock: ClockMode,
    /// Missing-control policy.
    pub fallback: Fallback,
    /// How long to wait for a controller to announce itself ready for an episode.
    pub start_timeout: Duration,
    /// The active controller at start (`None`: the first controller that announces itself).
    pub controller: Option<String>,
}

/// What one served episode gave.
#[derive(Clone, Debug)]
pub struct EpisodeReport {
    /// The outcome as published.
    pub outcome: v1::Outcome,
    /// The loop statistics as published.
    pub stats: v1::LoopStats,
    /// Fidelity after each interval (index k: after interval k).
    pub fidelity: Vec<f64>,
    /// Controls applied over each interval.
    pub applied: Vec<f64>,
    /// Record increments of each interval.
    pub dr: Vec<Vec<f64>>,
    /// Round-trip times of the answered steps (measurement published -> control received),
    /// in microseconds, in step order.
    pub latencies_us: Vec<f64>,
}

enum Inbound {
    Control {
        payload: Vec<u8>,
        sent_ns: Option<u64>,
        received: Instant,
        received_ns: u64,
    },
    Status(v1::ControllerStatus),
}

fn zerr(e: impl std::fmt::Display) -> SimError {
    SimError::Zenoh(e.to_string())
}

/// Writes into the node's own recording, if it has one.
#[derive(Clone)]
struct OwnLog(Option<SharedLog>);

impl OwnLog {
    fn write(
        &self,
        topic: &str,
        schema: &'static str,
        payload: &[u8],
        log_ns: u64,
        publish_ns: u64,
    ) {
        if let Some(log) = &self.0 {
            log.write_or_log(topic, schema, payload, log_ns, publish_ns);
        }
    }
}

/// Counts and statistics of the episode being served.
#[derive(Default)]
struct Tally {
    rejections: BTreeMap<Rejection, u32>,
    late: u32,
    missing: u32,
    latencies_us: Vec<f64>,
}

impl Tally {
    fn reject(&mut self, why: Rejection, step: u64) {
        tracing::warn!(reason = why.name(), step, "control rejected");
        *self.rejections.entry(why).or_default() += 1;
    }
}

/// Serves `specs` one after another as run `cfg.keys`, recording its own traffic into `log`
/// when given. Returns one report per episode.
pub fn serve(
    session: &Session,
    cfg: &SimConfig,
    specs: &[EpisodeSpec],
    log: Option<SharedLog>,
) -> Result<Vec<EpisodeReport>> {
    let keys = &cfg.keys;
    let log = OwnLog(log);
    let publisher = |key: String| {
        session
            .declare_publisher(key)
            .congestion_control(CongestionControl::Block)
            .express(true)
            .wait()
            .map_err(zerr)
    };
    let (pub_spec, pub_meas, pub_truth, pub_outcome, pub_stats) = (
        publisher(keys.spec())?,
        publisher(keys.measurement())?,
        publisher(keys.truth())?,
        publisher(keys.outcome())?,
        publisher(keys.stats())?,
    );

    let (tx, rx): (Sender<Inbound>, Receiver<Inbound>) = channel();
    let control_tx = tx.clone();
    let _control_sub = session
        .declare_subscriber(keys.control())
        .callback(move |s| {
            let _ = control_tx.send(Inbound::Control {
                payload: s.payload().to_bytes().into_owned(),
                sent_ns: transport::read_timing(&s).map(|t| t.sent_unix_ns),
                received: Instant::now(),
                received_ns: transport::unix_ns(),
            });
        })
        .wait()
        .map_err(zerr)?;
    let status_tx = tx;
    let status_log = log.clone();
    let _status_sub = session
        .declare_subscriber(format!("{}/controller/*", keys.prefix()))
        .callback(move |s| {
            let payload = s.payload().to_bytes();
            match v1::ControllerStatus::decode_bytes(&payload) {
                Ok(st) => {
                    let now = transport::unix_ns();
                    status_log.write(s.key_expr().as_str(), v1::ControllerStatus::FULL_NAME, &payload, now, now);
                    let _ = status_tx.send(Inbound::Status(st));
                }
                Err(e) => tracing::warn!(key = %s.key_expr(), error = %e, "malformed controller status ignored"),
            }
        })
        .wait()
        .map_err(zerr)?;
    let active: Arc<Mutex<Option<String>>> = Arc::new(Mutex::new(cfg.controller.clone()));
    let active_in = active.clone();
    let active_log = log.clone();
    let _active_sub = session
        .declare_subscriber(keys.active())
        .callback(move |s| {
            let payload = s.payload().to_bytes();
            match v1::Active::decode_bytes(&payload) {
                Ok(a) if keys::valid_chunk(&a.controller) => {
                    let now = transport::unix_ns();
                    active_log.write(s.key_expr().as_str(), v1::Active::FULL_NAME, &payload, now, now);
                    tracing::info!(controller = %a.controller, "active controller set");
                    if let Ok(mut guard) = active_in.lock() {
                        *guard = Some(a.controller);
                    }
                }
                Ok(a) => tracing::warn!(controller = %a.controller, "invalid controller name on the active key ignored"),
                Err(e) => tracing::warn!(error = %e, "malformed active message ignored"),
            }
        })
        .wait()
        .map_err(zerr)?;
    let current_spec: Arc<Mutex<Option<Vec<u8>>>> = Arc::new(Mutex::new(None));
    let spec_for_queries = current_spec.clone();
    let spec_key = keys.spec();
    let _queryable = session
        .declare_queryable(keys.spec())
        .callback(move |q| {
            let bytes = spec_for_queries.lock().ok().and_then(|g| g.clone());
            if let Some(bytes) = bytes
                && let Err(e) = q.reply(spec_key.as_str(), bytes).wait()
            {
                tracing::warn!(error = %e, "cannot answer spec query");
            }
        })
        .wait()
        .map_err(zerr)?;

    // The measurements of the episode in progress, for controllers that join mid-episode.
    let history: Arc<Mutex<v1::History>> = Arc::new(Mutex::new(v1::History::default()));
    let history_for_queries = history.clone();
    let history_key = keys.history();
    let _history_queryable = session
        .declare_queryable(keys.history())
        .callback(move |q| {
            let bytes = history_for_queries.lock().ok().map(|h| h.encode_to_vec());
            if let Some(bytes) = bytes
                && let Err(e) = q.reply(history_key.as_str(), bytes).wait()
            {
                tracing::warn!(error = %e, "cannot answer history query");
            }
        })
        .wait()
        .map_err(zerr)?;

    let mut reports = Vec::with_capacity(specs.len());
    for spec in specs {
        let mut wire = episode_to_wire(spec);
        wire.run = keys.run().to_string();
        wire.episodes = specs.len() as u32;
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
        let bytes = wire.encode_to_vec();
        if let Ok(mut g) = current_spec.lock() {
            *g = Some(bytes.clone());
        }
        let mut tally = Tally::default();
        let mut sim = Simulator::new(spec.clone())?;
        if let Ok(mut h) = history.lock() {
            *h = v1::History {
                episode: spec.episode,
                measurements: Vec::with_capacity(spec.steps),
            };
        }
        // Announce until a controller says it is ready (a controller that starts late still
        // gets the spec; it can also query it).
        let deadline = Instant::now() + cfg.start_timeout;
        let mut ready = false;
        'wait: while Instant::now() < deadline {
            let now = transport::unix_ns();
            pub_spec.put(bytes.clone()).wait().map_err(zerr)?;
            log.write(&keys.spec(), v1::EpisodeSpec::FULL_NAME, &bytes, now, now);
            let resend = Instant::now() + Duration::from_millis(200);
            loop {
                let wait = resend
                    .min(deadline)
                    .saturating_duration_since(Instant::now());
                match rx.recv_timeout(wait) {
                    Ok(Inbound::Status(st)) => {
                        let active_now = active.lock().ok().and_then(|g| g.clone());
                        if st.run == keys.run()
                            && st.episode == spec.episode
                            && active_now.as_deref().map_or(st.active, |a| a == st.id)
                        {
                            if active_now.is_none()
                                && let Ok(mut g) = active.lock()
                            {
                                tracing::info!(controller = %st.id, "first ready controller becomes active");
                                *g = Some(st.id.clone());
                            }
                            ready = true;
                            break 'wait;
                        }
                    }
                    Ok(Inbound::Control {
                        payload,
                        received_ns,
                        sent_ns,
                        ..
                    }) => {
                        log.write(
                            &keys.control(),
                            v1::Control::FULL_NAME,
                            &payload,
                            received_ns,
                            sent_ns.unwrap_or(received_ns),
                        );
                        tracing::debug!("control before the episode started ignored");
                    }
                    Err(RecvTimeoutError::Timeout) => break,
                    Err(RecvTimeoutError::Disconnected) => break 'wait,
                }
            }
        }
        if !ready {
            return Err(SimError::NoController {
                run: keys.run().to_string(),
                episode: spec.episode,
                seconds: cfg.start_timeout.as_secs_f64(),
            });
        }
        let report = run_episode(
            &mut sim, cfg, &rx, &active, &log, &mut tally, &pub_meas, &pub_truth, &history,
        )?;
        let outcome = v1::Outcome {
            episode: spec.episode,
            steps: spec.steps as u32,
            final_fidelity: *report.0.last().unwrap_or(&f64::NAN),
            final_energy: sim.truth().energy,
            late: tally.late,
            missing: tally.missing,
            rejected: tally.rejections.values().sum(),
            rejections: tally
                .rejections
                .iter()
                .map(|(r, n)| v1::Rejection {
                    reason: r.name().into(),
                    count: *n,
                })
                .collect(),
        };
        let latencies_us = tally.latencies_us.clone();
        let stats = loop_stats(spec.episode, &mut tally.latencies_us);
        for (key, schema, payload, p) in [
            (
                keys.outcome(),
                v1::Outcome::FULL_NAME,
                outcome.encode_to_vec(),
                &pub_outcome,
            ),
            (
                keys.stats(),
                v1::LoopStats::FULL_NAME,
                stats.encode_to_vec(),
                &pub_stats,
            ),
        ] {
            let now = transport::unix_ns();
            p.put(payload.clone()).wait().map_err(zerr)?;
            log.write(&key, schema, &payload, now, now);
        }
        tracing::debug!(
            episode = spec.episode,
            fidelity = outcome.final_fidelity,
            missing = outcome.missing,
            rejected = outcome.rejected,
            "episode done"
        );
        reports.push(EpisodeReport {
            outcome,
            stats,
            fidelity: report.0,
            applied: report.1,
            dr: report.2,
            latencies_us,
        });
    }
    Ok(reports)
}

/// Serves several runs at once on one session, one thread per run: run `i` is configured by
/// `runs[i]` and serves `specs[i]`. Returns each run's result, in order.
pub fn serve_runs(
    session: &Session,
    runs: &[SimConfig],
    specs: &[Vec<EpisodeSpec>],
    log: Option<SharedLog>,
) -> Vec<Result<Vec<EpisodeReport>>> {
    std::thread::scope(|scope| {
        let handles: Vec<_> = runs
            .iter()
            .zip(specs)
            .map(|(cfg, specs)| {
                let log = log.clone();
                scope.spawn(move || serve(session, cfg, specs, log))
            })
            .collect();
        handles
            .into_iter()
            .map(|h| {
                h.join()
                    .unwrap_or_else(|_| Err(SimError::Zenoh("a run's thread panicked".into())))
            })
            .collect()
    })
}

type Trace = (Vec<f64>, Vec<f64>, Vec<Vec<f64>>);

#[allow(clippy::too_many_arguments)]
fn run_episode(
    sim: &mut Simulator,
    cfg: &SimConfig,
    rx: &Receiver<Inbound>,
    active: &Arc<Mutex<Option<String>>>,
    log: &OwnLog,
    tally: &mut Tally,
    pub_meas: &zenoh::pubsub::Publisher<'_>,
    pub_truth: &zenoh::pubsub::Publisher<'_>,
    history: &Mutex<v1::History>,
) -> Result<Trace> {
    let spec = sim.spec().clone();
    let keys = &cfg.keys;
    let (meas_key, truth_key, control_key) = (keys.measurement(), keys.truth(), keys.control());
    let mut lambda = spec.initial_control;
    let mut last_answered: Option<u64> = None;
    let mut trace: Trace = (
        Vec::with_capacity(spec.steps),
        Vec::with_capacity(spec.steps),
        Vec::with_capacity(spec.steps),
    );
    let start = Instant::now();
    for k in 0..spec.steps as u64 {
        let Some(dr) = sim.advance(lambda)? else {
            break;
        };
        let dr = dr.to_vec();
        let t = (k + 1) as f64 * spec.dt;
        if let ClockMode::Realtime { period } = cfg.clock {
            std::thread::sleep(
                (start + period * (k as u32 + 1)).saturating_duration_since(Instant::now()),
            );
        }
        let measurement = v1::Measurement {
            episode: spec.episode,
            step: k,
            t,
            dr: dr.clone(),
            applied: Some(lambda),
        };
        let meas = measurement.encode_to_vec();
        // In the history before it goes out: a controller that sees it and asks finds it.
        if let Ok(mut h) = history.lock() {
            h.measurements.push(measurement);
        }
        let now = transport::unix_ns();
        let sent = Instant::now();
        pub_meas
            .put(meas.clone())
            .attachment(transport::timing_attachment(0))
            .wait()
            .map_err(zerr)?;
        log.write(&meas_key, v1::Measurement::FULL_NAME, &meas, now, now);
        let truth = sim.truth();
        let truth_msg = v1::Truth {
            episode: spec.episode,
            step: k,
            t,
            fidelity: truth.fidelity,
            energy: truth.energy,
            bloch: Some(v1::BlochVector {
                x: truth.bloch[0],
                y: truth.bloch[1],
                z: truth.bloch[2],
            }),
            purity: truth.purity,
            lambda,
        }
        .encode_to_vec();
        pub_truth.put(truth_msg.clone()).wait().map_err(zerr)?;
        log.write(&truth_key, v1::Truth::FULL_NAME, &truth_msg, now, now);
        trace.0.push(truth.fidelity);
        trace.1.push(lambda);
        trace.2.push(dr);
        let deadline = match cfg.clock {
            ClockMode::Lockstep { timeout } => sent + timeout,
            ClockMode::Realtime { period } => start + period * (k as u32 + 2),
        };
        let mut answered = false;
        while !answered {
            let wait = deadline.saturating_duration_since(Instant::now());
            let msg = match rx.recv_timeout(wait) {
                Ok(m) => m,
                Err(RecvTimeoutError::Timeout) => break,
                Err(RecvTimeoutError::Disconnected) => {
                    return Err(SimError::Zenoh("control subscriber closed".into()));
                }
            };
            let Inbound::Control {
                payload,
                sent_ns,
                received,
                received_ns,
            } = msg
            else {
                continue;
            };
            log.write(
                &control_key,
                v1::Control::FULL_NAME,
                &payload,
                received_ns,
                sent_ns.unwrap_or(received_ns),
            );
            let active_now = active.lock().ok().and_then(|g| g.clone());
            let check = ControlCheck {
                episode: spec.episode,
                step: k,
                spec: &spec,
                active: active_now.as_deref(),
            };
            match check.check(&payload) {
                Ok((value, _)) => {
                    lambda = value;
                    answered = true;
                    last_answered = Some(k);
                    tally
                        .latencies_us
                        .push(received.duration_since(sent).as_secs_f64() * 1e6);
                }
                Err(Rejection::RepeatedStep) if matches!(cfg.clock, ClockMode::Realtime { .. }) => {
                    // Realtime: a control that missed its interval is applied now, late.
                    match late_control(&payload, &check, last_answered) {
                        Some((step, value)) => {
                            lambda = value;
                            last_answered = Some(step);
                            tally.late += 1;
                            tracing::debug!(step, now = k, "late control applied");
                        }
                        None => tally.reject(Rejection::RepeatedStep, k),
                    }
                }
                Err(why) => tally.reject(why, k),
            }
        }
        if !answered {
            tally.missing += 1;
            tracing::warn!(step = k, "no control in time; fallback applied");
            lambda = match cfg.fallback {
                Fallback::Hold => lambda,
                Fallback::Zero => spec.clip(0.0),
            };
        }
    }
    Ok(trace)
}

/// In realtime mode, a valid control for an earlier step that has not been superseded.
fn late_control(
    payload: &[u8],
    now: &ControlCheck<'_>,
    last_answered: Option<u64>,
) -> Option<(u64, f64)> {
    let step = v1::Control::decode_bytes(payload).ok()?.step;
    if last_answered.is_some_and(|a| step <= a) {
        return None;
    }
    let earlier = ControlCheck { step, ..*now };
    earlier.check(payload).ok().map(|(value, _)| (step, value))
}

fn loop_stats(episode: u64, latencies: &mut [f64]) -> v1::LoopStats {
    latencies.sort_by(f64::total_cmp);
    let n = latencies.len();
    let pct = |p: f64| {
        if n == 0 {
            0.0
        } else {
            latencies[((p * (n - 1) as f64).round() as usize).min(n - 1)]
        }
    };
    v1::LoopStats {
        episode,
        samples: n as u32,
        latency_mean_us: if n == 0 {
            0.0
        } else {
            latencies.iter().sum::<f64>() / n as f64
        },
        latency_p50_us: pct(0.5),
        latency_p99_us: pct(0.99),
        latency_max_us: latencies.last().copied().unwrap_or(0.0),
    }
}
