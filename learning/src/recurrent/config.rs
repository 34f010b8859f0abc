//! The configuration of the recurrent baselines ([`RecurrentConfig`], [`RecurrentKind`]).

use crate::data::bins::{Bins, ControlBins, Readout};
use crate::error::{LearningError, Result};
use serde::{Deserialize, Serialize};
use std::path::Path;

/// Which recurrent cell.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum RecurrentKind {
    /// The vanilla (Elman) RNN, `h' = tanh(W x + U h + b)`.
    Rnn,
    /// The gated recurrent unit (Cho et al. 2014, PyTorch's form).
    #[default]
    Gru,
}

impl RecurrentKind {
    /// The policy name: `rnn` or `gru`.
    pub fn name(self) -> &'static str {
        match self {
            RecurrentKind::Rnn => "rnn",
            RecurrentKind::Gru => "gru",
        }
    }

    /// Stacked gate blocks of the cell's weights: 1 (RNN) or 3 (GRU: `r, z, n`).
    pub fn gates(self) -> usize {
        match self {
            RecurrentKind::Rnn => 1,
            RecurrentKind::Gru => 3,
        }
    }
}

impl std::fmt::Display for RecurrentKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl std::str::FromStr for RecurrentKind {
    type Err = LearningError;

    /// `rnn` or `gru`.
    fn from_str(s: &str) -> Result<Self> {
        match s {
            "rnn" => Ok(RecurrentKind::Rnn),
            "gru" => Ok(RecurrentKind::Gru),
            _ => Err(LearningError::Config(format!(
                "unknown recurrent cell {s:?} (expected rnn or gru)"
            ))),
        }
    }
}

/// Sizes and input conventions of a [`RecurrentNet`](super::RecurrentNet). Defaults: the paper's
/// baseline sizes (hidden 128, window 60), a GRU, 51 bins on [-4, 4], `dr_scale = 1 / sqrt(0.03)`,
/// `control_scale = 1 / 4`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RecurrentConfig {
    /// The cell. Default GRU.
    pub kind: RecurrentKind,
    /// Width of the hidden state. Default 128.
    pub hidden: usize,
    /// Most steps a control sees (the last `window` record increments). Default 60.
    pub window: usize,
    /// Output bins: their number and the control range `[min, max]`. Default 51 on [-4, 4].
    pub bins: Bins,
    /// Factor applied to each record increment; training sets it to `1 / sqrt(dt)` of the
    /// data (unit-variance noise). Default `1 / sqrt(0.03)`.
    pub dr_scale: f64,
    /// Factor applied to the previous control; training sets it to `1 / lambda_max` of the
    /// data, so that it lies in `[-1, 1]`. Default `1 / 4`.
    pub control_scale: f64,
    /// Whether the window carries the applied controls besides the record. Without them a
    /// network cannot learn to copy its previous control (the teacher's controls are strongly
    /// correlated in time, and a copying network drifts in closed loop); it then sees the
    /// record only (its control input is zero). Default true.
    pub control_input: bool,
    /// How the served policy reads a control off its logits. Default argmax.
    pub readout: Readout,
    /// Record channels per step (a model with several measured channels): a step's input
    /// holds one increment per channel. Default 1.
    #[serde(skip_serializing_if = "crate::transformer::config::is_one")]
    pub channels: usize,
    /// The bins of the extra controls of a model with several control Hamiltonians, as many
    /// as `bins` each: a step's input holds every control held, and the head gives one block
    /// of logits per control. Default none: one control.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub more_bins: Vec<Bins>,
}

impl Default for RecurrentConfig {
    fn default() -> Self {
        Self {
            kind: RecurrentKind::Gru,
            hidden: 128,
            window: 60,
            bins: Bins::default(),
            dr_scale: 1.0 / 0.03f64.sqrt(),
            control_scale: 0.25,
            control_input: true,
            readout: Readout::Argmax,
            channels: 1,
            more_bins: Vec::new(),
        }
    }
}

impl RecurrentConfig {
    /// The paper's baseline of cell `kind` (hidden 128, window 60).
    pub fn of(kind: RecurrentKind) -> Self {
        Self {
            kind,
            ..Self::default()
        }
    }

    /// The factor the applied controls enter with: `control_scale`, or 0 without the control
    /// input.
    pub fn control_factor(&self) -> f64 {
        if self.control_input {
            self.control_scale
        } else {
            0.0
        }
    }

    /// The factor control `k` enters with: [`Self::control_factor`] for the first; for an
    /// extra control, that times the ratio of the first control's bound to its own (the
    /// largest magnitude of their bins), so that every control spans the same range.
    pub fn control_factor_of(&self, k: usize) -> f64 {
        if k == 0 {
            return self.control_factor();
        }
        let reach = |b: &Bins| b.min.abs().max(b.max.abs());
        let grid = self.control_bins();
        self.control_factor() * (reach(grid.first) / reach(grid.of(k)))
    }

    /// Every control's bins.
    pub fn control_bins(&self) -> ControlBins<'_> {
        ControlBins {
            first: &self.bins,
            more: &self.more_bins,
        }
    }

    /// Number of controls the network answers.
    pub fn controls(&self) -> usize {
        1 + self.more_bins.len()
    }

    /// Inputs per step: one per channel and one per control.
    pub fn inputs(&self) -> usize {
        self.channels + self.controls()
    }

    /// Checks that the sizes and scales are usable.
    pub fn validate(&self) -> Result<()> {
        self.control_bins().validate()?;
        if !(1..=physics::models::MAX_CHANNELS).contains(&self.channels) {
            return Err(LearningError::Config(format!(
                "channels must lie in 1..={}, got {}",
                physics::models::MAX_CHANNELS,
                self.channels
            )));
        }
        if self.hidden == 0 || self.window == 0 {
            return Err(LearningError::Config(
                "hidden and window must be positive".into(),
            ));
        }
        let positive = |x: f64| x.is_finite() && x > 0.0;
        if !positive(self.dr_scale) || !positive(self.control_scale) {
            return Err(LearningError::Config(
                "dr_scale and control_scale must be finite and positive".into(),
            ));
        }
        Ok(())
    }

    /// Reads a JSON config.
    pub fn load(path: impl AsRef<Path>) -> Result<Self> {
        let cfg: Self = crate::checkpoint::read_json(path.as_ref())?;
        cfg.validate()?;
        Ok(cfg)
    }

    /// Writes the config as JSON.
    pub fn save(&self, path: impl AsRef<Path>) -> Result<()> {
        crate::checkpoint::write_json(path.as_ref(), self)
    }
}

impl crate::checkpoint::NetConfig for RecurrentConfig {
    fn check(&self) -> Result<()> {
        self.validate()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn configs_round_trip_and_validate() {
        let dir = std::env::temp_dir().join(format!("qloop-rnn-cfg-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let cfg = RecurrentConfig::of(RecurrentKind::Rnn);
        cfg.save(dir.join("model.json")).unwrap();
        assert_eq!(RecurrentConfig::load(dir.join("model.json")).unwrap(), cfg);
        assert!(
            RecurrentConfig {
                window: 0,
                ..cfg.clone()
            }
            .validate()
            .is_err()
        );
        assert_eq!("gru".parse::<RecurrentKind>().unwrap(), RecurrentKind::Gru);
        assert!("lstm".parse::<RecurrentKind>().is_err());
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
