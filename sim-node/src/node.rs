//! The simulator's episode loop over Zenoh: a thin adapter that moves bytes between Zenoh and
//! a [`protocol::SimSession`] and runs the physics.

use crate::{Result, SimError};
use messages::convert::episode_to_wire;
use messages::keys::RunKeys;
use messages::{Wire, v1};
use physics::{EpisodeSpec, Simulator};
use prost::Message;
use protocol::{ControlEvent, FallbackRule, SimSession, StatusEvent};
use recordings::SharedLog;
use std::sync::mpsc::{Receiver, RecvTimeoutError, Sender, channel};
use std::sync::{Arc, Mutex, MutexGuard};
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

impl SimConfig {
    /// How long the active controller may stay unready at an episode's start while another
    /// controller is ready, before that one takes over.
    fn hand_over_after(&self) -> Duration {
        (self.start_timeout / 2).min(Duration::from_secs(5))
    }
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
    /// The controller that was active at each step (whose control of that step was accepted).
    pub active: Vec<String>,
}

enum Inbound {
    Control {
        payload: Vec<u8>,
        sent_ns: Option<u64>,
        received: Instant,
        received_ns: u64,
    },
    /// A controller status was applied to the session (readiness may have changed).
    StatusSeen,
}

fn zerr(e: impl std::fmt::Display) -> SimError {
    SimError::Zenoh(e.to_string())
}

/// Writes into the node's own recording, if it has one.
#[derive(Clone)]
struct OwnLog(Option<SharedLog>);

impl OwnLog {
    fn write(&self, topic: &str, schema: &'static str, payload: &[u8], log_ns: u64, pub_ns: u64) {
        if let Some(log) = &self.0 {
            log.write_or_log(topic, schema, payload, log_ns, pub_ns);
        }
    }

    fn now(&self, topic: &str, schema: &'static str, payload: &[u8]) {
        let now = transport::unix_ns();
        self.write(topic, schema, payload, now, now);
    }
}

type Shared = Arc<Mutex<SimSession>>;

fn lock(session: &Shared) -> Result<MutexGuard<'_, SimSession>> {
    session
        .lock()
        .map_err(|_| SimError::Zenoh("simulator session lock poisoned".into()))
}

/// The Zenoh side of one run: publishers, subscriptions and queryables.
struct Wiring<'a> {
    spec: zenoh::pubsub::Publisher<'a>,
    measurement: zenoh::pubsub::Publisher<'a>,
    truth: zenoh::pubsub::Publisher<'a>,
    outcome: zenoh::pubsub::Publisher<'a>,
    stats: zenoh::pubsub::Publisher<'a>,
    active: zenoh::pubsub::Publisher<'a>,
    _handles: Vec<Box<dyn Send + 'a>>,
}

