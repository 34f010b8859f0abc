//! Decision transformer for ground-state preparation on the Ising chain (PHYSICS.md
//! "Learning": tokens (return-to-go, record, action) per step; Chen et al., "Decision
//! Transformer", NeurIPS 2021), in candle from ops with backward passes (STACK.md).
//!
//! # The control string
//!
//! An episode of `steps` intervals is cut into `segments` segments of `m = steps / segments`
//! intervals. The control is piecewise linear between knots `lambda(k) = s_k + o_k` at the
//! segment boundaries, where `s_k = lambda_0 + (lambda_T - lambda_0) k / segments` is the linear
//! sweep and `o_k` an offset from it. The endpoints are pinned: `o_0 = o_segments = 0`, so the
//! control starts at `lambda_0` (the spec's initial control) and ends at `lambda_T`, whose
//! Hamiltonian defines the final energy. The `segments - 1` interior offsets are the actions,
//! one of [`DtConfig::bins`] equally spaced values on `[-max, max]` (an odd count, so the
//! middle bin is offset 0 and the all-middle string is exactly the linear sweep). Interval
//! `j = k m + i` holds `lambda(k) + (lambda(k + 1) - lambda(k)) i / m` (zero-order hold per
//! interval, DESIGN.md), clipped to the episode's bounds.
//!
//! # Tokens and causality
//!
//! Decision `k` (`k = 0..segments - 1`) chooses knot `k + 1`. It is taken after measurement
//! `k m` (the first interval of segment `k`, whose control depends on knot `k` only) and its
//! token is the sum of four embeddings: the return-to-go (a linear layer of
//! `(R - rtg_shift) / rtg_scale`), the record since the previous decision (a linear layer of
//! `sum dr / sqrt(m dt)`, the noise part of unit variance), the previous action (a learned
//! embedding of its bin; a start token of index `bins` for `k = 0`) and the time (a learned
//! embedding of `k`). The reward is terminal, so the return-to-go is the episode's return
//! `R = -E_T / g` at every token (`E_T = <H(lambda_T)>` of the final state, `g` the chain
//! coupling). Causally masked pre-norm self-attention blocks (the [`crate::transformer`]
//! blocks), a final layer norm and a linear head give logits over the bins at every token;
//! the logits of token `k` depend on tokens `0..=k` only.
//!
//! Weights are named `rtg`, `rec`, `act`, `pos`, `layers.{i}.{ln1,attn.{q,k,v,o},ln2,ff}`,
//! `ln_f`, `head`.

use crate::bins::Bins;
use crate::error::{LearningError, Result};
use crate::transformer::{Attention, DTYPE, FeedForward, LayerNorm, causal_mask};
use candle_core::{D, Device, Module, Tensor};
use candle_nn::{Embedding, Init, Linear, VarBuilder};
use physics::{EpisodeSpec, ModelSpec};
use policies::{Observation, Policy, PolicyError};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use std::path::Path;

/// Weights file of a decision-transformer folder.
pub const DT_WEIGHTS_FILE: &str = "model.safetensors";
/// Config file of a decision-transformer folder.
pub const DT_CONFIG_FILE: &str = "decision-transformer.json";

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
        let cfg: Self = crate::json_file::read(path.as_ref())?;
        cfg.validate()?;
        Ok(cfg)
    }

    /// Writes the config as JSON.
    pub fn save(&self, path: impl AsRef<Path>) -> Result<()> {
        crate::json_file::write(path.as_ref(), self)
    }
}

#[derive(Clone, Debug)]
struct Block {
    ln1: LayerNorm,
    attn: Attention,
    ln2: LayerNorm,
    ff: FeedForward,
}

/// The decision-transformer network (see the module documentation).
#[derive(Clone, Debug)]
pub struct DtNet {
    rtg: Linear,
    rec: Linear,
    act: Embedding,
    pos: Tensor,
    layers: Vec<Block>,
    ln_f: LayerNorm,
    head: Linear,
    config: DtConfig,
}

