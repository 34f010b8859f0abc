//! The controller node: a thin Zenoh adapter around one [`Policy`].
//!
//! Receive -> decode -> act -> encode -> publish, in the subscriber callback (the fastest path
//! measured on this stack). On each new episode spec the policy is reset and the node announces
//! itself ready on `<prefix>/controller/<id>`; the simulator starts the episode when the active
//! controller is ready.
//!
//! Roles: the active controller publishes on `<prefix>/run/<run>/control`; a standby controller
//! runs the same loop but publishes on `<prefix>/run/<run>/shadow/<id>`, for live comparison.
//! Both feed their filters the control the simulator actually applied (`Measurement.applied`),
//! so a standby follows the active controller's actions. An `Active` message on
//! `<prefix>/run/<run>/active` naming this id makes it active (it re-sends its control for the
//! step in progress, so the swap loses no step); naming another id makes it standby.

use crate::{Observation, Policy};
use messages::convert::episode_from_wire;
use messages::keys::{RunKeys, controller_status};
use messages::{Wire, v1};
use physics::EpisodeSpec;
use prost::Message;
use recordings::SharedLog;
use std::sync::mpsc::channel;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use zenoh::qos::CongestionControl;
use zenoh::{Session, Wait};

/// Configuration of a controller node.
#[derive(Clone, Debug)]
pub struct ControllerConfig {
    /// The run's keys.
    pub keys: RunKeys,
    /// This controller's id (its name in `Control.controller` and `Active`).
    pub id: String,
    /// Start as a standby (shadow) controller instead of the active one.
    pub shadow: bool,
    /// Stop after this many episodes (`None`: serve until the process ends or `idle` passes).
    pub episodes: Option<u64>,
    /// Stop when no message arrived for this long.
    pub idle: Option<Duration>,
}

/// Errors of the controller node.
#[derive(Debug, thiserror::Error)]
pub enum NodeError {
    /// Zenoh failed.
    #[error("zenoh: {0}")]
    Zenoh(String),
}

fn zerr(e: impl std::fmt::Display) -> NodeError {
    NodeError::Zenoh(e.to_string())
}

/// What a controller node did.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct NodeReport {
    /// Episodes completed (final step answered).
    pub episodes: u64,
    /// Controls published on the control key (as the active controller).
    pub controls: u64,
    /// Controls published on the shadow key (as a standby).
    pub shadow_controls: u64,
    /// Measurements ignored (unknown episode, out of order, malformed).
    pub ignored: u64,
    /// Policy errors (the simulator applies its fallback).
    pub policy_errors: u64,
    /// Role changes received on the active key.
    pub role_changes: u64,
    /// Steps fed to the policy from the simulator's history (joining or restarting
    /// mid-episode), without publishing their controls.
    pub caught_up: u64,
    /// Wall time of `act` calls, in nanoseconds, one per control.
    pub compute_ns: Vec<u64>,
}

struct Episode {
    spec: EpisodeSpec,
    episode: u64,
    next_step: u64,
    applied: f64,
    /// The encoded control of the last step answered, re-sent on becoming active.
    last_control: Option<Vec<u8>>,
}

struct State {
    policy: Box<dyn Policy>,
    episode: Option<Episode>,
    report: NodeReport,
    last_activity: Instant,
    active: bool,
    /// A measurement named an episode other than the one being served.
    unknown_episode: bool,
    /// A measurement skipped steps of the episode being served: fetch the history.
    behind: bool,
}

struct Publishers<'a> {
    control: zenoh::pubsub::Publisher<'a>,
    shadow: zenoh::pubsub::Publisher<'a>,
    status: zenoh::pubsub::Publisher<'a>,
    control_key: String,
    shadow_key: String,
    status_key: String,
}

fn record(
    log: &Option<SharedLog>,
    topic: &str,
    schema: &'static str,
    payload: &[u8],
    log_ns: u64,
    publish_ns: u64,
) {
    if let Some(log) = log {
        log.write_or_log(topic, schema, payload, log_ns, publish_ns);
    }
}

fn announce(st: &State, id: &str, run: &str, pubs: &Publishers<'_>, log: &Option<SharedLog>) {
    let Some(ep) = &st.episode else { return };
    let status = v1::ControllerStatus {
        id: id.to_string(),
        policy: st.policy.name().to_string(),
        run: run.to_string(),
        active: st.active,
        episode: ep.episode,
        step: ep.next_step,
    }
    .encode_to_vec();
    if let Err(e) = pubs.status.put(status.clone()).wait() {
        tracing::error!(error = %e, "cannot publish status");
    }
    let now = transport::unix_ns();
    record(
        log,
        &pubs.status_key,
        v1::ControllerStatus::FULL_NAME,
        &status,
        now,
        now,
    );
}