impl<'a> Wiring<'a> {
    fn declare(
        z: &'a Session,
        keys: &RunKeys,
        session: &Shared,
        history: &Arc<Mutex<v1::History>>,
        tx: Sender<Inbound>,
        log: &OwnLog,
    ) -> Result<Self> {
        let publisher = |key: String| {
            z.declare_publisher(key)
                .congestion_control(CongestionControl::Block)
                .express(true)
                .wait()
                .map_err(zerr)
        };
        let mut handles: Vec<Box<dyn Send + 'a>> = Vec::new();
        let control_tx = tx.clone();
        handles.push(Box::new(
            z.declare_subscriber(keys.control())
                .callback(move |s| {
                    let _ = control_tx.send(Inbound::Control {
                        payload: s.payload().to_bytes().into_owned(),
                        sent_ns: transport::read_timing(&s).map(|t| t.sent_unix_ns),
                        received: Instant::now(),
                        received_ns: transport::unix_ns(),
                    });
                })
                .wait()
                .map_err(zerr)?,
        ));
        let (status_log, status_session) = (log.clone(), session.clone());
        handles.push(Box::new(
            z.declare_subscriber(format!("{}/controller/*", keys.prefix()))
                .callback(move |s| {
                    let payload = s.payload().to_bytes();
                    status_log.now(
                        s.key_expr().as_str(),
                        v1::ControllerStatus::FULL_NAME,
                        &payload,
                    );
                    // Applied at once (a swap request may follow right after), then the loop
                    // is woken to check whether the episode can start.
                    if let Ok(mut session) = status_session.lock() {
                        report_status(session.on_status(&payload));
                    }
                    let _ = tx.send(Inbound::StatusSeen);
                })
                .wait()
                .map_err(zerr)?,
        ));
        let (spec_session, spec_key) = (session.clone(), keys.spec());
        handles.push(Box::new(
            z.declare_queryable(keys.spec())
                .callback(move |q| {
                    let bytes = spec_session.lock().ok().map(|s| s.spec_bytes().to_vec());
                    if let Some(bytes) = bytes.filter(|b| !b.is_empty())
                        && let Err(e) = q.reply(spec_key.as_str(), bytes).wait()
                    {
                        tracing::warn!(error = %e, "cannot answer spec query");
                    }
                })
                .wait()
                .map_err(zerr)?,
        ));
        let (history_for_queries, history_key) = (history.clone(), keys.history());
        handles.push(Box::new(
            z.declare_queryable(keys.history())
                .callback(move |q| {
                    let bytes = history_for_queries.lock().ok().map(|h| h.encode_to_vec());
                    if let Some(bytes) = bytes
                        && let Err(e) = q.reply(history_key.as_str(), bytes).wait()
                    {
                        tracing::warn!(error = %e, "cannot answer history query");
                    }
                })
                .wait()
                .map_err(zerr)?,
        ));
        let (swap_session, swap_key, swap_log) = (session.clone(), keys.swap(), log.clone());
        handles.push(Box::new(
            z.declare_queryable(keys.swap())
                .callback(move |q| {
                    let request = q.payload().map(|p| p.to_bytes().into_owned()).unwrap_or_default();
                    swap_log.now(&swap_key, v1::SwapRequest::FULL_NAME, &request);
                    let Ok(mut s) = swap_session.lock() else { return };
                    let reply = s.on_swap(&request);
                    drop(s);
                    if reply.accepted {
                        tracing::info!(controller = %reply.active, episode = reply.episode, step = reply.step, "swap accepted");
                    } else {
                        tracing::warn!(reason = %reply.reason, "swap refused");
                    }
                    let bytes = reply.encode_to_vec();
                    swap_log.now(&format!("{swap_key}/reply"), v1::SwapReply::FULL_NAME, &bytes);
                    if let Err(e) = q.reply(swap_key.as_str(), bytes).wait() {
                        tracing::warn!(error = %e, "cannot answer swap request");
                    }
                })
                .wait()
                .map_err(zerr)?,
        ));
        Ok(Self {
            spec: publisher(keys.spec())?,
            measurement: publisher(keys.measurement())?,
            truth: publisher(keys.truth())?,
            outcome: publisher(keys.outcome())?,
            stats: publisher(keys.stats())?,
            active: publisher(keys.active())?,
            _handles: handles,
        })
    }
}

