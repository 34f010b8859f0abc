//! The Zenoh side of one simulator run: its publishers, the subscriptions that feed the
//! episode loop (controls, controller statuses) and the queryables (spec, history, swap).

use crate::{Result, SimError};
use messages::keys::RunKeys;
use messages::{Wire, v1};
use prost::Message;
use protocol::{SimSession, StatusEvent};
use recordings::OwnLog;
use std::sync::mpsc::Sender;
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::Instant;
use transport::Outlet;
use zenoh::query::Query;
use zenoh::{Session, Wait};

/// What the subscriptions hand to the episode loop.
pub(crate) enum Inbound {
    /// A control arrived.
    Control {
        /// Its bytes.
        payload: Vec<u8>,
        /// When the controller sent it, from its timing attachment.
        sent_ns: Option<u64>,
        /// When it arrived (for the round trip).
        received: Instant,
        /// When it arrived, since the Unix epoch.
        received_ns: u64,
    },
    /// A controller status was applied to the session (readiness may have changed).
    StatusSeen,
}

/// The protocol session, shared with the callbacks.
pub(crate) type Shared = Arc<Mutex<SimSession>>;

/// The measurements of the episode in progress, for controllers that join mid-episode.
pub(crate) type History = Arc<Mutex<v1::History>>;

/// Locks the session.
pub(crate) fn lock(session: &Shared) -> Result<MutexGuard<'_, SimSession>> {
    session
        .lock()
        .map_err(|_| SimError::Zenoh("simulator session lock poisoned".into()))
}

/// A Zenoh (or transport) failure as this crate's error.
pub(crate) fn zerr(e: impl std::fmt::Display) -> SimError {
    SimError::Zenoh(e.to_string())
}

/// The Zenoh side of one run: publishers, subscriptions and queryables.
pub(crate) struct Wiring {
    /// The episode spec.
    pub(crate) spec: Outlet,
    /// The measurements.
    pub(crate) measurement: Outlet,
    /// The true state.
    pub(crate) truth: Outlet,
    /// The episode's outcome.
    pub(crate) outcome: Outlet,
    /// The loop statistics.
    pub(crate) stats: Outlet,
    /// Changes of the active controller.
    pub(crate) active: Outlet,
    _handles: Vec<Box<dyn Send>>,
}

impl Wiring {
    /// Declares the run's subscriptions, queryables and publishers.
    pub(crate) fn declare(
        z: &Session,
        keys: &RunKeys,
        session: &Shared,
        history: &History,
        tx: Sender<Inbound>,
        log: &OwnLog,
    ) -> Result<Self> {
        let handles: Vec<Box<dyn Send>> = vec![
            Box::new(controls(z, keys, tx.clone())?),
            Box::new(statuses(z, keys, session.clone(), tx, log.clone())?),
            Box::new(spec_queryable(z, keys, session.clone())?),
            Box::new(history_queryable(z, keys, history.clone())?),
            Box::new(swap_queryable(z, keys, session.clone(), log.clone())?),
        ];
        let outlet = |key| Outlet::declare(z, key).map_err(zerr);
        Ok(Self {
            spec: outlet(keys.spec())?,
            measurement: outlet(keys.measurement())?,
            truth: outlet(keys.truth())?,
            outcome: outlet(keys.outcome())?,
            stats: outlet(keys.stats())?,
            active: outlet(keys.active())?,
            _handles: handles,
        })
    }
}

type Subscriber = zenoh::pubsub::Subscriber<()>;
type Queryable = zenoh::query::Queryable<()>;

/// Controls go to the loop as they come, with their timing.
fn controls(z: &Session, keys: &RunKeys, tx: Sender<Inbound>) -> Result<Subscriber> {
    z.declare_subscriber(keys.control())
        .callback(move |s| {
            let _ = tx.send(Inbound::Control {
                payload: s.payload().to_bytes().into_owned(),
                sent_ns: transport::read_timing(&s).map(|t| t.sent_unix_ns),
                received: Instant::now(),
                received_ns: transport::unix_ns(),
            });
        })
        .wait()
        .map_err(zerr)
}

/// Controller statuses are applied at once (a swap request may follow right after), then the
/// loop is woken to check whether the episode can start.
fn statuses(
    z: &Session,
    keys: &RunKeys,
    session: Shared,
    tx: Sender<Inbound>,
    log: OwnLog,
) -> Result<Subscriber> {
    z.declare_subscriber(format!("{}/controller/*", keys.prefix()))
        .callback(move |s| {
            let payload = s.payload().to_bytes();
            log.now(
                s.key_expr().as_str(),
                v1::ControllerStatus::FULL_NAME,
                &payload,
            );
            if let Ok(mut session) = session.lock() {
                report_status(session.on_status(&payload));
            }
            let _ = tx.send(Inbound::StatusSeen);
        })
        .wait()
        .map_err(zerr)
}

/// Answers spec queries with the spec of the episode in progress.
fn spec_queryable(z: &Session, keys: &RunKeys, session: Shared) -> Result<Queryable> {
    let key = keys.spec();
    z.declare_queryable(keys.spec())
        .callback(move |q| {
            let bytes = session.lock().ok().map(|s| s.spec_bytes().to_vec());
            if let Some(bytes) = bytes.filter(|b| !b.is_empty()) {
                reply(&q, &key, bytes, "spec query");
            }
        })
        .wait()
        .map_err(zerr)
}

/// Answers history queries with the measurements of the episode in progress.
fn history_queryable(z: &Session, keys: &RunKeys, history: History) -> Result<Queryable> {
    let key = keys.history();
    z.declare_queryable(keys.history())
        .callback(move |q| {
            if let Some(bytes) = history.lock().ok().map(|h| h.encode_to_vec()) {
                reply(&q, &key, bytes, "history query");
            }
        })
        .wait()
        .map_err(zerr)
}

/// Answers swap requests through the session, recording request and reply.
fn swap_queryable(z: &Session, keys: &RunKeys, session: Shared, log: OwnLog) -> Result<Queryable> {
    let key = keys.swap();
    z.declare_queryable(keys.swap())
        .callback(move |q| {
            let request = q.payload().map(|p| p.to_bytes().into_owned()).unwrap_or_default();
            log.now(&key, v1::SwapRequest::FULL_NAME, &request);
            let Ok(mut s) = session.lock() else { return };
            let answer = s.on_swap(&request);
            drop(s);
            if answer.accepted {
                tracing::info!(controller = %answer.active, episode = answer.episode, step = answer.step, "swap accepted");
            } else {
                tracing::warn!(reason = %answer.reason, "swap refused");
            }
            let bytes = answer.encode_to_vec();
            log.now(&format!("{key}/reply"), v1::SwapReply::FULL_NAME, &bytes);
            reply(&q, &key, bytes, "swap request");
        })
        .wait()
        .map_err(zerr)
}

/// Records a control that arrived on the run's control key, at the time it arrived (and the
/// time its sender stamped, when it did).
pub(crate) fn record_control(
    log: &OwnLog,
    keys: &RunKeys,
    payload: &[u8],
    received_ns: u64,
    sent_ns: Option<u64>,
) {
    log.write(
        &keys.control(),
        v1::Control::FULL_NAME,
        payload,
        received_ns,
        sent_ns.unwrap_or(received_ns),
    );
}

/// Replies to `q`, logging a failure (the asker times out).
fn reply(q: &Query, key: &str, bytes: Vec<u8>, what: &str) {
    if let Err(e) = q.reply(key, bytes).wait() {
        tracing::warn!(error = %e, "cannot answer {what}");
    }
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
