//! Discretisation of the control `lambda` into bins (`docs/physics.md`, "What the learned policies
//! see": the source code uses 51 bins on [-4, 4]).
//!
//! Bin `k` of `n` bins on `[lo, hi]` has centre `lo + k (hi - lo) / (n - 1)`; a control is
//! clipped to `[lo, hi]` and mapped to the nearest centre.

use crate::error::{LearningError, Result};
use serde::{Deserialize, Serialize};

pub use policies::registry::Readout;

/// `count` equally spaced bin centres from `min` to `max` (both included).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Bins {
    /// Number of bins (at least 2). Default 51.
    pub count: usize,
    /// Centre of the first bin. Default -4.
    pub min: f64,
    /// Centre of the last bin. Default 4.
    pub max: f64,
}

impl Default for Bins {
    /// The source code's 51 bins on [-4, 4].
    fn default() -> Self {
        Self {
            count: 51,
            min: -4.0,
            max: 4.0,
        }
    }
}

impl Bins {
    /// Checks `count >= 2` and `min < max`, both finite.
    pub fn validate(&self) -> Result<()> {
        if self.count < 2 || self.min >= self.max || !self.min.is_finite() || !self.max.is_finite()
        {
            return Err(LearningError::Config(format!(
                "bins need count >= 2 and finite min < max, got {self:?}"
            )));
        }
        Ok(())
    }

    /// The control `logits` (one per bin) stand for under `how`.
    pub fn read(&self, logits: &[f32], how: Readout) -> f64 {
        match how {
            Readout::Argmax => {
                let mut best = 0;
                for (k, &v) in logits.iter().enumerate() {
                    if v > logits[best] {
                        best = k;
                    }
                }
                self.centre(best)
            }
            Readout::Mean => {
                let top = logits.iter().copied().fold(f32::NEG_INFINITY, f32::max) as f64;
                let (mut z, mut m) = (0.0, 0.0);
                for (k, &v) in logits.iter().enumerate() {
                    let w = (v as f64 - top).exp();
                    z += w;
                    m += w * self.centre(k);
                }
                m / z
            }
        }
    }

    /// Spacing of the centres.
    pub fn width(&self) -> f64 {
        (self.max - self.min) / (self.count - 1) as f64
    }

    /// Centre of bin `k` (clamped to the last bin).
    pub fn centre(&self, k: usize) -> f64 {
        let k = k.min(self.count - 1);
        if k == self.count - 1 {
            self.max
        } else {
            self.min + k as f64 * self.width()
        }
    }

    /// The bin of the nearest centre to `lambda` clipped to `[min, max]` (NaN maps to the
    /// middle bin).
    pub fn index(&self, lambda: f64) -> usize {
        if lambda.is_nan() {
            return self.count / 2;
        }
        let x = (lambda.clamp(self.min, self.max) - self.min) / self.width();
        // x.round() for the x >= 0 here, without libm's round (a call on x86-64 without
        // SSE4.1): the truncation and the remainder are exact below 2^52.
        let whole = x as usize;
        let rounded = if x - whole as f64 >= 0.5 {
            whole + 1
        } else {
            whole
        };
        rounded.min(self.count - 1)
    }
}

/// The bins of a network's outputs: those of its first control, then `more`, one per extra
/// control (a model with several control Hamiltonians). Every control has the same number of
/// bins, so the logits are `controls` blocks of `count`, control `k`'s block `k`.
#[derive(Clone, Copy, Debug)]
pub struct ControlBins<'a> {
    /// The first control's bins.
    pub first: &'a Bins,
    /// The extra controls' bins.
    pub more: &'a [Bins],
}

