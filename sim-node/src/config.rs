//! What the simulator node is told (its configuration) and what it reports per episode.

use messages::keys::RunKeys;
use messages::v1;
use std::time::Duration;

/// How the simulator paces steps.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum ClockMode {
    /// Wait for the control of each step (up to `timeout`, then the fallback, counted as
    /// missing): results do not depend on network timing.
    Lockstep {
        /// How long to wait for one control.
        timeout: Duration,
    },
    /// One step per `period`: measurement `k` is published at tick `k + 1` and interval `k + 1`
    /// is integrated at tick `k + 2` with control `k` if it has arrived; if not, that interval
    /// runs on the fallback (counted as missing) and control `k`, when it comes, is applied
    /// from the next interval on (counted as late).
    Realtime {
        /// The step period.
        period: Duration,
    },
}

/// What to apply when a control is missing.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Fallback {
    /// Keep the last applied control.
    Hold,
    /// Apply 0 (clipped to the bounds).
    Zero,
}

/// Configuration of the simulator node.
#[derive(Clone, Debug)]
pub struct SimConfig {
    /// The run's keys.
    pub keys: RunKeys,
    /// Pacing.
    pub clock: ClockMode,
    /// Missing-control policy.
    pub fallback: Fallback,
    /// How long to wait for a controller to announce itself ready for an episode.
    pub start_timeout: Duration,
    /// The active controller at start (`None`: the first controller that announces itself).
    pub controller: Option<String>,
}

impl SimConfig {
    /// How long the active controller may stay unready at an episode's start while another
    /// controller is ready, before that one takes over.
    pub(crate) fn hand_over_after(&self) -> Duration {
        (self.start_timeout / 2).min(Duration::from_secs(5))
    }
}

/// What one served episode gave.
#[derive(Clone, Debug)]
pub struct EpisodeReport {
    /// The outcome as published.
    pub outcome: v1::Outcome,
    /// The loop statistics as published.
    pub stats: v1::LoopStats,
    /// Fidelity after each interval (index k: after interval k).
    pub fidelity: Vec<f64>,
    /// Controls applied over each interval.
    pub applied: Vec<f64>,
    /// Record increments of each interval.
    pub dr: Vec<Vec<f64>>,
    /// Round-trip times of the answered steps (measurement published -> control received),
    /// in microseconds, in step order.
    pub latencies_us: Vec<f64>,
    /// The controller that was active at each step (whose control of that step was accepted).
    pub active: Vec<String>,
}
