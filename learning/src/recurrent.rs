//! The recurrent baselines of the source paper (PHYSICS.md "Learning": a vanilla RNN and a GRU,
//! hidden 128, over a window of the last 60 record increments plus the initial state), in
//! candle ([`RecurrentNet`], configured by [`RecurrentConfig`]).
//!
//! # Inputs, window and causality
//!
//! The hidden state starts from the initial state: `h_0 = tanh(W_init rho0 + b_init)` (the 8
//! features of [`crate::dataset::rho_features`]). Step `k` reads
//! `x_k = (dr_k * dr_scale, u_k * control_scale)`, where `u_k` is the control held over
//! interval `k` (the previous applied control; the episode's initial control at `k = 0`), and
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
//! Weights: `init.{weight,bias}` `[H, 8]`, `cell.{weight_ih [gH, 2], weight_hh [gH, H],
//! bias_ih [gH], bias_hh [gH]}` (`g` = 1 for the RNN, 3 for the GRU), `head.{weight,bias}`
//! `[bins, H]`.

use crate::bins::{Bins, Readout};
use crate::dataset::Dataset;
use crate::error::{LearningError, Result};
use crate::init::seeded_var_builder;
use crate::train::TrainNet;
use crate::transformer::DTYPE;
use candle_core::{Device, Module, Tensor};
use candle_nn::{Init, Linear, VarBuilder, VarMap};
use rand::SeedableRng;
use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng;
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

/// Validation samples of a recurrent training run at most: a fixed pseudo-random subset of
/// the validation set's (trajectory, step) pairs when it has more (each pair costs a whole
/// window of steps, so validating on every pair of a long-episode dataset would dominate).
pub const MAX_VALIDATION_SAMPLES: usize = 8192;

