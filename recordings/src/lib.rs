//! MCAP recordings of qloop traffic (docs/architecture.md, "Recordings").
//!
//! One channel per key expression, message encoding `protobuf`, schema the FileDescriptorSet
//! of the message type ([`messages::FILE_DESCRIPTOR_SET`]), so Foxglove and the official MCAP
//! readers decode every message. Log time is receive (or write) time, publish time the
//! sender's, from the put's timing attachment. Metadata records carry the spec, seed and code
//! version.
//!
//! Every read checks the file's integrity (chunk, data section and summary CRCs, the framing
//! of every record, the footer and end magic) and reports the first [`Damage`] with what
//! precedes it; [`recover`] writes a properly finished copy of what passes those checks in a
//! damaged or truncated file; [`play`] publishes a recording's messages back onto Zenoh on
//! their recorded keys; [`replay`] re-feeds a recording to a policy and re-simulates it, reading
//! it by the protocol's rules. The writer closes a chunk at least once a second, so a killed writer
//! loses at most its last second.

mod damage;
pub mod figures;
mod logtime;
mod own_log;
mod player;
mod reader;
mod recorder;
mod recover;
pub mod replay;
mod scan;
mod writer;

pub use damage::{ChunkInfo, Damage, DamageKind};
pub use logtime::{describe_log_range, describe_log_time, is_calendar_time};
pub use own_log::OwnLog;
pub use player::{Pace, PlayOptions, PlayReport, play};
pub use reader::{RecordedMessage, Recording, read_bytes, read_recording};
pub use recorder::Recorder;
pub use recover::{RecoveryReport, recover};
pub use writer::{CHUNK_INTERVAL, McapLog, SharedLog};

/// Errors of recordings.
#[derive(Debug, thiserror::Error)]
pub enum RecordingError {
    /// File system error.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: String,
        /// The error.
        source: std::io::Error,
    },
    /// The MCAP library rejected a write or a read.
    #[error("mcap: {0}")]
    Mcap(#[from] mcap::McapError),
    /// A message on a channel does not decode as its schema.
    #[error(transparent)]
    Message(#[from] messages::MessageError),
    /// Zenoh failed.
    #[error("zenoh: {0}")]
    Zenoh(String),
    /// The input is not an MCAP file at all (empty, text, another format).
    #[error("{path}: not an MCAP file: {reason}")]
    NotMcap {
        /// The file.
        path: String,
        /// What it is instead.
        reason: String,
    },
    /// A write to a recording that was already finished (e.g. by a signal handler).
    #[error("recording {path} is already finished")]
    Finished {
        /// The file.
        path: String,
    },
    /// The file has no usable content.
    #[error("{0}")]
    Invalid(String),
}

/// Result alias of this crate.
pub type Result<T> = std::result::Result<T, RecordingError>;

/// The code version written into every recording's metadata.
pub const CODE_VERSION: &str = env!("CARGO_PKG_VERSION");
