//! A node's own recording: the traffic a node sent and received, written only when the node
//! was given a log.

use crate::SharedLog;

/// Writes into the node's own recording, if it has one (a failure is logged, not returned:
/// the recording is a side channel of the control loop).
#[derive(Clone, Default)]
pub struct OwnLog(Option<SharedLog>);

impl OwnLog {
    /// The node's own recording: `None` records nothing.
    pub fn new(log: Option<SharedLog>) -> Self {
        Self(log)
    }

    /// Writes one message with its log and publish times.
    pub fn write(
        &self,
        topic: &str,
        schema: &'static str,
        payload: &[u8],
        log_ns: u64,
        pub_ns: u64,
    ) {
        if let Some(log) = &self.0 {
            log.write_or_log(topic, schema, payload, log_ns, pub_ns);
        }
    }

    /// Writes one message logged and published now.
    pub fn now(&self, topic: &str, schema: &'static str, payload: &[u8]) {
        let now = transport::unix_ns();
        self.write(topic, schema, payload, now, now);
    }
}
