//! The Zenoh -> MCAP recorder: subscribes to key expressions and logs every sample on the
//! channel of its key, with the schema its key implies.

use crate::writer::SharedLog;
use crate::{RecordingError, Result};
use messages::keys::schema_for_key;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use zenoh::{Session, Wait};

/// A running recorder. Dropping it stops recording; [`Recorder::stop`] reports the count.
pub struct Recorder {
    subscribers: Vec<zenoh::pubsub::Subscriber<()>>,
    recorded: Arc<AtomicU64>,
    failed: Arc<AtomicU64>,
}

impl std::fmt::Debug for Recorder {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Recorder")
            .field("recorded", &self.recorded.load(Ordering::Relaxed))
            .finish()
    }
}

impl Recorder {
    /// Subscribes to each key expression in `keys` and writes what arrives into `log`.
    pub fn start(session: &Session, keys: &[String], log: SharedLog) -> Result<Self> {
        let recorded = Arc::new(AtomicU64::new(0));
        let failed = Arc::new(AtomicU64::new(0));
        let mut subscribers = Vec::new();
        for key in keys {
            let (log, recorded, failed) = (log.clone(), recorded.clone(), failed.clone());
            let sub = session
                .declare_subscriber(key.as_str())
                .callback(move |sample| {
                    let topic = sample.key_expr().as_str();
                    let Some(schema) = schema_for_key(topic) else {
                        tracing::debug!(%topic, "not a protocol key; not recorded");
                        return;
                    };
                    let log_time = transport::unix_ns();
                    let publish_time =
                        transport::read_timing(&sample).map_or(log_time, |t| t.sent_unix_ns);
                    let payload = sample.payload().to_bytes();
                    match log.write(topic, schema, &payload, log_time, publish_time) {
                        Ok(()) => recorded.fetch_add(1, Ordering::Relaxed),
                        Err(e) => {
                            tracing::error!(%topic, error = %e, "cannot record message");
                            failed.fetch_add(1, Ordering::Relaxed)
                        }
                    };
                })
                .wait()
                .map_err(|e| RecordingError::Zenoh(e.to_string()))?;
            subscribers.push(sub);
        }
        Ok(Self {
            subscribers,
            recorded,
            failed,
        })
    }

    /// Messages recorded so far.
    pub fn recorded(&self) -> u64 {
        self.recorded.load(Ordering::Relaxed)
    }

    /// Stops the subscriptions; returns (recorded, failed) counts.
    pub fn stop(self) -> Result<(u64, u64)> {
        for sub in self.subscribers {
            sub.undeclare()
                .wait()
                .map_err(|e| RecordingError::Zenoh(e.to_string()))?;
        }
        Ok((
            self.recorded.load(Ordering::Relaxed),
            self.failed.load(Ordering::Relaxed),
        ))
    }
}
