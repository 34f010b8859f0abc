//! The controller node: a thin Zenoh adapter around one [`Policy`].
//!
//! Receive -> decode -> act -> encode -> publish, in the subscriber callback (the fastest path
//! measured on this stack). On each new episode spec the policy is reset and the node announces
//! itself ready on `<prefix>/controller/<id>`; the simulator starts the episode when it hears
//! that. A standby node (`shadow`) publishes on `<prefix>/run/<run>/shadow/<id>` instead and
//! follows the applied controls of the active controller.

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
    /// Publish on the shadow key (standby) instead of the control key.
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
    /// Controls published.
    pub controls: u64,
    /// Measurements ignored (unknown episode, out of order, malformed).
    pub ignored: u64,
    /// Policy errors (the simulator applies its fallback).
    pub policy_errors: u64,
    /// Wall time of `act` calls, in nanoseconds, one per control.
    pub compute_ns: Vec<u64>,
}

struct Episode {
    spec: EpisodeSpec,
    episode: u64,
    next_step: u64,
    applied: f64,
}

struct State {
    policy: Box<dyn Policy>,
    episode: Option<Episode>,
    report: NodeReport,
    last_activity: Instant,
}

enum Event {
    EpisodeDone,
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

/// Serves `policy` for run `cfg.keys` until `cfg.episodes` are done or `cfg.idle` passes with
/// no traffic. Records its own traffic into `log` when given.
pub fn serve(
    session: &Session,
    cfg: &ControllerConfig,
    policy: Box<dyn Policy>,
    log: Option<SharedLog>,
) -> Result<NodeReport, NodeError> {
    let keys = cfg.keys.clone();
    let out_key = if cfg.shadow {
        keys.shadow(&cfg.id)
    } else {
        keys.control()
    };
    let status_key = controller_status(keys.prefix(), &cfg.id);
    let control_pub = session
        .declare_publisher(out_key.clone())
        .congestion_control(CongestionControl::Block)
        .express(true)
        .wait()
        .map_err(zerr)?;
    let status_pub = session
        .declare_publisher(status_key.clone())
        .congestion_control(CongestionControl::Block)
        .wait()
        .map_err(zerr)?;
    let state = Arc::new(Mutex::new(State {
        policy,
        episode: None,
        report: NodeReport::default(),
        last_activity: Instant::now(),
    }));
    let (tx, rx) = channel::<Event>();

    let on_spec = {
        let (state, log, status_key, id, run) = (
            state.clone(),
            log.clone(),
            status_key.clone(),
            cfg.id.clone(),
            keys.run().to_string(),
        );
        let shadow = cfg.shadow;
        move |payload: &[u8], topic: &str, status_pub: &zenoh::pubsub::Publisher<'_>| {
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
            });
            let status = v1::ControllerStatus {
                id: id.clone(),
                policy: st.policy.name().to_string(),
                run: run.clone(),
                active: !shadow,
                episode: wire.episode,
                step: 0,
            }
            .encode_to_vec();
            drop(st);
            if let Err(e) = status_pub.put(status.clone()).wait() {
                tracing::error!(error = %e, "cannot announce readiness");
            }
            record(
                &log,
                &status_key,
                v1::ControllerStatus::FULL_NAME,
                &status,
                now,
                now,
            );
        }
    };
    let on_spec = Arc::new(on_spec);
    let status_pub = Arc::new(status_pub);

    let spec_cb = {
        let (on_spec, status_pub) = (on_spec.clone(), status_pub.clone());
        move |s: zenoh::sample::Sample| {
            on_spec(&s.payload().to_bytes(), s.key_expr().as_str(), &status_pub)
        }
    };
    let _spec_sub = session
        .declare_subscriber(keys.spec())
        .callback(spec_cb)
        .wait()
        .map_err(zerr)?;

    let meas_cb = {
        let (state, log, tx) = (state.clone(), log.clone(), tx.clone());
        let (id, out_key, target) = (cfg.id.clone(), out_key.clone(), cfg.episodes);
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
            let Ok(mut st) = state.lock() else { return };
            st.last_activity = Instant::now();
            let m = match v1::Measurement::decode_bytes(&payload) {
                Ok(m) => m,
                Err(e) => {
                    tracing::warn!(error = %e, "malformed measurement ignored");
                    st.report.ignored += 1;
                    return;
                }
            };
            let st = &mut *st;
            let Some(ep) = st
                .episode
                .as_mut()
                .filter(|e| e.episode == m.episode && e.next_step == m.step)
            else {
                tracing::debug!(
                    episode = m.episode,
                    step = m.step,
                    "measurement for no episode in progress ignored"
                );
                st.report.ignored += 1;
                return;
            };
            let started = Instant::now();
            let obs = Observation {
                step: m.step,
                dr: &m.dr,
                applied: ep.applied,
            };
            let lambda = match st.policy.act(&obs) {
                Ok(l) => l,
                Err(e) => {
                    tracing::error!(error = %e, step = m.step, "policy failed; the simulator will apply its fallback");
                    st.report.policy_errors += 1;
                    ep.next_step += 1;
                    return;
                }
            };
            let compute_ns = started.elapsed().as_nanos() as u64;
            ep.applied = lambda;
            ep.next_step += 1;
            let last = ep.next_step as usize >= ep.spec.steps;
            let control = v1::Control {
                episode: m.episode,
                step: m.step,
                lambda: vec![lambda],
                controller: id.clone(),
            }
            .encode_to_vec();
            let sent = transport::unix_ns();
            if let Err(e) = control_pub
                .put(control.clone())
                .attachment(transport::timing_attachment(compute_ns))
                .wait()
            {
                tracing::error!(error = %e, "cannot publish control");
            }
            record(&log, &out_key, v1::Control::FULL_NAME, &control, sent, sent);
            st.report.controls += 1;
            st.report.compute_ns.push(compute_ns);
            if last {
                st.report.episodes += 1;
                if target.is_some_and(|t| st.report.episodes >= t) {
                    let _ = tx.send(Event::EpisodeDone);
                }
            }
        }
    };
    let _meas_sub = session
        .declare_subscriber(keys.measurement())
        .callback(meas_cb)
        .wait()
        .map_err(zerr)?;

    // A spec published before this node started is fetched from the simulator's queryable.
    if let Ok(replies) = session
        .get(keys.spec())
        .timeout(Duration::from_millis(500))
        .wait()
    {
        while let Ok(reply) = replies.recv() {
            if let Ok(sample) = reply.result() {
                on_spec(
                    &sample.payload().to_bytes(),
                    sample.key_expr().as_str(),
                    &status_pub,
                );
            }
        }
    }

    loop {
        match rx.recv_timeout(Duration::from_millis(100)) {
            Ok(Event::EpisodeDone) => break,
            Err(_) => {
                let idle_for = state
                    .lock()
                    .map(|s| s.last_activity.elapsed())
                    .unwrap_or_default();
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
