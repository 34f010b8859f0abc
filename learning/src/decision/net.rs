//! The decision-transformer network in candle ([`DtNet`]) and its training batches
//! ([`DtBatch`]); see the [module documentation](super) for the tokens.

use super::config::DtConfig;
use super::names::{self, ACT, HEAD, LN_F, POS, REC, RTG};
use crate::checkpoint::{Checkpoint, Layout, WEIGHT};
use crate::error::{LearningError, Result};
use crate::transformer::layers::{Attention, FeedForward, LayerNorm, causal_mask};
use candle_core::{D, Device, Module, Tensor};
use candle_nn::{Embedding, Init, Linear, VarBuilder};
use std::path::Path;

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
                let n = names::block(i);
                Ok(Block {
                    ln1: LayerNorm::new(d, eps, vb.pp(&n.ln1))?,
                    attn: Attention::sized(d, cfg.heads, vb.pp(&n.attn))?,
                    ln2: LayerNorm::new(d, eps, vb.pp(&n.ln2))?,
                    ff: FeedForward::sized(d, cfg.ff, vb.pp(&n.ff))?,
                })
            })
            .collect::<Result<_>>()?;
        let act = vb
            .pp(ACT)
            .get_with_hints((cfg.bins.count + 1, d), WEIGHT, randn)?;
        Ok(Self {
            rtg: candle_nn::linear(1, d, vb.pp(RTG))?,
            rec: candle_nn::linear(1, d, vb.pp(REC))?,
            act: Embedding::new(act, d),
            pos: vb
                .pp(POS)
                .get_with_hints((cfg.decisions(), d), WEIGHT, randn)?,
            layers,
            ln_f: LayerNorm::new(d, eps, vb.pp(LN_F))?,
            head: candle_nn::linear(d, cfg.bins.count, vb.pp(HEAD))?,
            config: cfg.clone(),
        })
    }

    /// Loads a folder written by training ([`Layout::DECISION`]) on the CPU.
    pub fn load(dir: impl AsRef<Path>) -> Result<Self> {
        Self::from_checkpoint(&Checkpoint::read(dir.as_ref(), Layout::DECISION)?)
    }

    /// The network of a checkpoint read into memory.
    pub fn from_checkpoint(ck: &Checkpoint<DtConfig>) -> Result<Self> {
        Self::new(&ck.config, ck.var_builder())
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
