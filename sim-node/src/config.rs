//! What the simulator node is told (its configuration) and what it reports per episode.
//!
//! [`SimConfig`] is a serde struct whose every field has a default, so a config file (or a
//! test) names only what differs; durations are written in seconds:
//!
//! ```toml
//! keys = { prefix = "qloop", run = "r0" }
//! clock = { realtime = { period = 0.001 } }   # or { lockstep = { timeout = 1.0 } }
//! fallback = "hold"                           # or "zero"
//! start_timeout = 30.0
//! controller = "greedy"                       # absent: the first that announces itself
//! ```

use messages::keys::RunKeys;
use messages::v1;
use serde::{Deserialize, Serialize};
use serde_with::{DurationSecondsWithFrac, serde_as};
use std::time::Duration;

/// How the simulator paces steps.
#[serde_as]
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case", deny_unknown_fields)]
pub enum ClockMode {
    /// Wait for the control of each step (up to `timeout`, then the fallback, counted as
    /// missing): results do not depend on network timing.
    Lockstep {
        /// How long to wait for one control.
        #[serde_as(as = "DurationSecondsWithFrac<f64>")]
        timeout: Duration,
    },
    /// One step per `period`: measurement `k` is published at tick `k + 1` and interval `k + 1`
    /// is integrated at tick `k + 2` with control `k` if it has arrived; if not, that interval
    /// runs on the fallback (counted as missing) and control `k`, when it comes, is applied
    /// from the next interval on (counted as late).
    Realtime {
        /// The step period.
        #[serde_as(as = "DurationSecondsWithFrac<f64>")]
        period: Duration,
    },
}

impl ClockMode {
    /// The lockstep timeout unless told: 1 s.
    pub const LOCKSTEP_TIMEOUT: Duration = Duration::from_secs(1);
    /// The realtime period unless told: 1 ms.
    pub const REALTIME_PERIOD: Duration = Duration::from_millis(1);
}

impl Default for ClockMode {
    /// Lockstep with a timeout of [`ClockMode::LOCKSTEP_TIMEOUT`].
    fn default() -> Self {
        ClockMode::Lockstep {
            timeout: Self::LOCKSTEP_TIMEOUT,
        }
    }
}

/// What to apply when a control is missing.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Fallback {
    /// Keep the last applied control.
    #[default]
    Hold,
    /// Apply 0 (clipped to the bounds).
    Zero,
}

/// Configuration of the simulator node (see the module documentation for its file form).
#[serde_as]
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SimConfig {
    /// The run's keys [default: run `r0` under `qloop`].
    pub keys: RunKeys,
    /// Pacing [default: lockstep, 1 s timeout].
    pub clock: ClockMode,
    /// Missing-control policy [default: hold].
    pub fallback: Fallback,
    /// How long to wait for a controller to announce itself ready for an episode [default:
    /// 30 s].
    #[serde_as(as = "DurationSecondsWithFrac<f64>")]
    pub start_timeout: Duration,
    /// The active controller at start (`None`, the default: the first controller that
    /// announces itself).
    pub controller: Option<String>,
}

impl Default for SimConfig {
    fn default() -> Self {
        Self {
            keys: RunKeys::default(),
            clock: ClockMode::default(),
            fallback: Fallback::default(),
            start_timeout: Duration::from_secs(30),
            controller: None,
        }
    }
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_config_names_only_what_differs_from_the_defaults() {
        let cfg: SimConfig = serde_json::from_str(
            r#"{"clock": {"realtime": {"period": 0.0005}}, "controller": "gru"}"#,
        )
        .unwrap();
        assert_eq!(
            cfg,
            SimConfig {
                clock: ClockMode::Realtime {
                    period: Duration::from_micros(500)
                },
                controller: Some("gru".into()),
                ..SimConfig::default()
            }
        );
        let text = serde_json::to_string(&SimConfig::default()).unwrap();
        assert_eq!(
            text,
            r#"{"keys":{"prefix":"qloop","run":"r0"},"clock":{"lockstep":{"timeout":1.0}},"fallback":"hold","start_timeout":30.0,"controller":null}"#
        );
        assert_eq!(
            serde_json::from_str::<SimConfig>(&text).unwrap(),
            SimConfig::default()
        );
    }

    #[test]
    fn bad_config_values_are_refused() {
        for bad in [
            r#"{"start_timeout": -1.0}"#,
            r#"{"clock": {"lockstep": {"timeout": -0.5}}}"#,
            r#"{"clock": "sometimes"}"#,
            r#"{"fallback": "guess"}"#,
            r#"{"keys": {"prefix": "a b", "run": "r0"}}"#,
            r#"{"timeout": 1.0}"#,
        ] {
            assert!(serde_json::from_str::<SimConfig>(bad).is_err(), "{bad}");
        }
    }
}
