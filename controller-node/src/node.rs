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

use crate::config::zerr;
pub use crate::config::{ControllerConfig, NodeError, NodeReport};
use crate::context::{Context, State, Wake};
use policies::Policy;
use recordings::{OwnLog, SharedLog};
use std::sync::mpsc::{Receiver, channel};
use std::sync::{Arc, Mutex};
use std::time::Duration;
use zenoh::Session;

/// Serves `policy` for run `cfg.keys` until `cfg.episodes` are done or `cfg.idle` passes with
/// no traffic. Records its own traffic into `log` when given.
pub fn serve(
    session: &Session,
    cfg: &ControllerConfig,
    policy: Box<dyn Policy>,
    log: Option<SharedLog>,
) -> Result<NodeReport, NodeError> {
    let mut policy = policy;
    crate::fetch::warm_up(session, &cfg.keys, policy.as_mut());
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
