//! The nodes' publishers: one QoS for every put of the loop, and puts with the timing
//! attachment ([`crate::timing_attachment`]).

use crate::{Result, TransportError};
use zenoh::pubsub::Publisher;
use zenoh::qos::CongestionControl;
use zenoh::{Session, Wait};

/// A publisher declared with the nodes' QoS, with the key it publishes on (the topic of the
/// node's own recording).
pub struct Outlet {
    publisher: Publisher<'static>,
    key: String,
}

impl Outlet {
    /// Declares a publisher on `key`: blocking congestion control (no sample of the loop is
    /// dropped) and express (sent at once, not batched).
    pub fn declare(z: &Session, key: String) -> Result<Self> {
        let publisher = z
            .declare_publisher(key.clone())
            .congestion_control(CongestionControl::Block)
            .express(true)
            .wait()
            .map_err(zenoh_error)?;
        Ok(Self { publisher, key })
    }

    /// The key this outlet publishes on.
    pub fn key(&self) -> &str {
        &self.key
    }

    /// Puts `payload`.
    pub fn put(&self, payload: Vec<u8>) -> Result<()> {
        self.publisher.put(payload).wait().map_err(zenoh_error)
    }

    /// Puts `payload` with the timing attachment: sent now, computed in `compute_ns`.
    pub fn put_timed(&self, payload: Vec<u8>, compute_ns: u64) -> Result<()> {
        self.publisher
            .put(payload)
            .attachment(crate::timing_attachment(compute_ns))
            .wait()
            .map_err(zenoh_error)
    }
}

fn zenoh_error(e: zenoh::Error) -> TransportError {
    TransportError::Zenoh(e.to_string())
}
