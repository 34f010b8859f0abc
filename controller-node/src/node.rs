//! The controller node: a thin Zenoh adapter around one [`Policy`] and a
//! [`protocol::ControllerSession`].
//!
//! Receive -> check (the session) -> act -> encode -> publish, in the subscriber callback (the
//! fastest path measured on this stack). A spec is a candidate until the simulator's
//! measurements name it by digest; on a candidate the policy is reset and the node announces
//! itself ready on `<prefix>/controller/<id>` with the spec's digest, and the simulator starts
//! the episode when the active controller is ready for its own spec.
//!
//! Roles come from the simulator: each Measurement names the controller whose control it
//! accepts. This node publishes on `<prefix>/run/<run>/control` when it is named and on
//! `<prefix>/run/<run>/shadow/<id>` otherwise, so a swap (a request to the simulator) takes
//! effect exactly at the step the simulator says. Both roles feed the filter the control the
//! simulator applied (`Measurement.applied`).

use messages::keys::{RunKeys, controller_status};
use messages::{Wire, v1};
use policies::{Observation, Policy};
use prost::Message;
use protocol::{ControllerSession, MeasurementEvent, Role, SpecEvent, StepToServe};
use recordings::SharedLog;
use std::collections::BTreeMap;
use std::sync::mpsc::{Sender, channel};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use zenoh::qos::CongestionControl;
use zenoh::{Session, Wait};

/// Configuration of a controller node.
#[derive(Clone, Debug)]
pub struct ControllerConfig {
    /// The run's keys.
    pub keys: RunKeys,
    /// This controller's id (its name in `Control.controller` and in swap requests).
    pub id: String,
    /// Standby for measurements that name no active controller (bridges that predate
    /// `Measurement.active`); otherwise the simulator's measurements decide the role.
    pub shadow: bool,
    /// Stop after this many episodes (`None`: serve until the process ends or `idle` passes).
    pub episodes: Option<u64>,
    /// Give up when no message from a simulator arrived for this long: an error when an
    /// episode was in progress, none was served yet, or fewer than `episodes` were done.
    pub idle: Option<Duration>,
}

/// Errors of the controller node.
#[derive(Debug, thiserror::Error)]
pub enum NodeError {
    /// Zenoh failed.
    #[error("zenoh: {0}")]
    Zenoh(String),
    /// No simulator traffic for the idle time while one was still expected.
    #[error(
        "no simulator traffic for {seconds} s on run {run} ({done} episodes done{expected}); is the simulator running and reachable?"
    )]
    Idle {
        /// The run.
        run: String,
        /// The idle time.
        seconds: f64,
        /// Episodes completed.
        done: u64,
        /// ", of N expected" or ", one in progress" or empty.
        expected: String,
    },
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
    /// Measurements not fed to the policy (refused, stale, ahead of the expected step, or of
    /// an episode not yet known).
    pub ignored: u64,
    /// Input refused by the session, by reason (specs and measurements; see
    /// `protocol::InputRejection`).
    pub refused: BTreeMap<String, u64>,
    /// Specs the policy was reset for (the simulator's, one per episode; more when another
    /// sender's spec reached this node before the simulator's measurements named its own).
    pub prepared: u64,
    /// Policy errors (the simulator applies its fallback).
    pub policy_errors: u64,
    /// Role changes, as the simulator's measurements stated them.
    pub role_changes: u64,
    /// Steps fed to the policy from the simulator's history (joining or restarting
    /// mid-episode), without publishing their controls.
    pub caught_up: u64,
    /// Wall time of `act` calls, in nanoseconds, one per control.
    pub compute_ns: Vec<u64>,
}

struct State {
    policy: Box<dyn Policy>,
    session: ControllerSession,
    report: NodeReport,
    last_activity: Instant,
    /// A measurement skipped steps: fetch the history.
    behind: bool,
    /// A measurement named an episode or spec this node has not seen: fetch the spec.
    need_spec: bool,
}

struct Publishers<'a> {
    control: zenoh::pubsub::Publisher<'a>,
    shadow: zenoh::pubsub::Publisher<'a>,
    status: zenoh::pubsub::Publisher<'a>,
    control_key: String,
    shadow_key: String,
    status_key: String,
}

/// Why the node's main loop wakes up.
enum Wake {
    /// The episodes asked for are done.
    Done,
    /// A measurement skipped steps: fetch the history.
    Behind,
}

/// What the callbacks share besides the state.
struct Context<'a> {
    pubs: Publishers<'a>,
    id: String,
    log: Option<SharedLog>,
    target: Option<u64>,
    tx: Sender<Wake>,
}