/// Sizes and input conventions of a [`RecurrentNet`]. Defaults: the paper's baseline sizes
/// (hidden 128, window 60), a GRU, 51 bins on [-4, 4], `dr_scale = 1 / sqrt(0.03)`,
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

    /// Checks that the sizes and scales are usable.
    pub fn validate(&self) -> Result<()> {
        self.bins.validate()?;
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
        let cfg: Self = crate::json_file::read(path.as_ref())?;
        cfg.validate()?;
        Ok(cfg)
    }

    /// Writes the config as JSON.
    pub fn save(&self, path: impl AsRef<Path>) -> Result<()> {
        crate::json_file::write(path.as_ref(), self)
    }
}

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
        let cell = vb.pp("cell");
        Ok(Self {
            init: candle_nn::linear(8, h, vb.pp("init"))?,
            weight_ih: cell.get_with_hints((g, 2), "weight_ih", u)?,
            weight_hh: cell.get_with_hints((g, h), "weight_hh", u)?,
            bias_ih: cell.get_with_hints(g, "bias_ih", u)?,
            bias_hh: cell.get_with_hints(g, "bias_hh", u)?,
            head: candle_nn::linear(h, cfg.bins.count, vb.pp("head"))?,
            config: cfg.clone(),
        })
    }

    /// A network of `cfg` on the CPU with fresh weights drawn from `seed`
    /// ([`crate::init::seeded_var_builder`]), and the [`VarMap`] that holds them.
    pub fn seeded(cfg: &RecurrentConfig, seed: u64) -> Result<(VarMap, Self)> {
        let vm = VarMap::new();
        let net = Self::new(cfg, seeded_var_builder(&vm, seed, DTYPE, &Device::Cpu))?;
        Ok((vm, net))
    }

    /// The configuration.
    pub fn config(&self) -> &RecurrentConfig {
        &self.config
    }

    /// The logits of one window on the CPU (a batch of one, every step unmasked): the record
    /// increments `dr` and the controls `applied` held over the same intervals.
    pub fn window_logits(&self, rho0: &[f32; 8], dr: &[f32], applied: &[f32]) -> Result<Vec<f32>> {
        let (dev, w) = (Device::Cpu, dr.len());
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

    /// Logits `[B, bins]` of the control after the last step of each window, from `rho0`
    /// `[B, 8]`, the record increments `dr` `[B, W]`, the controls `applied` `[B, W]` held over
    /// the same intervals, and `mask` `[B, W]` (1 for a step of the window, 0 for padding; a
    /// window's steps are its last ones). All f32; `W` may be anything up to memory.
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
        let x = Tensor::stack(
            &[
                (dr * self.config.dr_scale)?,
                (applied * self.config.control_factor())?,
            ],
            2,
        )?;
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

/// The windows of the training samples `samples` of `data`: sample `p` is control `t = p %
/// steps` of trajectory `p / steps`. Returns `rho0 [B, 8]`, `dr [B, W]`, `applied [B, W]`
/// (the data's `applied` controls: the driver's in a driven dataset), `mask [B, W]` and the
/// teacher's bins `[B]` (u32), left-padded to the longest window of the
/// batch `W <= window`. The control applied over interval 0 is 0 (the data's initial control).
pub fn windows(
    data: &Dataset,
    samples: &[usize],
    window: usize,
    device: &Device,
) -> Result<[Tensor; 5]> {
    let t_max = data.steps;
    let width = samples
        .iter()
        .map(|&p| (p % t_max + 1).min(window))
        .max()
        .unwrap_or(1);
    let b = samples.len();
    let mut rho0 = Vec::with_capacity(b * 8);
    let mut dr = vec![0.0f32; b * width];
    let mut applied = vec![0.0f32; b * width];
    let mut mask = vec![0.0f32; b * width];
    let mut target = Vec::with_capacity(b);
    for (row, &p) in samples.iter().enumerate() {
        let (i, t) = (p / t_max, p % t_max);
        if i >= data.len() {
            return Err(LearningError::Dataset(format!(
                "sample {p} is past the {} trajectories of {t_max} steps",
                data.len()
            )));
        }
        rho0.extend_from_slice(&data.rho0[i * 8..(i + 1) * 8]);
        let len = (t + 1).min(window);
        let start = t + 1 - len;
        for (j, k) in (start..=t).enumerate() {
            let col = row * width + width - len + j;
            dr[col] = data.dr[i * t_max + k];
            applied[col] = if k == 0 {
                0.0
            } else {
                data.applied[i * t_max + k - 1]
            };
            mask[col] = 1.0;
        }
        target.push(data.bin[i * t_max + t]);
    }
    Ok([
        Tensor::from_vec(rho0, (b, 8), device)?,
        Tensor::from_vec(dr, (b, width), device)?,
        Tensor::from_vec(applied, (b, width), device)?,
        Tensor::from_vec(mask, (b, width), device)?,
        Tensor::from_vec(target, b, device)?,
    ])
}

impl TrainNet for RecurrentNet {
    type Config = RecurrentConfig;

    /// `base` with the data's bins, `dr_scale = 1 / sqrt(dt)` and `control_scale = 1 /
    /// lambda_max`.
    fn config_for(base: &RecurrentConfig, data: &Dataset) -> Result<RecurrentConfig> {
        let cfg = RecurrentConfig {
            bins: data.config.bins,
            dr_scale: 1.0 / data.config.dt.sqrt(),
            control_scale: 1.0 / data.config.lambda_max,
            ..base.clone()
        };
        cfg.validate()?;
        Ok(cfg)
    }

    fn build(config: &RecurrentConfig, vb: VarBuilder) -> Result<Self> {
        Self::new(config, vb)
    }

    /// One sample per (trajectory, step) pair.
    fn samples(data: &Dataset) -> usize {
        data.len() * data.steps
    }

    /// Every pair, or [`MAX_VALIDATION_SAMPLES`] of them drawn without replacement by a
    /// fixed-seed ChaCha8 stream (in increasing order).
    fn validation_samples(data: &Dataset) -> Vec<usize> {
        let mut all: Vec<usize> = (0..Self::samples(data)).collect();
        if all.len() > MAX_VALIDATION_SAMPLES {
            all.shuffle(&mut ChaCha8Rng::seed_from_u64(0x7661_6c69_6461_7465));
            all.truncate(MAX_VALIDATION_SAMPLES);
            all.sort_unstable();
        }
        all
    }

    /// The mean cross-entropy of the controls `idx`; the fidelity loss is the transformer's
    /// only (an error when `fidelity_weight > 0`).
    fn objective(
        &self,
        data: &Dataset,
        idx: &[usize],
        fidelity_weight: f64,
        dev: &Device,
    ) -> Result<Tensor> {
        if fidelity_weight != 0.0 {
            return Err(LearningError::Config(
                "the fidelity loss is implemented for the transformer only".into(),
            ));
        }
        let [rho0, dr, applied, mask, target] = windows(data, idx, self.config.window, dev)?;
        let logits = self.forward(&rho0, &dr, &applied, &mask)?;
        Ok(candle_nn::loss::cross_entropy(&logits, &target)?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn net(cfg: &RecurrentConfig) -> (VarMap, RecurrentNet) {
        RecurrentNet::seeded(cfg, 5).unwrap()
    }

    /// Deterministic pseudo-random numbers in [-0.5, 0.5) (a Weyl sequence).
    fn f(k: usize) -> f32 {
        (((k as f64) * 0.618_034).fract() - 0.5) as f32
    }

    fn tiny(kind: RecurrentKind) -> RecurrentConfig {
        RecurrentConfig {
            kind,
            hidden: 16,
            window: 6,
            ..RecurrentConfig::default()
        }
    }

    /// Logits of control `t` of one trajectory (`dr`, `u` its full record and controls held).
    fn control_logits(
        net: &RecurrentNet,
        rho0: &[f32],
        dr: &[f32],
        u: &[f32],
        t: usize,
    ) -> Vec<f32> {
        let w = net.config().window;
        let len = (t + 1).min(w);
        let s = t + 1 - len;
        let dev = Device::Cpu;
        net.forward(
            &Tensor::from_vec(rho0.to_vec(), (1, 8), &dev).unwrap(),
            &Tensor::from_vec(dr[s..=t].to_vec(), (1, len), &dev).unwrap(),
            &Tensor::from_vec(u[s..=t].to_vec(), (1, len), &dev).unwrap(),
            &Tensor::ones((1, len), DTYPE, &dev).unwrap(),
        )
        .unwrap()
        .squeeze(0)
        .unwrap()
        .to_vec1()
        .unwrap()
    }

    #[test]
    fn shapes_and_padding_leave_the_hidden_state_unchanged() {
        for kind in [RecurrentKind::Rnn, RecurrentKind::Gru] {
            let (_vm, net) = net(&tiny(kind));
            let dev = Device::Cpu;
            let rho0: Vec<f32> = (0..3 * 8).map(f).collect();
            let dr: Vec<f32> = (0..3 * 5).map(|k| 0.3 * f(k + 100)).collect();
            let u: Vec<f32> = (0..3 * 5).map(|k| 4.0 * f(k + 200)).collect();
            let ones = Tensor::ones((3, 5), DTYPE, &dev).unwrap();
            let logits = net
                .forward(
                    &Tensor::from_vec(rho0.clone(), (3, 8), &dev).unwrap(),
                    &Tensor::from_vec(dr.clone(), (3, 5), &dev).unwrap(),
                    &Tensor::from_vec(u.clone(), (3, 5), &dev).unwrap(),
                    &ones,
                )
                .unwrap();
            assert_eq!(logits.dims(), &[3, 51]);
            // Row 0 padded on the left by 4 garbage steps gives the same logits.
            let pad = |x: &[f32], junk: f32| -> Vec<f32> {
                let mut v = vec![junk; 4];
                v.extend_from_slice(&x[..5]);
                v
            };
            let mask: Vec<f32> = [0.0; 4].into_iter().chain([1.0; 5]).collect();
            let padded = net
                .forward(
                    &Tensor::from_vec(rho0[..8].to_vec(), (1, 8), &dev).unwrap(),
                    &Tensor::from_vec(pad(&dr, 7.0), (1, 9), &dev).unwrap(),
                    &Tensor::from_vec(pad(&u, -3.0), (1, 9), &dev).unwrap(),
                    &Tensor::from_vec(mask, (1, 9), &dev).unwrap(),
                )
                .unwrap();
            let a: Vec<f32> = logits.get(0).unwrap().to_vec1().unwrap();
            let b: Vec<f32> = padded.squeeze(0).unwrap().to_vec1().unwrap();
            assert_eq!(a, b, "{kind}");
        }
    }

    #[test]
    fn record_only_networks_ignore_the_applied_controls() {
        for kind in [RecurrentKind::Rnn, RecurrentKind::Gru] {
            let mut cfg = tiny(kind);
            let rho0: Vec<f32> = (0..8).map(|k| f(k + 3)).collect();
            let dr: Vec<f32> = (0..10).map(|k| 0.3 * f(k + 40)).collect();
            let u: Vec<f32> = (0..10).map(|k| 4.0 * f(k + 80)).collect();
            let u2: Vec<f32> = u.iter().map(|x| -x + 1.0).collect();
            let (_vm, with) = net(&cfg);
            assert_ne!(
                control_logits(&with, &rho0, &dr, &u, 5),
                control_logits(&with, &rho0, &dr, &u2, 5),
                "{kind}: the controls enter by default"
            );
            cfg.control_input = false;
            let (_vm, without) = net(&cfg);
            assert_eq!(
                control_logits(&without, &rho0, &dr, &u, 5),
                control_logits(&without, &rho0, &dr, &u2, 5),
                "{kind}"
            );
            assert_ne!(
                control_logits(&without, &rho0, &dr, &u, 5),
                control_logits(&without, &rho0, &u, &u, 5),
                "{kind}: the record still enters"
            );
        }
    }

    #[test]
    fn control_t_sees_only_its_window() {
        for kind in [RecurrentKind::Rnn, RecurrentKind::Gru] {
            let cfg = tiny(kind);
            let w = cfg.window;
            let (_vm, net) = net(&cfg);
            let n = 20;
            let rho0: Vec<f32> = (0..8).map(|k| f(k + 7)).collect();
            let dr: Vec<f32> = (0..n).map(|k| 0.3 * f(k + 50)).collect();
            let u: Vec<f32> = (0..n).map(|k| 4.0 * f(k + 90)).collect();
            let diff = |a: &[f32], b: &[f32]| {
                a.iter()
                    .zip(b)
                    .map(|(x, y)| (x - y).abs())
                    .fold(0.0f32, f32::max)
            };
            for t in [0usize, 3, 5, 6, 12, 19] {
                let base = control_logits(&net, &rho0, &dr, &u, t);
                for s in 0..n {
                    let mut dr2 = dr.clone();
                    dr2[s] += 2.5;
                    let d = diff(&base, &control_logits(&net, &rho0, &dr2, &u, t));
                    let inside = s <= t && s + w > t;
                    if inside {
                        assert!(
                            d > 1e-5,
                            "{kind}: dr_{s} inside the window of {t} changed nothing"
                        );
                    } else {
                        assert_eq!(
                            d, 0.0,
                            "{kind}: dr_{s} outside the window of {t} changed it"
                        );
                    }
                }
            }
            // Through the batch builder too: a dataset whose trajectory differs only after t,
            // or before the window, gives control t the same window.
            let data = Dataset {
                config: crate::DatasetConfig {
                    steps: n,
                    trajectories: 1,
                    ..crate::DatasetConfig::default()
                },
                steps: n,
                rho0: rho0.clone(),
                dr: dr.clone(),
                control: u[1..].iter().copied().chain([0.0]).collect(),
                bin: vec![3; n],
                final_fidelity: vec![0.5],
                applied: u[1..].iter().copied().chain([0.0]).collect(),
            };
            for t in [2usize, 10] {
                let [r, d, a, m, _] = windows(&data, &[t], w, &Device::Cpu).unwrap();
                let got: Vec<f32> = net
                    .forward(&r, &d, &a, &m)
                    .unwrap()
                    .squeeze(0)
                    .unwrap()
                    .to_vec1()
                    .unwrap();
                // Applied over interval k is control k - 1 (0 at k = 0).
                let mut held = u.clone();
                held[0] = 0.0;
                assert!(diff(&got, &control_logits(&net, &rho0, &dr, &held, t)) < 1e-6);
            }
        }
    }

    #[test]
    fn every_parameter_gets_a_gradient() {
        for kind in [RecurrentKind::Rnn, RecurrentKind::Gru] {
            let (vm, net) = net(&RecurrentConfig::of(kind));
            let dev = Device::Cpu;
            let (b, w) = (4, 9);
            let mask: Vec<f32> = (0..b * w)
                .map(|k| if k % w >= k / w { 1.0 } else { 0.0 })
                .collect();
            let logits = net
                .forward(
                    &Tensor::from_vec((0..b * 8).map(f).collect(), (b, 8), &dev).unwrap(),
                    &Tensor::from_vec((0..b * w).map(|k| f(k + 9)).collect(), (b, w), &dev)
                        .unwrap(),
                    &Tensor::from_vec((0..b * w).map(|k| 3.0 * f(k + 99)).collect(), (b, w), &dev)
                        .unwrap(),
                    &Tensor::from_vec(mask, (b, w), &dev).unwrap(),
                )
                .unwrap();
            let target = Tensor::from_vec(vec![1u32, 20, 33, 50], b, &dev).unwrap();
            let loss = candle_nn::loss::cross_entropy(&logits, &target).unwrap();
            let grads = loss.backward().unwrap();
            let vars = vm.data().lock().unwrap();
            assert_eq!(vars.len(), 8, "{kind}");
            for (name, var) in vars.iter() {
                let g = grads
                    .get(var.as_tensor())
                    .unwrap_or_else(|| panic!("{kind}: {name} has no gradient"));
                let norm = g
                    .sqr()
                    .unwrap()
                    .sum_all()
                    .unwrap()
                    .to_scalar::<f32>()
                    .unwrap();
                assert!(
                    norm > 0.0 && norm.is_finite(),
                    "{kind} {name}: |g|^2 = {norm}"
                );
            }
        }
    }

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