/// Serves `specs` one after another as run `cfg.keys`, recording its own traffic into `log`
/// when given. Returns one report per episode.
pub fn serve(
    z: &Session,
    cfg: &SimConfig,
    specs: &[EpisodeSpec],
    log: Option<SharedLog>,
) -> Result<Vec<EpisodeReport>> {
    let keys = &cfg.keys;
    let log = OwnLog(log);
    let fallback = match cfg.fallback {
        Fallback::Hold => FallbackRule::Hold,
        Fallback::Zero => FallbackRule::Zero,
    };
    let realtime = matches!(cfg.clock, ClockMode::Realtime { .. });
    let session: Shared = Arc::new(Mutex::new(SimSession::new(
        keys.run(),
        cfg.controller.clone(),
        fallback,
        realtime,
    )));
    // The measurements of the episode in progress, for controllers that join mid-episode.
    let history: Arc<Mutex<v1::History>> = Arc::new(Mutex::new(v1::History::default()));
    let (tx, rx): (Sender<Inbound>, Receiver<Inbound>) = channel();
    let wiring = Wiring::declare(z, keys, &session, &history, tx, &log)?;

    let mut reports = Vec::with_capacity(specs.len());
    for spec in specs {
        let bytes = wire_spec(spec, cfg, specs.len()).encode_to_vec();
        lock(&session)?.begin(spec.clone(), bytes.clone());
        if let Ok(mut h) = history.lock() {
            *h = v1::History {
                episode: spec.episode,
                measurements: Vec::new(),
            };
        }
        wait_until_ready(cfg, &session, &rx, &wiring, &log, &bytes)?;
        let mut sim = Simulator::new(spec.clone())?;
        let (trace, latencies_us) =
            run_episode(&mut sim, cfg, &rx, &session, &log, &wiring, &history)?;
        let outcome = lock(&session)?.finish(
            trace.fidelity.last().copied().unwrap_or(f64::NAN),
            sim.truth().energy,
        );
        let stats = loop_stats(spec.episode, &latencies_us);
        for (key, schema, payload, p) in [
            (
                keys.outcome(),
                v1::Outcome::FULL_NAME,
                outcome.encode_to_vec(),
                &wiring.outcome,
            ),
            (
                keys.stats(),
                v1::LoopStats::FULL_NAME,
                stats.encode_to_vec(),
                &wiring.stats,
            ),
        ] {
            p.put(payload.clone()).wait().map_err(zerr)?;
            log.now(&key, schema, &payload);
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
            fidelity: trace.fidelity,
            applied: trace.applied,
            dr: trace.dr,
            latencies_us,
            active: trace.active,
        });
    }
    Ok(reports)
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

/// Logs what a controller status meant.
fn report_status(event: StatusEvent) {
    match event {
        StatusEvent::Ready {
            id,
            became_active: true,
        } => {
            tracing::info!(controller = %id, "first ready controller becomes active");
        }
        StatusEvent::WrongSpec { id } => tracing::warn!(
            controller = %id,
            "controller is ready for another spec of this episode (a second sender of specs?)"
        ),
        StatusEvent::Malformed => tracing::warn!("malformed controller status ignored"),
        StatusEvent::Ready { .. } | StatusEvent::Ignored => {}
    }
}

/// Starts the episode if the active controller is ready, after handing the run to a ready
/// controller once `hand_over_at` has passed; whether it started.
fn try_start(session: &Shared, hand_over_at: Instant) -> Result<bool> {
    let mut s = lock(session)?;
    if Instant::now() >= hand_over_at
        && let Some(id) = s.hand_over()
    {
        tracing::warn!(controller = %id, "the active controller is not ready; a ready controller takes over");
    }
    let start = s.can_start();
    if start {
        s.start();
    }
    Ok(start)
}