/// Why the node's main loop wakes up.
enum Wake {
    /// The episodes asked for are done.
    Done,
    /// A measurement skipped steps: fetch the history.
    Behind,
}

/// What [`step`] needs besides the state.
struct StepContext<'a> {
    pubs: Arc<Publishers<'a>>,
    id: String,
    log: Option<SharedLog>,
    target: Option<u64>,
    tx: std::sync::mpsc::Sender<Wake>,
}

/// Feeds `m`, the next measurement of the episode in progress, to the policy and publishes the
/// control (on the control or the shadow key, by role) when `publish`; counts a finished
/// episode.
fn step(st: &mut State, m: &v1::Measurement, publish: bool, ctx: &StepContext<'_>) {
    let Some(ep) = st.episode.as_mut() else {
        return;
    };
    let applied = m.applied.unwrap_or(ep.applied);
    let started = Instant::now();
    let result = st.policy.act(&Observation {
        step: m.step,
        dr: &m.dr,
        applied,
    });
    let compute_ns = started.elapsed().as_nanos() as u64;
    ep.next_step += 1;
    let last = ep.next_step as usize >= ep.spec.steps;
    match result {
        Ok(lambda) => {
            ep.applied = lambda;
            let control = v1::Control {
                episode: m.episode,
                step: m.step,
                lambda: vec![lambda],
                controller: ctx.id.clone(),
            }
            .encode_to_vec();
            if publish {
                let pubs = &ctx.pubs;
                let (publisher, key) = if st.active {
                    (&pubs.control, &pubs.control_key)
                } else {
                    (&pubs.shadow, &pubs.shadow_key)
                };
                let sent = transport::unix_ns();
                if let Err(e) = publisher
                    .put(control.clone())
                    .attachment(transport::timing_attachment(compute_ns))
                    .wait()
                {
                    tracing::error!(error = %e, "cannot publish control");
                }
                record(&ctx.log, key, v1::Control::FULL_NAME, &control, sent, sent);
                if st.active {
                    st.report.controls += 1;
                } else {
                    st.report.shadow_controls += 1;
                }
                st.report.compute_ns.push(compute_ns);
            } else {
                st.report.caught_up += 1;
            }
            ep.last_control = Some(control);
        }
        Err(e) => {
            tracing::error!(error = %e, step = m.step, "policy failed; the simulator will apply its fallback");
            st.report.policy_errors += 1;
        }
    }
    if last {
        st.report.episodes += 1;
        if ctx.target.is_some_and(|t| st.report.episodes >= t) {
            let _ = ctx.tx.send(Wake::Done);
        }
    }
}

