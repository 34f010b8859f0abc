//! The candle building blocks of the attention networks (the encoder-decoder transformer and
//! the decision transformer), built only from ops that have backward passes: a hand-written
//! layer norm, multi-head attention with `ops::softmax(x, D::Minus1)` (no fused or flash
//! kernels, so that every op can be differentiated on every device) and a `gelu` feed-forward
//! layer. Their weights are named by the leaves of [`super::names`].

use super::config::ModelConfig;
use super::names::{ATTN_K, ATTN_O, ATTN_Q, ATTN_V, BIAS, FC1, FC2, WEIGHT};
use crate::error::Result;
use candle_core::{D, Device, Module, Tensor};
use candle_nn::{Init, Linear, VarBuilder};

/// A large negative number added to masked attention scores (exp underflows to exactly 0).
const MASKED: f32 = -1e9;

/// Layer norm written out from differentiable ops: `(x - mean) / sqrt(var + eps) * w + b` over
/// the last dimension.
#[derive(Clone, Debug)]
pub struct LayerNorm {
    weight: Tensor,
    bias: Tensor,
    eps: f64,
}

impl LayerNorm {
    /// Weights `weight` (ones) and `bias` (zeros) of width `d` under `vb`.
    pub fn new(d: usize, eps: f64, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            weight: vb.get_with_hints(d, WEIGHT, Init::Const(1.0))?,
            bias: vb.get_with_hints(d, BIAS, Init::Const(0.0))?,
            eps,
        })
    }
}

impl Module for LayerNorm {
    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let mean = x.mean_keepdim(D::Minus1)?;
        let xc = x.broadcast_sub(&mean)?;
        let var = xc.sqr()?.mean_keepdim(D::Minus1)?;
        xc.broadcast_div(&(var + self.eps)?.sqrt()?)?
            .broadcast_mul(&self.weight)?
            .broadcast_add(&self.bias)
    }
}

/// Multi-head attention of queries from `x` over keys and values from `memory`, with an
/// additive mask.
#[derive(Clone, Debug)]
pub struct Attention {
    q: Linear,
    k: Linear,
    v: Linear,
    o: Linear,
    heads: usize,
}

impl Attention {
    /// Projections `q`, `k`, `v`, `o` (each `d -> d`) under `vb`.
    pub fn new(cfg: &ModelConfig, vb: VarBuilder) -> Result<Self> {
        Self::sized(cfg.d_model, cfg.heads, vb)
    }

    /// Projections of width `d` with `heads` heads (which must divide `d`) under `vb`.
    pub fn sized(d: usize, heads: usize, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            q: candle_nn::linear(d, d, vb.pp(ATTN_Q))?,
            k: candle_nn::linear(d, d, vb.pp(ATTN_K))?,
            v: candle_nn::linear(d, d, vb.pp(ATTN_V))?,
            o: candle_nn::linear(d, d, vb.pp(ATTN_O))?,
            heads,
        })
    }

    fn split(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let (b, l, d) = x.dims3()?;
        x.reshape((b, l, self.heads, d / self.heads))?
            .transpose(1, 2)?
            .contiguous()
    }

    /// `x`: `[B, L, d]`, `memory`: `[B, S, d]`, `mask`: `[L, S]` (0 or `MASKED`, -1e9) ->
    /// `[B, L, d]`.
    pub fn forward(&self, x: &Tensor, memory: &Tensor, mask: &Tensor) -> Result<Tensor> {
        let (b, l, d) = x.dims3()?;
        let scale = 1.0 / ((d / self.heads) as f64).sqrt();
        let q = self.split(&self.q.forward(x)?)?;
        let k = self.split(&self.k.forward(memory)?)?;
        let v = self.split(&self.v.forward(memory)?)?;
        let scores = (q.matmul(&k.t()?.contiguous()?)? * scale)?.broadcast_add(mask)?;
        let p = candle_nn::ops::softmax(&scores, D::Minus1)?;
        let y = p.matmul(&v)?.transpose(1, 2)?.reshape((b, l, d))?;
        Ok(self.o.forward(&y)?)
    }
}

/// `W2 gelu(W1 x)`.
#[derive(Clone, Debug)]
pub struct FeedForward {
    fc1: Linear,
    fc2: Linear,
}

impl FeedForward {
    /// Layers `fc1` (`d -> ff`) and `fc2` (`ff -> d`) under `vb`.
    pub fn new(cfg: &ModelConfig, vb: VarBuilder) -> Result<Self> {
        Self::sized(cfg.d_model, cfg.ff, vb)
    }

    /// Layers `fc1` (`d -> ff`) and `fc2` (`ff -> d`) under `vb`.
    pub fn sized(d: usize, ff: usize, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            fc1: candle_nn::linear(d, ff, vb.pp(FC1))?,
            fc2: candle_nn::linear(ff, d, vb.pp(FC2))?,
        })
    }
}

impl Module for FeedForward {
    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        self.fc2.forward(&self.fc1.forward(x)?.gelu()?)
    }
}

/// `[l, s]` mask: position `i` may attend to `j` iff `j <= i + shift`.
pub(crate) fn causal_mask(l: usize, s: usize, shift: usize, device: &Device) -> Result<Tensor> {
    let v: Vec<f32> = (0..l)
        .flat_map(|i| (0..s).map(move |j| if j <= i + shift { 0.0 } else { MASKED }))
        .collect();
    Ok(Tensor::from_vec(v, (l, s), device)?)
}
