//! What a controller node is told (its configuration), what it reports, and its errors.

use messages::keys::RunKeys;
use serde::{Deserialize, Serialize};
use serde_with::{DurationSecondsWithFrac, serde_as};
use std::collections::BTreeMap;
use std::time::Duration;

/// Configuration of a controller node: a serde struct whose every field has a default, so a
/// config file (or a test) names only what differs; `idle` is written in seconds.
#[serde_as]
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ControllerConfig {
    /// The run's keys [default: run `r0` under `qloop`].
    pub keys: RunKeys,
    /// This controller's id (its name in `Control.controller` and in swap requests)
    /// [default: `controller`].
    pub id: String,
    /// Standby for measurements that name no active controller (bridges that predate
    /// `Measurement.active`); otherwise the simulator's measurements decide the role
    /// [default: false].
    pub shadow: bool,
    /// Stop after this many episodes (`None`, the default: serve until the process ends or
    /// `idle` passes).
    pub episodes: Option<u64>,
    /// Give up when no message from a simulator arrived for this long: an error when an
    /// episode was in progress, none was served yet, or fewer than `episodes` were done
    /// (`None`: never) [default: 60 s].
    #[serde_as(as = "Option<DurationSecondsWithFrac<f64>>")]
    pub idle: Option<Duration>,
}

impl ControllerConfig {
    /// How long a controller waits for simulator traffic unless told.
    pub const IDLE: Duration = Duration::from_secs(60);
}

impl Default for ControllerConfig {
    fn default() -> Self {
        Self {
            keys: RunKeys::default(),
            id: "controller".into(),
            shadow: false,
            episodes: None,
            idle: Some(Self::IDLE),
        }
    }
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

/// A Zenoh (or transport) failure as this crate's error.
pub(crate) fn zerr(e: impl std::fmt::Display) -> NodeError {
    NodeError::Zenoh(e.to_string())
}