impl Context<'_> {
    fn record(&self, topic: &str, schema: &'static str, payload: &[u8], log_ns: u64, pub_ns: u64) {
        if let Some(log) = &self.log {
            log.write_or_log(topic, schema, payload, log_ns, pub_ns);
        }
    }

    fn announce(&self, st: &State) {
        let Some(status) = st.session.status(st.policy.name()) else {
            return;
        };
        let status = status.encode_to_vec();
        if let Err(e) = self.pubs.status.put(status.clone()).wait() {
            tracing::error!(error = %e, "cannot publish status");
        }
        let now = transport::unix_ns();
        self.record(
            &self.pubs.status_key,
            v1::ControllerStatus::FULL_NAME,
            &status,
            now,
            now,
        );
    }

    /// Handles a spec payload (a put or a query reply).
    fn on_spec(&self, st: &mut State, payload: &[u8], topic: &str) {
        let now = transport::unix_ns();
        self.record(topic, v1::EpisodeSpec::FULL_NAME, payload, now, now);
        match st.session.on_spec(payload) {
            SpecEvent::Prepare(p) => {
                st.last_activity = Instant::now();
                match st.policy.reset(&p.spec) {
                    Ok(()) => {
                        st.session.prepared(p.digest);
                        st.report.prepared += 1;
                        tracing::debug!(
                            episode = p.spec.episode,
                            policy = st.policy.name(),
                            "ready for episode"
                        );
                        self.announce(st);
                    }
                    Err(e) => {
                        tracing::error!(error = %e, episode = p.spec.episode, "policy cannot serve this episode");
                        st.session.unservable(p.digest);
                        st.report.policy_errors += 1;
                    }
                }
            }
            SpecEvent::Refused(why, detail) => {
                tracing::warn!(reason = why.name(), %detail, "spec refused");
                *st.report.refused.entry(why.name().into()).or_default() += 1;
            }
            SpecEvent::Kept => st.last_activity = Instant::now(),
            SpecEvent::Ignored => {}
        }
    }

    /// Handles a measurement; `publish` is false for the history's older steps.
    fn on_measurement(&self, st: &mut State, m: &v1::Measurement, publish: bool) -> bool {
        match st.session.on_decoded(m) {
            MeasurementEvent::Serve(s) => {
                st.last_activity = Instant::now();
                self.serve(st, *s, publish);
                true
            }
            MeasurementEvent::Refused(why) => {
                tracing::warn!(
                    reason = why.name(),
                    episode = m.episode,
                    step = m.step,
                    "measurement refused"
                );
                *st.report.refused.entry(why.name().into()).or_default() += 1;
                st.report.ignored += 1;
                false
            }
            MeasurementEvent::Behind => {
                tracing::debug!(step = m.step, "behind; fetching history");
                st.behind = true;
                st.report.ignored += 1;
                let _ = self.tx.send(Wake::Behind);
                false
            }
            MeasurementEvent::NeedSpec => {
                tracing::debug!(
                    episode = m.episode,
                    "measurement of an unknown spec; fetching the spec"
                );
                st.need_spec = true;
                st.report.ignored += 1;
                false
            }
        }
    }

    fn serve(&self, st: &mut State, s: StepToServe, publish: bool) {
        if let Some(p) = &s.reset {
            match st.policy.reset(&p.spec) {
                Ok(()) => {
                    st.session.prepared(p.digest);
                    st.report.prepared += 1;
                }
                Err(e) => {
                    tracing::error!(error = %e, "policy cannot serve the simulator's spec");
                    st.report.policy_errors += 1;
                    st.session.acted(None);
                    return;
                }
            }
        }
        if s.role_changed {
            st.report.role_changes += 1;
            tracing::info!(id = %self.id, active = s.role == Role::Active, step = s.step, "role changed");
        }
        let started = Instant::now();
        let result = st.policy.act(&Observation {
            step: s.step,
            dr: &s.dr,
            applied: s.applied,
        });
        let compute_ns = started.elapsed().as_nanos() as u64;
        match result {
            Ok(lambda) => {
                st.session.acted(Some(lambda));
                if publish {
                    self.publish(st, &s, lambda, compute_ns);
                } else {
                    st.report.caught_up += 1;
                }
            }
            Err(e) => {
                st.session.acted(None);
                tracing::error!(error = %e, step = s.step, "policy failed; the simulator will apply its fallback");
                st.report.policy_errors += 1;
            }
        }
        if s.role_changed {
            self.announce(st);
        }
        if s.last {
            st.report.episodes += 1;
            if self.target.is_some_and(|t| st.report.episodes >= t) {
                let _ = self.tx.send(Wake::Done);
            }
        }
    }

    fn publish(&self, st: &mut State, s: &StepToServe, lambda: f64, compute_ns: u64) {
        let control = v1::Control {
            episode: s.episode,
            step: s.step,
            lambda: vec![lambda],
            controller: self.id.clone(),
        }
        .encode_to_vec();
        let active = s.role == Role::Active;
        let (publisher, key) = if active {
            (&self.pubs.control, &self.pubs.control_key)
        } else {
            (&self.pubs.shadow, &self.pubs.shadow_key)
        };
        let sent = transport::unix_ns();
        if let Err(e) = publisher
            .put(control.clone())
            .attachment(transport::timing_attachment(compute_ns))
            .wait()
        {
            tracing::error!(error = %e, "cannot publish control");
        }
        self.record(key, v1::Control::FULL_NAME, &control, sent, sent);
        if active {
            st.report.controls += 1;
        } else {
            st.report.shadow_controls += 1;
        }
        st.report.compute_ns.push(compute_ns);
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
    let (tx, rx) = channel::<Wake>();
    let ctx = Arc::new(Context {
        pubs: Publishers {
            control: publisher(&control_key)?,
            shadow: publisher(&shadow_key)?,
            status: publisher(&status_key)?,
            control_key,
            shadow_key,
            status_key,
        },
        id: cfg.id.clone(),
        log,
        target: cfg.episodes,
        tx,
    });
    let default_role = if cfg.shadow {
        Role::Standby
    } else {
        Role::Active
    };
    let state = Arc::new(Mutex::new(State {
        policy,
        session: ControllerSession::new(&cfg.id, keys.run(), default_role),
        report: NodeReport::default(),
        last_activity: Instant::now(),
        behind: false,
        need_spec: false,
    }));

    let meas_cb = {
        let (state, ctx) = (state.clone(), ctx.clone());
        move |s: zenoh::sample::Sample| {
            let received_ns = transport::unix_ns();
            let payload = s.payload().to_bytes();
            let sent_ns = transport::read_timing(&s).map_or(received_ns, |t| t.sent_unix_ns);
            ctx.record(
                s.key_expr().as_str(),
                v1::Measurement::FULL_NAME,
                &payload,
                received_ns,
                sent_ns,
            );
            let Ok(mut st) = state.lock() else { return };
            match v1::Measurement::decode_bytes(&payload) {
                Ok(m) => {
                    ctx.on_measurement(&mut st, &m, true);
                }
                Err(e) => {
                    tracing::warn!(error = %e, "malformed measurement refused");
                    *st.report.refused.entry("malformed".into()).or_default() += 1;
                    st.report.ignored += 1;
                }
            }
        }
    };
    let _meas_sub = session
        .declare_subscriber(keys.measurement())
        .callback(meas_cb)
        .wait()
        .map_err(zerr)?;
    // The spec subscription comes last: a spec makes this node announce itself ready, and the
    // simulator then publishes at once, so the measurement subscription must be declared (and,
    // on the same link, reach the simulator) before that announcement.
    let spec_cb = {
        let (state, ctx) = (state.clone(), ctx.clone());
        move |s: zenoh::sample::Sample| {
            if let Ok(mut st) = state.lock() {
                ctx.on_spec(&mut st, &s.payload().to_bytes(), s.key_expr().as_str());
            }
        }
    };
    let _spec_sub = session
        .declare_subscriber(keys.spec())
        .callback(spec_cb)
        .wait()
        .map_err(zerr)?;

    // A spec published before this node started (or missed while its subscriptions were
    // propagating) is fetched from the simulator's queryable, polled while no spec is known or
    // a measurement named one this node has not seen.
    let fetch_spec = || {
        if let Ok(replies) = session
            .get(keys.spec())
            .timeout(Duration::from_millis(200))
            .wait()
        {
            while let Ok(reply) = replies.recv() {
                if let Ok(sample) = reply.result()
                    && let Ok(mut st) = state.lock()
                {
                    ctx.on_spec(
                        &mut st,
                        &sample.payload().to_bytes(),
                        sample.key_expr().as_str(),
                    );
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
                    tracing::warn!(error = %e, "malformed history refused");
                    continue;
                }
            };
            let Ok(mut st) = state.lock() else { return };
            let newest = history.measurements.last().map(|m| m.step);
            let mut fed = 0;
            for m in history
                .measurements
                .iter()
                .filter(|m| m.episode == history.episode)
            {
                let before = st.session.position();
                if before.is_some_and(|(e, next)| e == m.episode && m.step < next) {
                    continue;
                }
                if !ctx.on_measurement(&mut st, m, Some(m.step) == newest) {
                    break;
                }
                fed += 1;
            }
            st.behind = false;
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
                    s.session.knows_no_spec() || std::mem::take(&mut s.need_spec),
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
                if let Some(idle) = cfg.idle
                    && idle_for > idle
                {
                    let st = state.lock().map_err(|_| zerr("state lock poisoned"))?;
                    let done = st.report.episodes;
                    let expected = if st.session.in_progress() {
                        ", one in progress".to_string()
                    } else {
                        match cfg.episodes {
                            Some(n) if done < n => format!(", of {n} expected"),
                            _ if done == 0 => ", none served".to_string(),
                            _ => String::new(),
                        }
                    };
                    if expected.is_empty() {
                        tracing::info!(seconds = idle_for.as_secs_f64(), "idle; stopping");
                        break;
                    }
                    return Err(NodeError::Idle {
                        run: keys.run().to_string(),
                        seconds: idle.as_secs_f64(),
                        done,
                        expected,
                    });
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