impl ControlBins<'_> {
    /// Number of controls.
    pub fn controls(&self) -> usize {
        1 + self.more.len()
    }

    /// Bins per control.
    pub fn count(&self) -> usize {
        self.first.count
    }

    /// Every control's bins, in order.
    pub fn iter(&self) -> impl Iterator<Item = &Bins> {
        std::iter::once(self.first).chain(self.more)
    }

    /// Control `k`'s bins (the first control's past the last).
    pub fn of(&self, k: usize) -> &Bins {
        k.checked_sub(1)
            .and_then(|j| self.more.get(j))
            .unwrap_or(self.first)
    }

    /// Checks every control's bins, that they have the same number, and that there are at
    /// most [`physics::MAX_CONTROLS`] controls.
    pub fn validate(&self) -> Result<()> {
        for b in self.iter() {
            b.validate()?;
        }
        if self.controls() > physics::MAX_CONTROLS {
            return Err(LearningError::Config(format!(
                "{} controls, at most {} are served",
                self.controls(),
                physics::MAX_CONTROLS
            )));
        }
        if let Some(b) = self.more.iter().find(|b| b.count != self.first.count) {
            return Err(LearningError::Config(format!(
                "every control needs the same number of bins: the first has {}, another {}",
                self.first.count, b.count
            )));
        }
        Ok(())
    }

    /// The controls the `logits` (one block of [`Self::count`] per control) stand for under
    /// `how`, control `k` read by its own bins.
    pub fn read(&self, logits: &[f32], how: Readout) -> physics::Controls {
        let mut out = physics::Controls::splat(0.0, self.controls());
        for ((v, b), block) in out
            .iter_mut()
            .zip(self.iter())
            .zip(logits.chunks_exact(self.count()))
        {
            *v = b.read(block, how);
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn readouts_pick_the_argmax_centre_or_the_softmax_mean() {
        let b = Bins {
            count: 5,
            min: -2.0,
            max: 2.0,
        };
        let logits = [0.0f32, 0.0, -30.0, 0.0, 1.0f32.ln() + 0.5];
        assert_eq!(b.read(&logits, Readout::Argmax), 2.0);
        // Softmax weights 1, 1, ~0, 1, e^0.5 on centres -2, -1, 0, 1, 2.
        let w = [1.0, 1.0, (-30.0f64).exp(), 1.0, 0.5f64.exp()];
        let want = (-2.0 * w[0] - w[1] + w[3] + 2.0 * w[4]) / w.iter().sum::<f64>();
        assert!((b.read(&logits, Readout::Mean) - want).abs() < 1e-6);
        // A symmetric bimodal distribution reads as its mean, 0, not an extreme.
        let bimodal = [3.0f32, -5.0, -5.0, -5.0, 3.0];
        assert!(b.read(&bimodal, Readout::Mean).abs() < 1e-9);
        assert_eq!(b.read(&bimodal, Readout::Argmax), -2.0);
    }

    #[test]
    fn default_bins_map_to_nearest_centres() {
        let b = Bins::default();
        b.validate().unwrap();
        assert!((b.width() - 0.16).abs() < 1e-12);
        assert_eq!(b.index(0.0), 25);
        assert_eq!(b.centre(25), 0.0);
        assert_eq!(b.index(-4.0), 0);
        assert_eq!(b.index(4.0), 50);
        assert_eq!(b.index(100.0), 50);
        assert_eq!(b.index(-7.0), 0);
        assert_eq!(b.index(0.079), 25);
        assert_eq!(b.index(0.081), 26);
        for k in 0..b.count {
            assert_eq!(b.index(b.centre(k)), k);
        }
        // The nearest centre, halves away from the lower one: f64::round on the scaled
        // value, at and a few ulps either side of every half-way point.
        let by_round = |lambda: f64| {
            let x = (lambda.clamp(b.min, b.max) - b.min) / b.width();
            (x.round() as usize).min(b.count - 1)
        };
        for k in 0..b.count {
            let half = b.min + (k as f64 + 0.5) * b.width();
            for ulps in -4i64..=4 {
                let lambda = f64::from_bits((half.to_bits() as i64 + ulps) as u64);
                assert_eq!(b.index(lambda), by_round(lambda), "{lambda}");
            }
        }
        assert!(Bins { count: 1, ..b }.validate().is_err());
        assert!(
            Bins {
                min: 1.0,
                max: 1.0,
                ..b
            }
            .validate()
            .is_err()
        );
    }
}