/// Announces the spec (every 200 ms) until the active controller is ready for it; hands the
/// run over to another ready controller when the active one stays away.
fn wait_until_ready(
    cfg: &SimConfig,
    session: &Shared,
    rx: &Receiver<Inbound>,
    wiring: &Wiring<'_>,
    log: &OwnLog,
    bytes: &[u8],
) -> Result<()> {
    let keys = &cfg.keys;
    let started = Instant::now();
    let deadline = started + cfg.start_timeout;
    let hand_over_at = started + cfg.hand_over_after();
    while Instant::now() < deadline {
        wiring.spec.put(bytes.to_vec()).wait().map_err(zerr)?;
        log.now(&keys.spec(), v1::EpisodeSpec::FULL_NAME, bytes);
        let resend = Instant::now() + Duration::from_millis(200);
        loop {
            let wait = resend
                .min(deadline)
                .saturating_duration_since(Instant::now());
            match rx.recv_timeout(wait) {
                Ok(Inbound::StatusSeen) => {
                    if try_start(session, hand_over_at)? {
                        return Ok(());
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
                Err(RecvTimeoutError::Disconnected) => {
                    return Err(SimError::Zenoh("subscriptions closed".into()));
                }
            }
        }
        if try_start(session, hand_over_at)? {
            return Ok(());
        }
    }
    let s = lock(session)?;
    Err(SimError::NoController {
        run: keys.run().to_string(),
        episode: s.spec().map_or(0, |sp| sp.episode),
        seconds: cfg.start_timeout.as_secs_f64(),
    })
}

/// What the loop keeps of an episode.
#[derive(Default)]
struct Trace {
    fidelity: Vec<f64>,
    applied: Vec<f64>,
    dr: Vec<Vec<f64>>,
    active: Vec<String>,
}

fn run_episode(
    sim: &mut Simulator,
    cfg: &SimConfig,
    rx: &Receiver<Inbound>,
    session: &Shared,
    log: &OwnLog,
    wiring: &Wiring<'_>,
    history: &Mutex<v1::History>,
) -> Result<(Trace, Vec<f64>)> {
    let spec = sim.spec().clone();
    let keys = &cfg.keys;
    let (meas_key, truth_key, control_key) = (keys.measurement(), keys.truth(), keys.control());
    let mut lambda = spec.initial_control;
    let mut trace = Trace::default();
    let mut latencies_us = Vec::new();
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
        let (measurement, announce) = lock(session)?.measurement(k, t, dr.clone(), lambda);
        if let Some(active) = announce {
            let bytes = active.encode_to_vec();
            wiring.active.put(bytes.clone()).wait().map_err(zerr)?;
            log.now(&keys.active(), v1::Active::FULL_NAME, &bytes);
            tracing::info!(controller = %active.controller, step = k, "active controller changed");
        }
        trace.active.push(measurement.active.clone());
        let meas = measurement.encode_to_vec();
        // In the history before it goes out: a controller that sees it and asks finds it.
        if let Ok(mut h) = history.lock() {
            h.measurements.push(measurement);
        }
        let now = transport::unix_ns();
        let sent = Instant::now();
        wiring
            .measurement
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
        wiring.truth.put(truth_msg.clone()).wait().map_err(zerr)?;
        log.write(&truth_key, v1::Truth::FULL_NAME, &truth_msg, now, now);
        trace.fidelity.push(truth.fidelity);
        trace.applied.push(lambda);
        trace.dr.push(dr);
        let deadline = match cfg.clock {
            ClockMode::Lockstep { timeout } => sent + timeout,
            ClockMode::Realtime { period } => start + period * (k as u32 + 2),
        };
        loop {
            let wait = deadline.saturating_duration_since(Instant::now());
            let msg = match rx.recv_timeout(wait) {
                Ok(m) => m,
                Err(RecvTimeoutError::Timeout) => break,
                Err(RecvTimeoutError::Disconnected) => {
                    return Err(SimError::Zenoh("control subscriber closed".into()));
                }
            };
            let (payload, sent_ns, received, received_ns) = match msg {
                Inbound::Control {
                    payload,
                    sent_ns,
                    received,
                    received_ns,
                } => (payload, sent_ns, received, received_ns),
                Inbound::StatusSeen => continue,
            };
            log.write(
                &control_key,
                v1::Control::FULL_NAME,
                &payload,
                received_ns,
                sent_ns.unwrap_or(received_ns),
            );
            match lock(session)?.on_control(&payload) {
                ControlEvent::Accepted { lambda: value, .. } => {
                    lambda = value;
                    latencies_us.push(received.duration_since(sent).as_secs_f64() * 1e6);
                    break;
                }
                ControlEvent::Late {
                    step,
                    lambda: value,
                } => {
                    lambda = value;
                    tracing::debug!(step, now = k, "late control applied");
                }
                ControlEvent::Rejected(why) => {
                    tracing::warn!(reason = why.name(), step = k, "control rejected");
                }
                ControlEvent::OutsideEpisode => {}
            }
        }
        let mut s = lock(session)?;
        if !s.answered() {
            lambda = s.missing();
            tracing::warn!(step = k, "no control in time; fallback applied");
        }
    }
    Ok((trace, latencies_us))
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
