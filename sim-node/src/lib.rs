//! The simulator node: integrates the true state of each episode and speaks the qloop protocol
//! over Zenoh (its rules are `protocol::SimSession`). Per episode it publishes the spec (also answered by a queryable),
//! waits for a controller to announce it is ready, then per step publishes the measurement and
//! the truth, takes the control back (rejecting and counting bad ones), and at the end
//! publishes the outcome and the loop statistics. After the last episode it waits (at most
//! [`END_WAIT`]) until every controller has served it.

mod config;
mod end;
mod episode;
mod node;
mod ready;
mod swap;
mod wiring;

pub use config::{ClockMode, EpisodeReport, Fallback, SimConfig};
pub use end::{END_WAIT, END_WAIT_MAX};
pub use node::{serve, serve_runs};
pub use protocol::Rejection;
pub use swap::request_swap;

/// Errors of the simulator node.
#[derive(Debug, thiserror::Error)]
pub enum SimError {
    /// The physics core rejected the episode.
    #[error(transparent)]
    Physics(#[from] physics::PhysicsError),
    /// A recording could not be written.
    #[error(transparent)]
    Recording(#[from] recordings::RecordingError),
    /// Zenoh failed.
    #[error("zenoh: {0}")]
    Zenoh(String),
    /// Nobody answered a request to the simulator's queryable.
    #[error(
        "no simulator answered on {key} within {seconds} s (is the simulator of this run running and reachable?)"
    )]
    NoSimulator {
        /// The queried key.
        key: String,
        /// How long the request waited.
        seconds: f64,
    },
    /// No controller announced itself ready in time.
    #[error(
        "no controller ready for run {run} episode {episode} within {seconds} s (is `qloop control` running and connected?)"
    )]
    NoController {
        /// Run id.
        run: String,
        /// Episode.
        episode: u64,
        /// How long the simulator waited.
        seconds: f64,
    },
}

/// Result alias of this crate.
pub type Result<T> = std::result::Result<T, SimError>;