/// Serves `policy` for run `cfg.keys` until `cfg.episodes` are done or `cfg.idle` passes with
/// no traffic. Records its own traffic into `log` when given.
pub fn serve(
    session: &Session,
    cfg: &ControllerConfig,
    policy: Box<dyn Policy>,
    log: Option<SharedLog>,
) -> Result<NodeReport, NodeError> {
    let keys = cfg.keys.clone();
    let publisher = |key: &str| {
        session
            .declare_publisher(key.to_string())
            .congestion_control(CongestionControl::Block)
            .express(true)
            .wait()
            .map_err(zerr)
    };
    let (control_key, shadow_key, status_key) = (
        keys.control(),
        keys.shadow(&cfg.id),
        controller_status(keys.prefix(), &cfg.id),
    );
    let pubs = Arc::new(Publishers {
        control: publisher(&control_key)?,
        shadow: publisher(&shadow_key)?,
        status: publisher(&status_key)?,
        control_key,
        shadow_key,
        status_key,
    });
    let state = Arc::new(Mutex::new(State {
        policy,
        episode: None,
        report: NodeReport::default(),
        last_activity: Instant::now(),
        active: !cfg.shadow,
        unknown_episode: false,
        behind: false,
    }));
    let (tx, rx) = channel::<Wake>();
    let (id, run) = (cfg.id.clone(), keys.run().to_string());

    let on_spec = {
        let (state, log, pubs, id, run) = (
            state.clone(),
            log.clone(),
            pubs.clone(),
            id.clone(),
            run.clone(),
        );
        move |payload: &[u8], topic: &str| {
            let now = transport::unix_ns();
            let wire = match v1::EpisodeSpec::decode_bytes(payload) {
                Ok(w) => w,
                Err(e) => {
                    tracing::warn!(error = %e, "malformed spec ignored");
                    return;
                }
            };
            let Ok(mut st) = state.lock() else { return };
            st.last_activity = Instant::now();
            if wire.run != run
                || st
                    .episode
                    .as_ref()
                    .is_some_and(|e| e.episode == wire.episode)
            {
                return;
            }
            record(&log, topic, v1::EpisodeSpec::FULL_NAME, payload, now, now);
            let spec = match episode_from_wire(&wire) {
                Ok(s) => s,
                Err(e) => {
                    tracing::error!(error = %e, "invalid episode spec; not serving it");
                    return;
                }
            };
            if let Err(e) = st.policy.reset(&spec) {
                tracing::error!(error = %e, episode = wire.episode, "policy cannot serve this episode");
                st.report.policy_errors += 1;
                return;
            }
            tracing::debug!(
                episode = wire.episode,
                policy = st.policy.name(),
                "ready for episode"
            );
            st.episode = Some(Episode {
                applied: spec.initial_control,
                spec,
                episode: wire.episode,
                next_step: 0,
                last_control: None,
            });
            announce(&st, &id, &run, &pubs, &log);
        }
    };
    let on_spec = Arc::new(on_spec);
    let spec_cb = {
        let on_spec = on_spec.clone();
        move |s: zenoh::sample::Sample| on_spec(&s.payload().to_bytes(), s.key_expr().as_str())
    };

    let ctx = Arc::new(StepContext {
        pubs: pubs.clone(),
        id: id.clone(),
        log: log.clone(),
        target: cfg.episodes,
        tx: tx.clone(),
    });
    let meas_cb = {
        let (state, log, ctx) = (state.clone(), log.clone(), ctx.clone());
        move |s: zenoh::sample::Sample| {
            let received_ns = transport::unix_ns();
            let payload = s.payload().to_bytes();
            let sent_ns = transport::read_timing(&s).map_or(received_ns, |t| t.sent_unix_ns);
            record(
                &log,
                s.key_expr().as_str(),
                v1::Measurement::FULL_NAME,
                &payload,
                received_ns,
                sent_ns,
            );
            let Ok(mut guard) = state.lock() else { return };
            let st = &mut *guard;
            st.last_activity = Instant::now();
            let m = match v1::Measurement::decode_bytes(&payload) {
                Ok(m) => m,
                Err(e) => {
                    tracing::warn!(error = %e, "malformed measurement ignored");
                    st.report.ignored += 1;
                    return;
                }
            };
            if let Some(ep) = &st.episode
                && ep.episode == m.episode
                && m.step > ep.next_step
            {
                // Joined (or restarted) mid-episode: catch up from the simulator's history.
                tracing::debug!(
                    step = m.step,
                    next = ep.next_step,
                    "behind; fetching history"
                );
                st.behind = true;
                st.report.ignored += 1;
                let _ = ctx.tx.send(Wake::Behind);
                return;
            }
            if !st
                .episode
                .as_ref()
                .is_some_and(|e| e.episode == m.episode && e.next_step == m.step)
            {
                tracing::debug!(
                    episode = m.episode,
                    step = m.step,
                    "measurement for no episode in progress ignored"
                );
                st.unknown_episode |= st.episode.as_ref().is_none_or(|e| e.episode != m.episode);
                st.report.ignored += 1;
                return;
            }
            step(st, &m, true, &ctx);
        }
    };
    let _meas_sub = session
        .declare_subscriber(keys.measurement())
        .callback(meas_cb)
        .wait()
        .map_err(zerr)?;

    let active_cb = {
        let (state, log, pubs, id, run) = (
            state.clone(),
            log.clone(),
            pubs.clone(),
            id.clone(),
            run.clone(),
        );
        move |s: zenoh::sample::Sample| {
            let payload = s.payload().to_bytes();
            let Ok(a) = v1::Active::decode_bytes(&payload) else {
                tracing::warn!("malformed active message ignored");
                return;
            };
            let now = transport::unix_ns();
            record(
                &log,
                s.key_expr().as_str(),
                v1::Active::FULL_NAME,
                &payload,
                now,
                now,
            );
            let Ok(mut st) = state.lock() else { return };
            let active = a.controller == id;
            if active == st.active {
                return;
            }
            st.active = active;
            st.report.role_changes += 1;
            tracing::info!(%id, active, "role changed");
            if active
                && let Some(control) = st.episode.as_ref().and_then(|e| e.last_control.clone())
            {
                // The simulator may be waiting for this step's control from us now.
                if let Err(e) = pubs.control.put(control.clone()).wait() {
                    tracing::error!(error = %e, "cannot re-send control");
                }
                record(
                    &log,
                    &pubs.control_key,
                    v1::Control::FULL_NAME,
                    &control,
                    now,
                    now,
                );
            }
            announce(&st, &id, &run, &pubs, &log);
        }
    };
    let _active_sub = session
        .declare_subscriber(keys.active())
        .callback(active_cb)
        .wait()
        .map_err(zerr)?;
    // The spec subscription comes last: a spec makes this node announce itself ready, and the
    // simulator then publishes at once, so the measurement and active subscriptions must be
    // declared (and, on the same link, reach the simulator) before that announcement.
    let _spec_sub = session
        .declare_subscriber(keys.spec())
        .callback(spec_cb)
        .wait()
        .map_err(zerr)?;

    // A spec published before this node started (or missed while its subscriptions were
    // propagating) is fetched from the simulator's queryable, polled while no episode is known
    // or a measurement named an episode this node has not seen.
    let fetch_spec = || {
        if let Ok(replies) = session
            .get(keys.spec())
            .timeout(Duration::from_millis(200))
            .wait()
        {
            while let Ok(reply) = replies.recv() {
                if let Ok(sample) = reply.result() {
                    on_spec(&sample.payload().to_bytes(), sample.key_expr().as_str());
                }
            }
        }
    };
    // Steps missed while joining or restarting mid-episode are fed from the simulator's
    // history; only the newest step's control is published (the simulator waits for it).
    let catch_up = || {
        let Ok(replies) = session
            .get(keys.history())
            .timeout(Duration::from_millis(500))
            .wait()
        else {
            return;
        };
        while let Ok(reply) = replies.recv() {
            let Ok(sample) = reply.result() else { continue };
            let history = match v1::History::decode_bytes(&sample.payload().to_bytes()) {
                Ok(h) => h,
                Err(e) => {
                    tracing::warn!(error = %e, "malformed history ignored");
                    continue;
                }
            };
            let Ok(mut guard) = state.lock() else { return };
            let st = &mut *guard;
            if st
                .episode
                .as_ref()
                .is_none_or(|e| e.episode != history.episode)
            {
                continue;
            }
            let newest = history.measurements.last().map(|m| m.step);
            let mut fed = 0;
            for m in &history.measurements {
                let Some(next) = st.episode.as_ref().map(|e| e.next_step) else {
                    break;
                };
                if m.step < next {
                    continue;
                }
                if m.step > next {
                    tracing::warn!(
                        step = m.step,
                        next,
                        "history has a gap; waiting for the next measurement"
                    );
                    break;
                }
                step(st, m, Some(m.step) == newest, &ctx);
                fed += 1;
            }
            tracing::info!(
                steps = fed,
                episode = history.episode,
                "caught up from the simulator's history"
            );
        }
    };
    loop {
        let (needs_spec, behind, idle_for) = state
            .lock()
            .map(|mut s| {
                (
                    s.episode.is_none() || std::mem::take(&mut s.unknown_episode),
                    std::mem::take(&mut s.behind),
                    s.last_activity.elapsed(),
                )
            })
            .unwrap_or((false, false, Duration::ZERO));
        if needs_spec {
            fetch_spec();
        }
        if behind {
            catch_up();
            continue;
        }
        match rx.recv_timeout(Duration::from_millis(100)) {
            Ok(Wake::Done) => break,
            Ok(Wake::Behind) => continue,
            Err(_) => {
                if cfg.idle.is_some_and(|idle| idle_for > idle) {
                    tracing::info!(seconds = idle_for.as_secs_f64(), "idle; stopping");
                    break;
                }
            }
        }
    }
    let report = state.lock().map(|s| s.report.clone()).unwrap_or_default();
    Ok(report)
}

/// Serves several runs at once on one session, one thread and one policy per run: run `i` is
/// configured by `runs[i]` and served by `policies[i]`. Returns each run's report, in order.
pub fn serve_runs(
    session: &Session,
    runs: &[ControllerConfig],
    policies: Vec<Box<dyn Policy>>,
    log: Option<SharedLog>,
) -> Vec<Result<NodeReport, NodeError>> {
    std::thread::scope(|scope| {
        let handles: Vec<_> = runs
            .iter()
            .zip(policies)
            .map(|(cfg, policy)| {
                let log = log.clone();
                scope.spawn(move || serve(session, cfg, policy, log))
            })
            .collect();
        handles
            .into_iter()
            .map(|h| {
                h.join()
                    .unwrap_or_else(|_| Err(NodeError::Zenoh("a run's thread panicked".into())))
            })
            .collect()
    })
}
