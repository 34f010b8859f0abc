//! The recurrent baselines of the source paper (`docs/physics.md`, "What the learned policies see":
//! a vanilla RNN and a GRU, hidden 128, over a window of the last 60 record increments plus the
//! initial state), in candle ([`RecurrentNet`], configured by [`RecurrentConfig`]).
//!
//! # Inputs, window and causality
//!
//! The hidden state starts from the initial state: `h_0 = tanh(W_init rho0 + b_init)` (the 8
//! features of [`crate::data::dataset::rho_features`]). Step `k` reads
//! `x_k = (dr_k * dr_scale, u_k * control_scale)`, where `u_k` is the control held over
//! interval `k` (the previous applied control; the episode's initial control at `k = 0`); on a
//! model with several record channels and controls, every channel's increment and then every
//! control held, each control `j` times [`RecurrentConfig::control_factor_of`]`(j)`. It
//! updates
//!
//! ```text
//! RNN:  h' = tanh(W x + b_ih + U h + b_hh)
//! GRU:  r = sigmoid(W_r x + b_ir + U_r h + b_hr),   z = sigmoid(W_z x + b_iz + U_z h + b_hz)
//!       n = tanh(W_n x + b_in + r * (U_n h + b_hn)),  h' = (1 - z) * n + z * h
//! ```
//!
//! (PyTorch's `nn.RNN` / `nn.GRU` conventions, gates stacked `r, z, n`). Control `t` is
//! `head(h)` after the steps `s..=t` of its window, `s = max(0, t + 1 - window)`, run from `h_0`:
//! it depends on `dr_s..dr_t` and `u_s..u_t` only (and `u_t` is the control `t - 1`).
//!
//! A batch holds windows of different lengths left-padded to one width; a padded step has mask
//! 0 and leaves `h` unchanged exactly (`h = h + m (h' - h)`).
//!
//! Weights: `init.{weight,bias}` `[H, 8]`, `cell.{weight_ih [gH, I], weight_hh [gH, H],
//! bias_ih [gH], bias_hh [gH]}` (`g` = 1 for the RNN, 3 for the GRU; `I` = channels +
//! controls, 2 for one of each), `head.{weight,bias}` `[controls x bins, H]`: the table of
//! [`super::names`], shared with the fast path.

use super::config::{RecurrentConfig, RecurrentKind};
use super::names::{CELL_BIAS_HH, CELL_BIAS_IH, CELL_WEIGHT_HH, CELL_WEIGHT_IH, HEAD, INIT};
use crate::DTYPE;
use crate::error::{LearningError, Result};
use candle_core::{Device, Module, Tensor};
use candle_nn::{Init, Linear, VarBuilder};

/// `sigmoid(x) = (1 + tanh(x / 2)) / 2`, from ops with backward passes.
fn sigmoid(x: &Tensor) -> candle_core::Result<Tensor> {
    x.affine(0.5, 0.0)?.tanh()?.affine(0.5, 0.5)
}

/// The recurrent policy network (see the module documentation).
#[derive(Clone, Debug)]
pub struct RecurrentNet {
    init: Linear,
    weight_ih: Tensor,
    weight_hh: Tensor,
    bias_ih: Tensor,
    bias_hh: Tensor,
    head: Linear,
    config: RecurrentConfig,
}

impl RecurrentNet {
    /// Builds the network of `cfg` (validated) with weights from `vb`. The cell's weights and
    /// biases are uniform on `[-1/sqrt(H), 1/sqrt(H)]` (PyTorch's initialisation).
    pub fn new(cfg: &RecurrentConfig, vb: VarBuilder) -> Result<Self> {
        cfg.validate()?;
        let (h, g) = (cfg.hidden, cfg.kind.gates() * cfg.hidden);
        let k = 1.0 / (h as f64).sqrt();
        let u = Init::Uniform { lo: -k, up: k };
        Ok(Self {
            init: candle_nn::linear(8, h, vb.pp(INIT))?,
            weight_ih: vb.get_with_hints((g, cfg.inputs()), CELL_WEIGHT_IH, u)?,
            weight_hh: vb.get_with_hints((g, h), CELL_WEIGHT_HH, u)?,
            bias_ih: vb.get_with_hints(g, CELL_BIAS_IH, u)?,
            bias_hh: vb.get_with_hints(g, CELL_BIAS_HH, u)?,
            head: candle_nn::linear(h, cfg.controls() * cfg.bins.count, vb.pp(HEAD))?,
            config: cfg.clone(),
        })
    }

    /// The configuration.
    pub fn config(&self) -> &RecurrentConfig {
        &self.config
    }