impl DtNet {
    /// Builds the network of `cfg` (validated) with weights from `vb` (a `VarMap` for training,
    /// safetensors for loading).
    pub fn new(cfg: &DtConfig, vb: VarBuilder) -> Result<Self> {
        cfg.validate()?;
        let d = cfg.d_model;
        let eps = cfg.layer_norm_eps;
        let randn = Init::Randn {
            mean: 0.0,
            stdev: 0.1,
        };
        let layers = (0..cfg.layers)
            .map(|i| {
                let vb = vb.pp("layers").pp(i);
                Ok(Block {
                    ln1: LayerNorm::new(d, eps, vb.pp("ln1"))?,
                    attn: Attention::sized(d, cfg.heads, vb.pp("attn"))?,
                    ln2: LayerNorm::new(d, eps, vb.pp("ln2"))?,
                    ff: FeedForward::sized(d, cfg.ff, vb.pp("ff"))?,
                })
            })
            .collect::<Result<_>>()?;
        let act = vb
            .pp("act")
            .get_with_hints((cfg.bins.count + 1, d), "weight", randn)?;
        Ok(Self {
            rtg: candle_nn::linear(1, d, vb.pp("rtg"))?,
            rec: candle_nn::linear(1, d, vb.pp("rec"))?,
            act: Embedding::new(act, d),
            pos: vb
                .pp("pos")
                .get_with_hints((cfg.decisions(), d), "weight", randn)?,
            layers,
            ln_f: LayerNorm::new(d, eps, vb.pp("ln_f"))?,
            head: candle_nn::linear(d, cfg.bins.count, vb.pp("head"))?,
            config: cfg.clone(),
        })
    }

    /// Loads a folder written by training ([`DT_WEIGHTS_FILE`] + [`DT_CONFIG_FILE`]) on the CPU.
    pub fn load(dir: impl AsRef<Path>) -> Result<Self> {
        let dir = dir.as_ref();
        let cfg = DtConfig::load(dir.join(DT_CONFIG_FILE))?;
        let weights = dir.join(DT_WEIGHTS_FILE);
        if !weights.is_file() {
            return Err(LearningError::io(
                &weights,
                std::io::Error::new(std::io::ErrorKind::NotFound, "no weights file"),
            ));
        }
        // SAFETY: the file is only read; it is not modified while mapped (a file replaced
        // under a running process is the caller's concern, as for any mmap reader).
        let vb = unsafe {
            VarBuilder::from_mmaped_safetensors(&[weights.as_path()], DTYPE, &Device::Cpu)?
        };
        Self::new(&cfg, vb)
    }

    /// The configuration.
    pub fn config(&self) -> &DtConfig {
        &self.config
    }

    /// Logits `[B, L, bins]` from the normalised returns-to-go `rtg` `[B, L]`, the scaled
    /// segment records `rec` `[B, L]` (f32) and the previous actions `prev` `[B, L]` (u32; the
    /// start token `bins` first), `L <= decisions`.
    pub fn forward(&self, rtg: &Tensor, rec: &Tensor, prev: &Tensor) -> Result<Tensor> {
        let l = prev.dim(1)?;
        let mut x = self
            .rtg
            .forward(&rtg.unsqueeze(2)?)?
            .add(&self.rec.forward(&rec.unsqueeze(2)?)?)?
            .add(&self.act.forward(prev)?)?
            .broadcast_add(&self.pos.narrow(0, 0, l)?.unsqueeze(0)?)?;
        let mask = causal_mask(l, l, 0, x.device())?;
        for blk in &self.layers {
            let h = blk.ln1.forward(&x)?;
            x = (&x + blk.attn.forward(&h, &h, &mask)?)?;
            x = (&x + blk.ff.forward(&blk.ln2.forward(&x)?)?)?;
        }
        Ok(self.head.forward(&self.ln_f.forward(&x)?)?)
    }

    /// The logits of the last token of each row, `[B, bins]`, as f32 rows.
    pub fn last_logits(
        &self,
        rtg: &[Vec<f32>],
        rec: &[Vec<f32>],
        prev: &[Vec<u32>],
    ) -> Result<Vec<Vec<f32>>> {
        let b = prev.len();
        let l = prev.first().map_or(0, Vec::len);
        if l == 0 || l > self.config.decisions() {
            return Err(LearningError::Config(format!(
                "{l} tokens: need 1..={}",
                self.config.decisions()
            )));
        }
        let dev = &Device::Cpu;
        let flat = |v: &[Vec<f32>]| v.iter().flatten().copied().collect::<Vec<_>>();
        let rtg = Tensor::from_vec(flat(rtg), (b, l), dev)?;
        let rec = Tensor::from_vec(flat(rec), (b, l), dev)?;
        let prev = Tensor::from_vec(prev.iter().flatten().copied().collect(), (b, l), dev)?;
        let logits = self.forward(&rtg, &rec, &prev)?;
        Ok(logits.narrow(1, l - 1, 1)?.squeeze(1)?.to_vec2()?)
    }

