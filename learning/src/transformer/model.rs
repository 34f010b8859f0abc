//! The encoder-decoder transformer of the source paper's feedback policy (`docs/physics.md`, "What
//! the learned policies see"), in candle, built only from ops that have backward passes
//! (hand-written layer norm, `ops::softmax(x, D::Minus1)`, no fused or flash kernels).
//!
//! # Tokens and causality
//!
//! - [`QuantumEncoder`]: token 0 is the initial state (`Re rho0`, `Im rho0`: 8 numbers, a
//!   linear layer); token `j + 1` is the record increment `dr_j` (times
//!   [`ModelConfig::dr_scale`], a linear layer from 1 number, or from one per channel of a
//!   model with several, [`ModelConfig::channels`]); plus positions. Its
//!   self-attention is causally masked, so the output at token `j + 1` depends on the initial
//!   state and `dr_0..dr_j` only.
//! - [`QuantumDecoder`]: token `t` is the control held over interval `t` (a learned embedding of
//!   its bin; a start token of index `bins` for `t = 0`; with several controls the sum of one
//!   embedding per control, [`ModelConfig::more_bins`]), plus positions; causally masked
//!   self-attention over tokens `0..=t`; cross-attention to encoder tokens `0..=t + 1` (the initial
//!   state and `dr_0..dr_t`); feed-forward; the logits over the bins (one block of `bins` per
//!   control). With the timing
//!   (`docs/physics.md`), the output at `t` is control `t`, computed from `dr_0..dr_t` and held
//!   over interval `t + 1`.
//!
//! Blocks are pre-norm: `x += Attn(LN(x))`, `x += FF(LN(x))`, `FF = W2 gelu(W1 x)` (tanh form),
//! and a final layer norm closes each stack (the blocks of [`super::layers`]). Weights are named
//! by the table of [`super::names`], shared with the fast path.

use super::config::{ModelConfig, Positions, sinusoids};
use super::layers::{Attention, FeedForward, LayerNorm, causal_mask};
use super::names::{
    self, DEC_HEAD, DEC_LN_F, DEC_POS, ENC_DR, ENC_INIT, ENC_LN_F, ENC_POS, WEIGHT,
};
use crate::error::Result;
use candle_core::{Module, Tensor};
use candle_nn::{Embedding, Init, Linear, VarBuilder};

/// A position table: learned (a variable) or sinusoidal (a constant).
#[derive(Clone, Debug)]
struct PositionTable(Tensor);

impl PositionTable {
    fn new(cfg: &ModelConfig, n: usize, vb: VarBuilder) -> Result<Self> {
        let d = cfg.d_model;
        Ok(Self(match cfg.positions {
            Positions::Learned => vb.get_with_hints(
                (n, d),
                WEIGHT,
                Init::Randn {
                    mean: 0.0,
                    stdev: 0.1,
                },
            )?,
            Positions::Sinusoidal => Tensor::from_vec(sinusoids(n, d), (n, d), vb.device())?,
        }))
    }

    /// Rows `0..len` as `[1, len, d]`.
    fn first(&self, len: usize) -> Result<Tensor> {
        Ok(self.0.narrow(0, 0, len)?.unsqueeze(0)?)
    }
}

#[derive(Clone, Debug)]
struct EncoderBlock {
    ln1: LayerNorm,
    attn: Attention,
    ln2: LayerNorm,
    ff: FeedForward,
}

/// The encoder over the initial-state token and one token per record increment (causally
/// masked; see the module documentation).
#[derive(Clone, Debug)]
pub struct QuantumEncoder {
    init: Linear,
    dr: Linear,
    pos: PositionTable,
    layers: Vec<EncoderBlock>,
    ln_f: LayerNorm,
    dr_scale: f64,
}

impl QuantumEncoder {
    /// The encoder of `cfg` under the network's root `vb` (the `enc.*` names of
    /// [`super::names`]).
    pub fn new(cfg: &ModelConfig, vb: VarBuilder) -> Result<Self> {
        let d = cfg.d_model;
        let eps = cfg.layer_norm_eps;
        let layers = (0..cfg.encoder_layers)
            .map(|i| {
                let n = names::encoder_block(i);
                Ok(EncoderBlock {
                    ln1: LayerNorm::new(d, eps, vb.pp(&n.ln1))?,
                    attn: Attention::new(cfg, vb.pp(&n.attn))?,
                    ln2: LayerNorm::new(d, eps, vb.pp(&n.ln2))?,
                    ff: FeedForward::new(cfg, vb.pp(&n.ff))?,
                })
            })
            .collect::<Result<_>>()?;
        Ok(Self {
            init: candle_nn::linear(8, d, vb.pp(ENC_INIT))?,
            dr: candle_nn::linear(cfg.channels, d, vb.pp(ENC_DR))?,
            pos: PositionTable::new(cfg, cfg.context + 1, vb.pp(ENC_POS))?,
            layers,
            ln_f: LayerNorm::new(d, eps, vb.pp(ENC_LN_F))?,
            dr_scale: cfg.dr_scale,
        })
    }