    /// The logits of one window on the CPU (a batch of one, every step unmasked) of a network
    /// with one channel and one control: the record increments `dr` and the controls
    /// `applied` held over the same intervals.
    pub fn window_logits(&self, rho0: &[f32; 8], dr: &[f32], applied: &[f32]) -> Result<Vec<f32>> {
        let (dev, w) = (Device::Cpu, dr.len());
        if self.config.inputs() != 2 {
            return Err(LearningError::Config(
                "window_logits serves networks of one channel and one control".into(),
            ));
        }
        if applied.len() != w {
            return Err(LearningError::Config(format!(
                "{w} record increments but {} controls",
                applied.len()
            )));
        }
        Ok(self
            .forward(
                &Tensor::from_vec(rho0.to_vec(), (1, 8), &dev)?,
                &Tensor::from_vec(dr.to_vec(), (1, w), &dev)?,
                &Tensor::from_vec(applied.to_vec(), (1, w), &dev)?,
                &Tensor::ones((1, w), DTYPE, &dev)?,
            )?
            .squeeze(0)?
            .to_vec1()?)
    }

    /// Logits `[B, controls x bins]` of the control after the last step of each window, from
    /// `rho0` `[B, 8]`, the record increments `dr` `[B, W]` (or `[B, W, channels]`), the
    /// controls `applied` `[B, W]` (or `[B, W, controls]`) held over the same intervals, and
    /// `mask` `[B, W]` (1 for a step of the window, 0 for padding; a window's steps are its
    /// last ones). All f32; `W` may be anything up to memory.
    pub fn forward(
        &self,
        rho0: &Tensor,
        dr: &Tensor,
        applied: &Tensor,
        mask: &Tensor,
    ) -> Result<Tensor> {
        let hd = self.config.hidden;
        let w = dr.dim(1)?;
        // The inputs and the mask are constants (no gradient), so slicing them per step is
        // cheap; slicing a projection of every step would give each step's backward pass a
        // gradient the size of the whole sequence.
        let x = if dr.rank() == 2 && applied.rank() == 2 {
            Tensor::stack(
                &[
                    (dr * self.config.dr_scale)?,
                    (applied * self.config.control_factor())?,
                ],
                2,
            )?
        } else {
            let per_step = |t: &Tensor| -> Result<Tensor> {
                Ok(if t.rank() == 2 {
                    t.unsqueeze(2)?
                } else {
                    t.clone()
                })
            };
            let m = self.config.controls();
            let factors: Vec<f32> = (0..m)
                .map(|k| self.config.control_factor_of(k) as f32)
                .collect();
            let factors = Tensor::from_vec(factors, m, dr.device())?;
            Tensor::cat(
                &[
                    (per_step(dr)? * self.config.dr_scale)?,
                    per_step(applied)?.broadcast_mul(&factors)?,
                ],
                2,
            )?
        };
        // Per gate `i`: input weights `[H, 2]`, recurrent weights `[H, H]` (transposed for the
        // product) and biases.
        let gate = |i: usize| -> Result<[Tensor; 4]> {
            Ok([
                self.weight_ih.narrow(0, i * hd, hd)?.t()?,
                self.weight_hh.narrow(0, i * hd, hd)?.t()?,
                self.bias_ih.narrow(0, i * hd, hd)?,
                self.bias_hh.narrow(0, i * hd, hd)?,
            ])
        };
        let gates = (0..self.config.kind.gates())
            .map(gate)
            .collect::<Result<Vec<_>>>()?;
        let mut h = self.init.forward(rho0)?.tanh()?;
        for k in 0..w {
            let xk = x.narrow(1, k, 1)?.squeeze(1)?;
            // (W_i x + b_i, U_i h + b_h) of gate i.
            let pre = |g: &[Tensor; 4]| -> candle_core::Result<(Tensor, Tensor)> {
                Ok((
                    xk.matmul(&g[0])?.broadcast_add(&g[2])?,
                    h.matmul(&g[1])?.broadcast_add(&g[3])?,
                ))
            };
            let h_new = match self.config.kind {
                RecurrentKind::Rnn => {
                    let (a, b) = pre(&gates[0])?;
                    (a + b)?.tanh()?
                }
                RecurrentKind::Gru => {
                    let (xr, hr) = pre(&gates[0])?;
                    let (xz, hz) = pre(&gates[1])?;
                    let (xn, hn) = pre(&gates[2])?;
                    let r = sigmoid(&(xr + hr)?)?;
                    let z = sigmoid(&(xz + hz)?)?;
                    let n = (xn + (r * hn)?)?.tanh()?;
                    (&n + (z * (&h - &n)?)?)?
                }
            };
            let m = mask.narrow(1, k, 1)?;
            h = (&h + (h_new - &h)?.broadcast_mul(&m)?)?;
        }
        Ok(self.head.forward(&h)?)
    }
}
