//! The configuration of the decision transformer ([`DtConfig`]).

use crate::data::bins::Bins;
use crate::error::{LearningError, Result};
use serde::{Deserialize, Serialize};
use std::path::Path;

/// Sizes, action grid and input conventions of the decision transformer.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DtConfig {
    /// Self-attention blocks. Default 2.
    pub layers: usize,
    /// Token width. Default 32 (a training step at d 64 took 4-5x longer on the shared
    /// 2-core development machine).
    pub d_model: usize,
    /// Attention heads (must divide `d_model`). Default 4.
    pub heads: usize,
    /// Hidden width of the feed-forward layers. Default 64.
    pub ff: usize,
    /// Segments of an episode (`segments - 1` decisions); must divide the episode's steps.
    /// Default 40.
    pub segments: usize,
    /// Action bins: offsets from the linear sweep, `count` (odd) values on `[min, max]` with
    /// `min = -max`. Default 17 on [-4, 4].
    pub bins: Bins,
    /// Return normalisation: the network sees `(R - rtg_shift) / rtg_scale`. Set by training
    /// from the pre-training returns. Default 0.
    pub rtg_shift: f64,
    /// See `rtg_shift`. Default 1.
    pub rtg_scale: f64,
    /// The return-to-go a served policy is conditioned on unless told otherwise (`-E/g`);
    /// training sets it to the best return in its buffer. Default 0.
    pub target_return: f64,
    /// Epsilon of the layer norms. Default 1e-5.
    pub layer_norm_eps: f64,
}

impl Default for DtConfig {
    fn default() -> Self {
        Self {
            layers: 2,
            d_model: 32,
            heads: 4,
            ff: 64,
            segments: 40,
            bins: Bins {
                count: 17,
                min: -4.0,
                max: 4.0,
            },
            rtg_shift: 0.0,
            rtg_scale: 1.0,
            target_return: 0.0,
            layer_norm_eps: 1e-5,
        }
    }
}

impl DtConfig {
    /// A tiny model for tests (1 block, d_model 16, 2 heads, 8 segments, 5 bins on [-2, 2]).
    pub fn tiny() -> Self {
        Self {
            layers: 1,
            d_model: 16,
            heads: 2,
            ff: 32,
            segments: 8,
            bins: Bins {
                count: 5,
                min: -2.0,
                max: 2.0,
            },
            ..Self::default()
        }
    }

    /// Decisions per episode: `segments - 1`.
    pub fn decisions(&self) -> usize {
        self.segments.saturating_sub(1)
    }

    /// The bin of offset 0 (the linear sweep).
    pub fn sweep_bin(&self) -> u32 {
        (self.bins.count / 2) as u32
    }

    /// Checks the sizes and the symmetric, odd action grid.
    pub fn validate(&self) -> Result<()> {
        self.bins.validate()?;
        let bad = |why: String| Err(LearningError::Config(why));
        if self.d_model == 0 || self.heads == 0 || !self.d_model.is_multiple_of(self.heads) {
            return bad(format!(
                "heads ({}) must divide d_model ({})",
                self.heads, self.d_model
            ));
        }
        if self.layers == 0 || self.ff == 0 || self.segments < 2 {
            return bad("layers and ff must be positive and segments at least 2".into());
        }
        if self.bins.count.is_multiple_of(2) || (self.bins.min + self.bins.max).abs() > 1e-12 {
            return bad(format!(
                "action bins must be an odd count on [-max, max], got {:?}",
                self.bins
            ));
        }
        let finite = [self.rtg_shift, self.rtg_scale, self.target_return];
        if finite.iter().any(|x| !x.is_finite()) || self.rtg_scale <= 0.0 {
            return bad("rtg_shift, rtg_scale, target_return must be finite, rtg_scale > 0".into());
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

impl crate::checkpoint::NetConfig for DtConfig {
    fn check(&self) -> Result<()> {
        self.validate()
    }
}