    /// `rho0`: `[B, 8]`, `dr`: `[B, T]` (one channel) or `[B, T, channels]` -> `[B, T + 1, d]`.
    pub fn forward(&self, rho0: &Tensor, dr: &Tensor) -> Result<Tensor> {
        let t = dr.dim(1)?;
        let init = self.init.forward(rho0)?.unsqueeze(1)?;
        let dr = if dr.rank() == 2 {
            dr.unsqueeze(2)?
        } else {
            dr.clone()
        };
        let rec = self.dr.forward(&(dr * self.dr_scale)?)?;
        let mut x = Tensor::cat(&[&init, &rec], 1)?.broadcast_add(&self.pos.first(t + 1)?)?;
        let mask = causal_mask(t + 1, t + 1, 0, x.device())?;
        for blk in &self.layers {
            let h = blk.ln1.forward(&x)?;
            x = (&x + blk.attn.forward(&h, &h, &mask)?)?;
            x = (&x + blk.ff.forward(&blk.ln2.forward(&x)?)?)?;
        }
        Ok(self.ln_f.forward(&x)?)
    }
}

#[derive(Clone, Debug)]
struct DecoderBlock {
    ln1: LayerNorm,
    self_attn: Attention,
    ln2: LayerNorm,
    cross_attn: Attention,
    ln3: LayerNorm,
    ff: FeedForward,
}

/// The decoder over the control tokens, with cross-attention to the encoder (see the module
/// documentation).
#[derive(Clone, Debug)]
pub struct QuantumDecoder {
    /// One embedding per control.
    tok: Vec<Embedding>,
    pos: PositionTable,
    layers: Vec<DecoderBlock>,
    ln_f: LayerNorm,
    head: Linear,
}

impl QuantumDecoder {
    /// The decoder of `cfg` under the network's root `vb` (the `dec.*` names of
    /// [`super::names`]).
    pub fn new(cfg: &ModelConfig, vb: VarBuilder) -> Result<Self> {
        let d = cfg.d_model;
        let eps = cfg.layer_norm_eps;
        let layers = (0..cfg.decoder_layers)
            .map(|i| {
                let n = names::decoder_block(i);
                Ok(DecoderBlock {
                    ln1: LayerNorm::new(d, eps, vb.pp(&n.ln1))?,
                    self_attn: Attention::new(cfg, vb.pp(&n.self_attn))?,
                    ln2: LayerNorm::new(d, eps, vb.pp(&n.ln2))?,
                    cross_attn: Attention::new(cfg, vb.pp(&n.cross_attn))?,
                    ln3: LayerNorm::new(d, eps, vb.pp(&n.ln3))?,
                    ff: FeedForward::new(cfg, vb.pp(&n.ff))?,
                })
            })
            .collect::<Result<_>>()?;
        let tok = (0..cfg.controls())
            .map(|k| {
                let table = vb.pp(names::decoder_tokens(k)).get_with_hints(
                    (cfg.bins.count + 1, d),
                    WEIGHT,
                    Init::Randn {
                        mean: 0.0,
                        stdev: 0.1,
                    },
                )?;
                Ok(Embedding::new(table, d))
            })
            .collect::<Result<_>>()?;
        Ok(Self {
            tok,
            pos: PositionTable::new(cfg, cfg.context, vb.pp(DEC_POS))?,
            layers,
            ln_f: LayerNorm::new(d, eps, vb.pp(DEC_LN_F))?,
            head: candle_nn::linear(d, cfg.controls() * cfg.bins.count, vb.pp(DEC_HEAD))?,
        })
    }

