//! The controller node: a thin Zenoh adapter around one [`Policy`] and a
//! [`protocol::ControllerSession`].
//!
//! Receive -> check (the session) -> act -> encode -> publish, in the subscriber callback (the
//! fastest path measured on this stack; see `context`). A spec is a candidate until
//! the simulator's measurements name it by digest; on a candidate the policy is reset and the
//! node announces itself ready on `<prefix>/controller/<id>` with the spec's digest, and the
//! simulator starts the episode when the active controller is ready for its own spec.
//!
//! Roles come from the simulator: each Measurement names the controller whose control it
//! accepts. This node publishes on `<prefix>/run/<run>/control` when it is named and on
//! `<prefix>/run/<run>/shadow/<id>` otherwise, so a swap (a request to the simulator) takes
//! effect exactly at the step the simulator says. Both roles feed the filter the control the
//! simulator applied (`Measurement.applied`).

use crate::context::{Context, State, Wake};
use crate::wiring::zerr;
use messages::keys::RunKeys;
use policies::Policy;
use recordings::{OwnLog, SharedLog};
use std::collections::BTreeMap;
use std::sync::mpsc::{Receiver, channel};
use std::sync::{Arc, Mutex};
use std::time::Duration;
use zenoh::Session;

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

/// Serves `policy` for run `cfg.keys` until `cfg.episodes` are done or `cfg.idle` passes with
/// no traffic. Records its own traffic into `log` when given.
pub fn serve(
    session: &Session,
    cfg: &ControllerConfig,
    policy: Box<dyn Policy>,
    log: Option<SharedLog>,
) -> Result<NodeReport, NodeError> {
    let (tx, rx) = channel::<Wake>();
    let ctx = Arc::new(Context::new(session, cfg, OwnLog::new(log), tx)?);
    let state = Arc::new(Mutex::new(State::new(cfg, policy)));
    let _subscriptions = crate::wiring::subscribe(session, &cfg.keys, &state, &ctx)?;
    main_loop(session, cfg, &state, &ctx, &rx)?;
    let report = state.lock().map(|s| s.report.clone()).unwrap_or_default();
    Ok(report)
}

/// Fetches the spec while none is known (or a measurement named an unknown one), catches up
/// when behind, and ends when the episodes are done or the node was idle too long.
fn main_loop(
    session: &Session,
    cfg: &ControllerConfig,
    state: &Mutex<State>,
    ctx: &Context,
    rx: &Receiver<Wake>,
) -> Result<(), NodeError> {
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
            crate::fetch::spec(session, &cfg.keys, state, ctx);
        }
        if behind {
            crate::fetch::history(session, &cfg.keys, state, ctx);
            continue;
        }
        match rx.recv_timeout(Duration::from_millis(100)) {
            Ok(Wake::Done) => return Ok(()),
            Ok(Wake::Behind) => {}
            Err(_) => {
                if let Some(idle) = cfg.idle
                    && idle_for > idle
                {
                    return idle_end(cfg, state, idle, idle_for);
                }
            }
        }
    }
}

/// The end of an idle node: fine when nothing more was expected, an error otherwise.
fn idle_end(
    cfg: &ControllerConfig,
    state: &Mutex<State>,
    idle: Duration,
    idle_for: Duration,
) -> Result<(), NodeError> {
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
        return Ok(());
    }
    Err(NodeError::Idle {
        run: cfg.keys.run().to_string(),
        seconds: idle.as_secs_f64(),
        done,
        expected,
    })
}

/// Serves several runs at once on one session, one thread and one policy per run: run `i` is
/// configured by `runs[i]` and served by `policies[i]`. Returns each run's report, in order.
pub fn serve_runs(
    session: &Session,
    runs: &[ControllerConfig],
    policies: Vec<Box<dyn Policy>>,
    log: Option<SharedLog>,
) -> Vec<Result<NodeReport, NodeError>> {
    transport::runs::one_thread_per_run(
        runs.iter().zip(policies),
        |(cfg, policy)| serve(session, cfg, policy, log.clone()),
        || NodeError::Zenoh("a run's thread panicked".into()),
    )
}
