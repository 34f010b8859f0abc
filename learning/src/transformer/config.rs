//! The configuration of the transformer policy's network ([`ModelConfig`]).

use crate::data::bins::{Bins, ControlBins, Readout};
use crate::error::{LearningError, Result};
use serde::{Deserialize, Serialize};
use std::path::Path;

/// How token positions are encoded.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum Positions {
    /// A learned embedding per position (`enc.pos`, `dec.pos`).
    #[default]
    Learned,
    /// The fixed sinusoids of Vaswani et al. (2017): `PE(p, 2i) = sin(p / 10000^(2i/d))`,
    /// `PE(p, 2i + 1) = cos(p / 10000^(2i/d))`.
    Sinusoidal,
}

/// Sizes and input conventions of the encoder-decoder network. The defaults are the small CPU model
/// of `docs/physics.md`, "What the learned policies see" (2 + 2 layers, d_model 64, 4 heads); the
/// paper used 6 + 6 layers, d_model 512, 8 heads, context 1024 ([`ModelConfig::paper`]).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ModelConfig {
    /// Encoder blocks (self-attention + feed-forward). Default 2.
    pub encoder_layers: usize,
    /// Decoder blocks (masked self-attention + cross-attention + feed-forward). Default 2.
    pub decoder_layers: usize,
    /// Width of every token. Default 64.
    pub d_model: usize,
    /// Attention heads (must divide `d_model`). Default 4.
    pub heads: usize,
    /// Hidden width of the feed-forward layers. Default 128.
    pub ff: usize,
    /// Most steps per episode (the encoder sees `context + 1` tokens). Default 128.
    pub context: usize,
    /// Output bins: their number and the control range `[min, max]`. Default 51 on [-4, 4].
    pub bins: Bins,
    /// Factor applied to each record increment before its linear embedding; training sets it
    /// to `1 / sqrt(dt)` of the data, so that the noise part has unit variance. Default
    /// `1 / sqrt(0.03)`.
    pub dr_scale: f64,
    /// Position encoding. Default learned.
    pub positions: Positions,
    /// Epsilon of the layer norms. Default 1e-5.
    pub layer_norm_eps: f64,
    /// Record increments per token. With a stride `s > 1` one encoder token carries the sum
    /// of `s` consecutive increments, and the policy decides once per token: at step
    /// `(j + 1) s - 1` from `dr_0..dr_{(j+1)s-1}`, holding the decision over the next `s`
    /// intervals (long episodes in a context that attention can afford). Default 1.
    pub stride: usize,
    /// How the served policy reads a control off its logits. Default argmax.
    pub readout: Readout,
    /// Whether the decoder's tokens carry the controls held. Without them every decoder token
    /// is the start token (positions still differ), so the network cannot learn to copy its
    /// previous control, which drifts in closed loop; it then acts on the record alone.
    /// Default true.
    pub control_input: bool,
    /// Record channels per step (a model with several measured channels): an encoder token
    /// embeds one increment per channel. Default 1.
    #[serde(skip_serializing_if = "is_one")]
    pub channels: usize,
    /// The bins of the extra controls of a model with several control Hamiltonians, as many
    /// as `bins` each: the decoder's token is the sum of one embedding per control, and the
    /// head gives one block of logits per control. Default none: one control.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub more_bins: Vec<Bins>,
}

/// Whether `n` is 1 (a default left out of the config files).
pub(crate) fn is_one(n: &usize) -> bool {
    *n == 1
}

impl Default for ModelConfig {
    fn default() -> Self {
        Self {
            encoder_layers: 2,
            decoder_layers: 2,
            d_model: 64,
            heads: 4,
            ff: 128,
            context: 128,
            bins: Bins::default(),
            dr_scale: 1.0 / 0.03f64.sqrt(),
            positions: Positions::Learned,
            layer_norm_eps: 1e-5,
            stride: 1,
            readout: Readout::Argmax,
            control_input: true,
            channels: 1,
            more_bins: Vec::new(),
        }
    }
}

impl ModelConfig {
    /// The source paper's size: 6 + 6 layers, d_model 512, 8 heads, context 1024 (its
    /// feed-forward width is not stated; 4 d_model as in Vaswani et al.).
    pub fn paper() -> Self {
        Self {
            encoder_layers: 6,
            decoder_layers: 6,
            d_model: 512,
            heads: 8,
            ff: 2048,
            context: 1024,
            ..Self::default()
        }
    }

    /// A tiny model for tests (1 + 1 layers, d_model 16, 2 heads).
    pub fn tiny() -> Self {
        Self {
            encoder_layers: 1,
            decoder_layers: 1,
            d_model: 16,
            heads: 2,
            ff: 32,
            ..Self::default()
        }
    }

    /// Checks that the sizes are consistent.
    pub fn validate(&self) -> Result<()> {
        self.control_bins().validate()?;
        let bad = |why: String| Err(LearningError::Config(why));
        if !(1..=physics::models::MAX_CHANNELS).contains(&self.channels) {
            return bad(format!(
                "channels must lie in 1..={}, got {}",
                physics::models::MAX_CHANNELS,
                self.channels
            ));
        }
        if self.d_model == 0 || self.heads == 0 || !self.d_model.is_multiple_of(self.heads) {
            return bad(format!(
                "heads ({}) must divide d_model ({})",
                self.heads, self.d_model
            ));
        }
        if self.ff == 0 || self.context == 0 || self.decoder_layers == 0 || self.stride == 0 {
            return bad("ff, context, decoder_layers and stride must be positive".into());
        }
        if self.positions == Positions::Sinusoidal && !self.d_model.is_multiple_of(2) {
            return bad("sinusoidal positions need an even d_model".into());
        }
        let positive = |x: f64| x.is_finite() && x > 0.0;
        if !positive(self.dr_scale) || !positive(self.layer_norm_eps) {
            return bad("dr_scale and layer_norm_eps must be finite and positive".into());
        }
        Ok(())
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

    /// Tokens of an episode of `steps` steps (a last partial stride makes no token).
    pub fn tokens(&self, steps: usize) -> usize {
        steps / self.stride.max(1)
    }

    /// Width of one attention head.
    pub fn head_dim(&self) -> usize {
        self.d_model / self.heads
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

impl crate::checkpoint::NetConfig for ModelConfig {
    fn check(&self) -> Result<()> {
        self.validate()
    }
}

/// The sinusoidal position table, `n` rows of width `d` (row-major).
pub(crate) fn sinusoids(n: usize, d: usize) -> Vec<f32> {
    let mut out = vec![0.0f32; n * d];
    for p in 0..n {
        for i in 0..d / 2 {
            let freq = 10000f64.powf(-((2 * i) as f64) / d as f64);
            let a = p as f64 * freq;
            out[p * d + 2 * i] = a.sin() as f32;
            out[p * d + 2 * i + 1] = a.cos() as f32;
        }
    }
    out
}