    /// `prev`: `[B, T]` (u32 token ids: the bin held over interval `t`, or `bins` at `t = 0`),
    /// or `[B, T, controls]` with several controls (one token per control), `memory`: the
    /// encoder output `[B, T + 1, d]` -> logits `[B, T, controls x bins]`.
    pub fn forward(&self, prev: &Tensor, memory: &Tensor) -> Result<Tensor> {
        let t = prev.dim(1)?;
        let s = memory.dim(1)?;
        let mut x = if prev.rank() == 2 {
            self.tok[0].forward(prev)?
        } else {
            let mut sum = self.tok[0].forward(&prev.narrow(2, 0, 1)?.squeeze(2)?)?;
            for (k, tok) in self.tok.iter().enumerate().skip(1) {
                sum = (sum + tok.forward(&prev.narrow(2, k, 1)?.squeeze(2)?)?)?;
            }
            sum
        };
        x = x.broadcast_add(&self.pos.first(t)?)?;
        let self_mask = causal_mask(t, t, 0, x.device())?;
        let cross_mask = causal_mask(t, s, 1, x.device())?;
        for blk in &self.layers {
            let h = blk.ln1.forward(&x)?;
            x = (&x + blk.self_attn.forward(&h, &h, &self_mask)?)?;
            let h = blk.ln2.forward(&x)?;
            x = (&x + blk.cross_attn.forward(&h, memory, &cross_mask)?)?;
            x = (&x + blk.ff.forward(&blk.ln3.forward(&x)?)?)?;
        }
        Ok(self.head.forward(&self.ln_f.forward(&x)?)?)
    }
}

/// The whole network: [`QuantumEncoder`] (the `enc.*` weights) and [`QuantumDecoder`] (the
/// `dec.*` weights).
#[derive(Clone, Debug)]
pub struct PolicyNet {
    /// The encoder.
    pub encoder: QuantumEncoder,
    /// The decoder.
    pub decoder: QuantumDecoder,
    config: ModelConfig,
}

impl PolicyNet {
    /// Builds the network of `cfg` (validated) with weights from `vb` (a `VarMap` for training,
    /// safetensors for loading).
    pub fn new(cfg: &ModelConfig, vb: VarBuilder) -> Result<Self> {
        cfg.validate()?;
        Ok(Self {
            encoder: QuantumEncoder::new(cfg, vb.clone())?,
            decoder: QuantumDecoder::new(cfg, vb)?,
            config: cfg.clone(),
        })
    }

    /// The configuration.
    pub fn config(&self) -> &ModelConfig {
        &self.config
    }

    /// Logits `[B, T, controls x bins]` of controls `0..T` from `rho0` `[B, 8]`, `dr` `[B, T]`
    /// or `[B, T, channels]` (f32) and the decoder tokens `prev` `[B, T]` or `[B, T, controls]`
    /// (u32, see [`QuantumDecoder::forward`]; all start tokens without
    /// [`ModelConfig::control_input`]).
    pub fn forward(&self, rho0: &Tensor, dr: &Tensor, prev: &Tensor) -> Result<Tensor> {
        let memory = self.encoder.forward(rho0, dr)?;
        if self.config.control_input {
            self.decoder.forward(prev, &memory)
        } else {
            let start = Tensor::full(self.config.bins.count as u32, prev.shape(), prev.device())?;
            self.decoder.forward(&start, &memory)
        }
    }
}