    /// Cross-entropy of the actions of a batch (teacher forcing over every token).
    pub fn loss(&self, batch: &DtBatch, device: &Device) -> Result<Tensor> {
        let (b, l) = (batch.rows, batch.len);
        let rtg = Tensor::from_slice(&batch.rtg, (b, l), device)?;
        let rec = Tensor::from_slice(&batch.rec, (b, l), device)?;
        let prev = Tensor::from_slice(&batch.prev, (b, l), device)?;
        let target = Tensor::from_slice(&batch.target, b * l, device)?;
        let logits = self.forward(&rtg, &rec, &prev)?;
        let logits = logits.reshape((b * l, self.config.bins.count))?;
        let logp = candle_nn::ops::log_softmax(&logits, D::Minus1)?;
        Ok(candle_nn::loss::nll(&logp, &target)?)
    }
}

/// A training batch of whole episodes, row-major `[rows, len]`.
#[derive(Clone, Debug, Default)]
pub struct DtBatch {
    /// Episodes.
    pub rows: usize,
    /// Tokens per episode.
    pub len: usize,
    /// Normalised returns-to-go.
    pub rtg: Vec<f32>,
    /// Scaled segment records.
    pub rec: Vec<f32>,
    /// Previous actions (start token first).
    pub prev: Vec<u32>,
    /// Actions.
    pub target: Vec<u32>,
}

/// The bookkeeping of one episode under a knot string: segment records, actions, knots and
/// the control of every interval (see the module documentation). The same code serves the
/// in-process rollouts and [`DecisionTransformerPolicy`].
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

/// The trained decision transformer as a feedback policy: conditioned on a target return,
/// it accumulates the record over each segment and picks the next knot at every segment
/// boundary (see the module documentation); between decisions it interpolates.
#[derive(Clone, Debug)]
pub struct DecisionTransformerPolicy {
    net: DtNet,
    target_return: f64,
    decode: Decode,
    seed: u64,
    episode: Option<(DtEpisode, ChaCha8Rng)>,
}

impl DecisionTransformerPolicy {
    /// The policy of `net`, conditioned on its config's target return, greedy.
    pub fn new(net: DtNet) -> Self {
        Self {
            target_return: net.config().target_return,
            net,
            decode: Decode::Greedy,
            seed: 0,
            episode: None,
        }
    }

    /// Loads a folder written by `qloop train --policy decision-transformer`.
    pub fn load(dir: impl AsRef<Path>) -> Result<Self> {
        Ok(Self::new(DtNet::load(dir)?))
    }

    /// Conditions on the return `target` (`-E/g`) instead of the config's.
    pub fn with_target_return(mut self, target: f64) -> Self {
        self.target_return = target;
        self
    }

    /// Picks bins by `decode`, sampling (if it does) from streams of `seed`.
    pub fn with_decode(mut self, decode: Decode, seed: u64) -> Self {
        self.decode = decode;
        self.seed = seed;
        self
    }

    /// The return the policy is conditioned on.
    pub fn target_return(&self) -> f64 {
        self.target_return
    }

    /// The network.
    pub fn net(&self) -> &DtNet {
        &self.net
    }

    /// The episode's actions so far (bins), after [`Policy::reset`].
    pub fn actions(&self) -> &[u32] {
        self.episode.as_ref().map_or(&[], |(e, _)| &e.actions)
    }
}

impl Policy for DecisionTransformerPolicy {
    fn name(&self) -> &str {
        "decision-transformer"
    }

    fn reset(&mut self, spec: &EpisodeSpec) -> policies::Result<()> {
        let ep = DtEpisode::new(spec, self.net.config())?;
        let rng = decode_rng(self.seed, spec.seed, spec.episode);
        self.episode = Some((ep, rng));
        Ok(())
    }

