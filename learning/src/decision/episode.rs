//! The bookkeeping of one episode under a knot string ([`DtEpisode`]) and the choice of a bin
//! from the logits ([`Decode`], [`choose`]); see the [module documentation](super).

use super::config::DtConfig;
use crate::data::bins::Bins;
use physics::{EpisodeSpec, ModelSpec};
use policies::PolicyError;
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

/// The bookkeeping of one episode under a knot string: segment records, actions, knots and
/// the control of every interval (see the module documentation). The same code serves the
/// in-process rollouts and [`super::DecisionTransformerPolicy`].
#[derive(Clone, Debug)]
pub struct DtEpisode {
    lambda_0: f64,
    lambda_t: f64,
    lo: f64,
    hi: f64,
    bins: Bins,
    segments: usize,
    m: usize,
    steps: usize,
    record_scale: f64,
    acc: f64,
    /// Scaled segment records, one per decision taken or due.
    pub records: Vec<f32>,
    /// Actions taken.
    pub actions: Vec<u32>,
    knots: Vec<f64>,
}

/// `(lambda_0, lambda_T, g)` of an Ising episode.
pub fn ising_endpoints(spec: &EpisodeSpec) -> std::result::Result<(f64, f64, f64), PolicyError> {
    match &spec.model {
        ModelSpec::Ising(p) => Ok((p.lambda_0, p.lambda_t, p.g)),
        other => Err(PolicyError::Unsupported {
            policy: "decision-transformer".into(),
            reason: format!("needs the ising chain, got {}", other.name()),
        }),
    }
}

impl DtEpisode {
    /// The bookkeeping of `spec` (an Ising episode whose steps `segments` divides).
    pub fn new(spec: &EpisodeSpec, cfg: &DtConfig) -> std::result::Result<Self, PolicyError> {
        let (lambda_0, lambda_t, _) = ising_endpoints(spec)?;
        let unsupported = |reason: String| PolicyError::Unsupported {
            policy: "decision-transformer".into(),
            reason,
        };
        if cfg.segments < 2 || !spec.steps.is_multiple_of(cfg.segments) {
            return Err(unsupported(format!(
                "{} segments must divide the episode's {} steps",
                cfg.segments, spec.steps
            )));
        }
        let m = spec.steps / cfg.segments;
        Ok(Self {
            lambda_0,
            lambda_t,
            lo: spec.lambda_min,
            hi: spec.lambda_max,
            bins: cfg.bins,
            segments: cfg.segments,
            m,
            steps: spec.steps,
            record_scale: 1.0 / (m as f64 * spec.dt).sqrt(),
            acc: 0.0,
            records: Vec::with_capacity(cfg.decisions()),
            actions: Vec::with_capacity(cfg.decisions()),
            knots: vec![lambda_0],
        })
    }

    /// The linear sweep at knot `k`.
    fn sweep(&self, k: usize) -> f64 {
        self.lambda_0 + (self.lambda_t - self.lambda_0) * k as f64 / self.segments as f64
    }

    /// Adds the record `dr` of interval `step`; returns whether a decision is due now (its
    /// record token has then been appended to [`DtEpisode::records`]).
    pub fn observe(&mut self, step: usize, dr: f64) -> bool {
        self.acc += dr;
        let k = step / self.m;
        if step.is_multiple_of(self.m) && k < self.segments - 1 && self.records.len() == k {
            self.records.push((self.acc * self.record_scale) as f32);
            self.acc = 0.0;
            true
        } else {
            false
        }
    }

    /// Takes the due decision: knot `k + 1` is the sweep plus the offset of `bin`.
    pub fn decide(&mut self, bin: u32) {
        let k = self.actions.len();
        self.actions.push(bin);
        let knot = self.sweep(k + 1) + self.bins.centre(bin as usize);
        self.knots.push(knot);
    }

    /// The control held over interval `j` (`lambda_T` from `j = steps` on).
    pub fn control(&self, j: usize) -> f64 {
        if j >= self.steps {
            return self.lambda_t.clamp(self.lo, self.hi);
        }
        let (s, i) = (j / self.m, j % self.m);
        let knot = |k: usize| {
            if k >= self.segments {
                self.lambda_t
            } else {
                self.knots.get(k).copied().unwrap_or_else(|| self.sweep(k))
            }
        };
        let a = knot(s);
        let l = if i == 0 {
            a
        } else {
            a + (knot(s + 1) - a) * i as f64 / self.m as f64
        };
        l.clamp(self.lo, self.hi)
    }
}

/// How a policy picks a bin from its logits.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Decode {
    /// The most likely bin (deterministic; evaluation and serving).
    Greedy,
    /// A draw from `softmax(logits / temperature)` (exploration in training rollouts).
    Sample {
        /// Softmax temperature.
        temperature: f64,
    },
}

/// The bin chosen from `logits` by `decode` (ties go to the lower bin).
pub fn choose(logits: &[f32], decode: Decode, rng: &mut ChaCha8Rng) -> u32 {
    match decode {
        Decode::Greedy => {
            logits
                .iter()
                .enumerate()
                .fold((0usize, f32::NEG_INFINITY), |best, (k, &v)| {
                    if v > best.1 { (k, v) } else { best }
                })
                .0 as u32
        }
        Decode::Sample { temperature } => {
            let t = temperature.max(1e-6);
            let max = logits.iter().copied().fold(f32::NEG_INFINITY, f32::max) as f64;
            let w: Vec<f64> = logits
                .iter()
                .map(|&v| ((v as f64 - max) / t).exp())
                .collect();
            let total: f64 = w.iter().sum();
            let mut u = rng.random::<f64>() * total;
            for (k, wk) in w.iter().enumerate() {
                u -= wk;
                if u <= 0.0 {
                    return k as u32;
                }
            }
            (w.len() - 1) as u32
        }
    }
}

/// The ChaCha8 generator of episode `(seed, episode)` of a sampling policy with seed `policy`.
pub fn decode_rng(policy: u64, seed: u64, episode: u64) -> ChaCha8Rng {
    const DOMAIN: u64 = 0x6474_2d73_616d_706c; // "dt-sampl"
    let mut rng =
        ChaCha8Rng::seed_from_u64(seed.rotate_left(17) ^ policy.wrapping_mul(0x9E37_79B9) ^ DOMAIN);
    rng.set_stream(episode);
    rng
}
