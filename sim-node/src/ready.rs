//! Waiting for an episode's start: the spec is announced until the active controller is ready
//! for it, and the run is handed over to a ready controller when the active one stays away.

use crate::wiring::{Inbound, Shared, Wiring, lock, record_control, zerr};
use crate::{Result, SimConfig, SimError};
use messages::{Wire, v1};
use recordings::OwnLog;
use std::sync::mpsc::{Receiver, RecvTimeoutError};
use std::time::{Duration, Instant};

/// How often the spec is announced while no controller is ready.
const RESEND: Duration = Duration::from_millis(200);

/// Announces the spec `bytes` (every 200 ms) until the active controller is ready for it;
/// hands the run over to another ready controller when the active one stays away.
pub(crate) fn wait_until_ready(
    cfg: &SimConfig,
    session: &Shared,
    rx: &Receiver<Inbound>,
    wiring: &Wiring,
    log: &OwnLog,
    bytes: &[u8],
) -> Result<()> {
    let started = Instant::now();
    let deadline = started + cfg.start_timeout;
    let hand_over_at = started + cfg.hand_over_after();
    while Instant::now() < deadline {
        wiring.spec.put(bytes.to_vec()).map_err(zerr)?;
        log.now(wiring.spec.key(), v1::EpisodeSpec::FULL_NAME, bytes);
        let resend = (Instant::now() + RESEND).min(deadline);
        if listen_until(resend, session, rx, log, cfg, hand_over_at)?
            || try_start(session, hand_over_at)?
        {
            return Ok(());
        }
    }
    let s = lock(session)?;
    Err(SimError::NoController {
        run: cfg.keys.run().to_string(),
        episode: s.spec().map_or(0, |sp| sp.episode),
        seconds: cfg.start_timeout.as_secs_f64(),
    })
}

/// Handles what comes in until `until`: statuses may start the episode (then `true`),
/// controls before the start are recorded and ignored.
fn listen_until(
    until: Instant,
    session: &Shared,
    rx: &Receiver<Inbound>,
    log: &OwnLog,
    cfg: &SimConfig,
    hand_over_at: Instant,
) -> Result<bool> {
    loop {
        match rx.recv_timeout(until.saturating_duration_since(Instant::now())) {
            Ok(Inbound::StatusSeen) => {
                if try_start(session, hand_over_at)? {
                    return Ok(true);
                }
            }
            Ok(Inbound::Control {
                payload,
                received_ns,
                sent_ns,
                ..
            }) => {
                record_control(log, &cfg.keys, &payload, received_ns, sent_ns);
                tracing::debug!("control before the episode started ignored");
            }
            Err(RecvTimeoutError::Timeout) => return Ok(false),
            Err(RecvTimeoutError::Disconnected) => {
                return Err(SimError::Zenoh("subscriptions closed".into()));
            }
        }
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