/// Decoder input tokens for teacher forcing: row `b` is `[start, bin_0, .., bin_{T-2}]` for
/// the teacher's bins `bins[b * t..(b + 1) * t]`, with `start = n_bins`. With several controls
/// a step holds `controls` bins (step-major), and the start step `controls` start tokens.
pub fn shift_right(bins: &[u32], t: usize, controls: usize, n_bins: usize) -> Vec<u32> {
    let mut out = Vec::with_capacity(bins.len());
    for row in bins.chunks_exact(t * controls) {
        out.extend(std::iter::repeat_n(n_bins as u32, controls));
        out.extend_from_slice(&row[..(t - 1) * controls]);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::DTYPE;
    use candle_core::Device;
    use candle_nn::VarMap;

    fn net(cfg: &ModelConfig) -> (VarMap, PolicyNet) {
        let vm = VarMap::new();
        let vb = VarBuilder::from_varmap(&vm, DTYPE, &Device::Cpu);
        let net = PolicyNet::new(cfg, vb).unwrap();
        (vm, net)
    }

    fn inputs(b: usize, t: usize, seed: u32) -> (Tensor, Tensor, Tensor) {
        // Deterministic pseudo-random inputs without an RNG crate: a Weyl sequence.
        let f = |k: usize| (((k as f64 + seed as f64) * 0.618_034).fract() - 0.5) as f32;
        let rho0: Vec<f32> = (0..b * 8).map(f).collect();
        let dr: Vec<f32> = (0..b * t).map(|k| 0.3 * f(k + 1000)).collect();
        let prev: Vec<u32> = (0..b * t)
            .map(|k| ((k * 7 + seed as usize) % 52) as u32)
            .collect();
        let dev = Device::Cpu;
        (
            Tensor::from_vec(rho0, (b, 8), &dev).unwrap(),
            Tensor::from_vec(dr, (b, t), &dev).unwrap(),
            Tensor::from_vec(prev, (b, t), &dev).unwrap(),
        )
    }

    #[test]
    fn every_parameter_gets_a_gradient() {
        for positions in [Positions::Learned, Positions::Sinusoidal] {
            let cfg = ModelConfig {
                positions,
                ..ModelConfig::default()
            };
            let (vm, net) = net(&cfg);
            let (rho0, dr, prev) = inputs(3, 12, 1);
            let logits = net.forward(&rho0, &dr, &prev).unwrap();
            assert_eq!(logits.dims(), &[3, 12, 51]);
            let targets = Tensor::from_vec(
                (0..36u32).map(|k| (k * 5) % 51).collect::<Vec<_>>(),
                36,
                &Device::Cpu,
            )
            .unwrap();
            let loss = candle_nn::loss::cross_entropy(&logits.reshape((36, 51)).unwrap(), &targets)
                .unwrap();
            let grads = loss.backward().unwrap();
            let vars = vm.data().lock().unwrap();
            // Encoder: init, dr (2 each), 2 x (2 norms x 2 + attention 8 + ff 4), ln_f 2 = 38;
            // decoder: tok 1, 2 x (3 norms x 2 + 2 attentions x 8 + ff 4), ln_f 2, head 2 = 57.
            let expected = 38 + 57;
            let learned = if positions == Positions::Learned {
                2
            } else {
                0
            };
            assert_eq!(vars.len(), expected + learned, "{positions:?}");
            drop(vars);
            assert_every_weight_has_a_gradient(&vm, &grads);
        }
    }

    /// Every variable of `vm` has a finite, nonzero gradient in `grads`.
    fn assert_every_weight_has_a_gradient(vm: &VarMap, grads: &candle_core::backprop::GradStore) {
        let vars = vm.data().lock().unwrap();
        for (name, var) in vars.iter() {
            let g = grads
                .get(var.as_tensor())
                .unwrap_or_else(|| panic!("{name} has no gradient"));
            let norm = g
                .sqr()
                .unwrap()
                .sum_all()
                .unwrap()
                .to_scalar::<f32>()
                .unwrap();
            assert!(norm > 0.0 && norm.is_finite(), "{name}: |g|^2 = {norm}");
        }
    }

    #[test]
    fn control_t_sees_only_dr_up_to_t() {
        let cfg = ModelConfig::default();
        let (_vm, net) = net(&cfg);
        let (b, t) = (2, 20);
        let (rho0, dr, prev) = inputs(b, t, 3);
        let base = net.forward(&rho0, &dr, &prev).unwrap();
        let base: Vec<Vec<Vec<f32>>> = base.to_vec3().unwrap();
        let dr_v: Vec<Vec<f32>> = dr.to_vec2().unwrap();
        for j in [0usize, 5, 13, 19] {
            let mut pert = dr_v.clone();
            for row in pert.iter_mut() {
                row[j] += 2.5;
            }
            let flat: Vec<f32> = pert.into_iter().flatten().collect();
            let dr2 = Tensor::from_vec(flat, (b, t), &Device::Cpu).unwrap();
            let out: Vec<Vec<Vec<f32>>> =
                net.forward(&rho0, &dr2, &prev).unwrap().to_vec3().unwrap();
            for bb in 0..b {
                for step in 0..t {
                    let diff = base[bb][step]
                        .iter()
                        .zip(&out[bb][step])
                        .map(|(x, y)| (x - y).abs())
                        .fold(0.0f32, f32::max);
                    if step < j {
                        assert!(diff <= 1e-6, "dr_{j} changed control {step} by {diff}");
                    } else if step == j {
                        // Control j is computed from dr_j: it must react.
                        assert!(diff > 1e-4, "dr_{j} did not change control {j}");
                    }
                }
            }
        }
        // Likewise the decoder token t (the control held over interval t) reaches only steps >= t.
        let prev_v: Vec<Vec<u32>> = prev.to_vec2().unwrap();
        let mut p2 = prev_v.clone();
        p2[0][10] = (p2[0][10] + 9) % 51;
        let p2 = Tensor::from_vec(
            p2.into_iter().flatten().collect::<Vec<_>>(),
            (b, t),
            &Device::Cpu,
        )
        .unwrap();
        let out: Vec<Vec<Vec<f32>>> = net.forward(&rho0, &dr, &p2).unwrap().to_vec3().unwrap();
        for step in 0..10 {
            for (x, y) in base[0][step].iter().zip(&out[0][step]) {
                assert!((x - y).abs() <= 1e-6);
            }
        }
        assert!(
            base[0][10]
                .iter()
                .zip(&out[0][10])
                .any(|(x, y)| (x - y).abs() > 1e-4)
        );
    }

    /// Two record channels and two controls: every weight (the second control's token table
    /// included) gets a gradient, the logits hold one block of bins per control, and control
    /// `t` depends on the second channel's `dr_0..dr_t` and the second control's tokens
    /// `0..=t` only.
    #[test]
    fn several_channels_and_controls_learn_and_stay_causal() {
        let cfg = ModelConfig {
            channels: 2,
            more_bins: vec![crate::Bins {
                count: 51,
                min: -1.0,
                max: 1.0,
            }],
            ..ModelConfig::tiny()
        };
        let (vm, net) = net(&cfg);
        let (b, t, dev) = (2, 12, Device::Cpu);
        let f = |k: usize| (((k as f64) * 0.618_034).fract() - 0.5) as f32;
        let rho0 = Tensor::from_vec((0..b * 8).map(f).collect::<Vec<_>>(), (b, 8), &dev).unwrap();
        let dr_v: Vec<f32> = (0..b * t * 2).map(|k| 0.3 * f(k + 100)).collect();
        let prev_v: Vec<u32> = (0..b * t * 2).map(|k| ((k * 7) % 52) as u32).collect();
        let dr = |v: &[f32]| Tensor::from_vec(v.to_vec(), (b, t, 2), &dev).unwrap();
        let prev = |v: &[u32]| Tensor::from_vec(v.to_vec(), (b, t, 2), &dev).unwrap();
        let logits = net.forward(&rho0, &dr(&dr_v), &prev(&prev_v)).unwrap();
        assert_eq!(logits.dims(), &[b, t, 2 * 51]);
        let targets: Vec<u32> = (0..b * t * 2).map(|k| ((k * 5) % 51) as u32).collect();
        let loss = candle_nn::loss::cross_entropy(
            &logits.reshape((b * t * 2, 51)).unwrap(),
            &Tensor::from_vec(targets, b * t * 2, &dev).unwrap(),
        )
        .unwrap();
        let grads = loss.backward().unwrap();
        assert!(vm.data().lock().unwrap().contains_key("dec.tok1.weight"));
        assert_every_weight_has_a_gradient(&vm, &grads);
        let base: Vec<Vec<Vec<f32>>> = logits.to_vec3().unwrap();
        let changed = |out: &Tensor, step: usize| -> f32 {
            let out: Vec<Vec<Vec<f32>>> = out.to_vec3().unwrap();
            base[0][step]
                .iter()
                .zip(&out[0][step])
                .map(|(x, y)| (x - y).abs())
                .fold(0.0, f32::max)
        };
        // The second channel's increment of interval 6 (trajectory 0).
        let mut d2 = dr_v.clone();
        d2[6 * 2 + 1] += 2.5;
        let out = net.forward(&rho0, &dr(&d2), &prev(&prev_v)).unwrap();
        assert!((0..6).all(|k| changed(&out, k) <= 1e-6));
        assert!(
            changed(&out, 6) > 1e-4,
            "channel 2 of dr_6 did not reach control 6"
        );
        // The second control's token of step 8.
        let mut p2 = prev_v.clone();
        p2[8 * 2 + 1] = (p2[8 * 2 + 1] + 9) % 51;
        let out = net.forward(&rho0, &dr(&dr_v), &prev(&p2)).unwrap();
        assert!((0..8).all(|k| changed(&out, k) <= 1e-6));
        assert!(
            changed(&out, 8) > 1e-4,
            "control 2's token 8 did not reach control 8"
        );
    }

    #[test]
    fn shift_right_prepends_the_start_token() {
        assert_eq!(
            shift_right(&[1, 2, 3, 4, 5, 6], 3, 1, 51),
            vec![51, 1, 2, 51, 4, 5]
        );
        assert_eq!(
            shift_right(&[1, 2, 3, 4, 5, 6, 7, 8], 2, 2, 9),
            vec![9, 9, 1, 2, 9, 9, 5, 6]
        );
    }
}