    fn act(&mut self, obs: &Observation<'_>) -> policies::Result<f64> {
        let Some((ep, rng)) = self.episode.as_mut() else {
            return Err(PolicyError::NotReset(self.name().into()));
        };
        let step = obs.step as usize;
        let dr = obs.dr.first().copied().unwrap_or(0.0);
        if ep.observe(step, dr) {
            let cfg = self.net.config();
            let l = ep.records.len();
            let r = ((self.target_return - cfg.rtg_shift) / cfg.rtg_scale) as f32;
            let mut prev = vec![cfg.bins.count as u32];
            prev.extend_from_slice(&ep.actions);
            let logits = self
                .net
                .last_logits(&[vec![r; l]], std::slice::from_ref(&ep.records), &[prev])
                .map_err(|e| PolicyError::Unsupported {
                    policy: "decision-transformer".into(),
                    reason: e.to_string(),
                })?;
            ep.decide(choose(&logits[0], self.decode, rng));
        }
        Ok(ep.control(step + 1))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_nn::VarMap;

    fn net(cfg: &DtConfig, seed: u64) -> DtNet {
        let vm = VarMap::new();
        DtNet::new(
            cfg,
            crate::init::seeded_var_builder(&vm, seed, DTYPE, &Device::Cpu),
        )
        .unwrap()
    }

    #[test]
    fn logits_of_token_k_ignore_later_tokens() {
        let cfg = DtConfig::tiny();
        let net = net(&cfg, 1);
        let l = cfg.decisions();
        let rtg = vec![vec![0.3f32; l]];
        let rec: Vec<Vec<f32>> = vec![(0..l).map(|k| (k as f32 * 0.7).sin()).collect()];
        let prev: Vec<Vec<u32>> = vec![(0..l).map(|k| (k % 5) as u32).collect()];
        let run = |rtg: &[Vec<f32>], rec: &[Vec<f32>], prev: &[Vec<u32>]| -> Vec<Vec<f32>> {
            let b = Tensor::from_vec(rtg[0].clone(), (1, l), &Device::Cpu).unwrap();
            let r = Tensor::from_vec(rec[0].clone(), (1, l), &Device::Cpu).unwrap();
            let p = Tensor::from_vec(prev[0].clone(), (1, l), &Device::Cpu).unwrap();
            net.forward(&b, &r, &p)
                .unwrap()
                .squeeze(0)
                .unwrap()
                .to_vec2()
                .unwrap()
        };
        let base = run(&rtg, &rec, &prev);
        for j in [0usize, 3, l - 1] {
            let mut rec2 = rec.clone();
            rec2[0][j] += 3.0;
            let mut prev2 = prev.clone();
            prev2[0][j] = (prev2[0][j] + 2) % 6;
            let out = run(&rtg, &rec2, &prev2);
            for k in 0..l {
                let diff = base[k]
                    .iter()
                    .zip(&out[k])
                    .map(|(a, b)| (a - b).abs())
                    .fold(0.0f32, f32::max);
                if k < j {
                    assert!(
                        diff <= 1e-6,
                        "token {j} changed the logits of {k} by {diff}"
                    );
                } else if k == j {
                    assert!(diff > 1e-4, "token {j} did not reach its own logits");
                }
            }
        }
    }

    #[test]
    fn knots_interpolate_with_pinned_endpoints_and_zero_offsets_are_the_sweep() {
        let cfg = DtConfig::tiny();
        let spec = crate::refine::IsingTask {
            steps: 16,
            ..crate::refine::IsingTask::tiny(2)
        }
        .spec(0, 0)
        .unwrap();
        let (l0, lt, _) = ising_endpoints(&spec).unwrap();
        let mut ep = DtEpisode::new(&spec, &cfg).unwrap();
        let mut decisions = 0;
        for j in 0..spec.steps {
            if ep.observe(j, 0.1) {
                ep.decide(cfg.sweep_bin());
                decisions += 1;
            }
            let want = l0 + (lt - l0) * (j + 1) as f64 / spec.steps as f64;
            assert!(
                (ep.control(j + 1) - want.min(lt)).abs() < 1e-12,
                "interval {}",
                j + 1
            );
        }
        assert_eq!(decisions, cfg.decisions());
        assert_eq!(ep.control(0), l0);
        assert_eq!(ep.control(spec.steps), lt);
        // Records sum dr over the intervals since the previous decision, scaled by
        // 1/sqrt(m dt): the first covers interval 0 only, the others m = 2 intervals.
        let s = 1.0 / (2.0 * spec.dt).sqrt();
        assert!((ep.records[0] as f64 - 0.1 * s).abs() < 1e-5);
        assert!((ep.records[1] as f64 - 0.2 * s).abs() < 1e-5);
    }
}
