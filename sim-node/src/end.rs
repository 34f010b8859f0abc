//! The end of a run: the node keeps its session open until every controller that put a status
//! naming the run (standbys included, and one too far behind to have been ready in time) has
//! said it served the last step, or none of them has said anything for [`END_WAIT`]. Closing
//! at once drops the measurements still in flight to a controller that lags behind the active
//! one: a standby starved of CPU lost the run's last episodes every time it was tried.

use crate::wiring::{Inbound, Shared, lock, record_control};
use crate::{Result, SimConfig, SimError};
use recordings::OwnLog;
use std::sync::mpsc::{Receiver, RecvTimeoutError};
use std::time::{Duration, Instant};

/// How long the end of a run waits for a word from controllers that have not finished the last
/// episode (each status they put, one per episode served, starts the wait again).
pub const END_WAIT: Duration = Duration::from_secs(2);

/// The longest the end of a run waits in all (statuses from anyone restart [`END_WAIT`]).
pub const END_WAIT_MAX: Duration = Duration::from_secs(60);

/// Waits until every controller heard from in the run has served the last episode's last step,
/// or [`END_WAIT`] passes without a status (or [`END_WAIT_MAX`] in all); controls that come
/// meanwhile are recorded and ignored.
pub(crate) fn wait_for_controllers(
    cfg: &SimConfig,
    session: &Shared,
    rx: &Receiver<Inbound>,
    log: &OwnLog,
) -> Result<()> {
    let started = Instant::now();
    let cap = started + END_WAIT_MAX;
    let mut deadline = started + END_WAIT;
    let mut waiting = lock(session)?.yet_to_finish();
    tracing::debug!(controllers = ?waiting, "waiting for the controllers to finish the run");
    loop {
        if waiting.is_empty() {
            tracing::debug!(
                waited_s = started.elapsed().as_secs_f64(),
                "every controller finished the run"
            );
            return Ok(());
        }
        let left = deadline.saturating_duration_since(Instant::now());
        if left.is_zero() {
            tracing::info!(
                controllers = ?waiting,
                waited_s = started.elapsed().as_secs_f64(),
                "these controllers did not say they finished the run; ending without them"
            );
            return Ok(());
        }
        match rx.recv_timeout(left) {
            Ok(Inbound::StatusSeen) => deadline = (Instant::now() + END_WAIT).min(cap),
            Err(RecvTimeoutError::Timeout) => {}
            Ok(Inbound::Control {
                payload,
                received_ns,
                sent_ns,
                ..
            }) => record_control(log, &cfg.keys, &payload, received_ns, sent_ns),
            Err(RecvTimeoutError::Disconnected) => {
                return Err(SimError::Zenoh("subscriptions closed".into()));
            }
        }
        waiting = lock(session)?.yet_to_finish();
    }
}
