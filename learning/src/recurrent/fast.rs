//! [`FastRecurrent`]: a trained [`crate::RecurrentNet`] as plain f32 arrays, for one control at
//! a time without allocation.
//!
//! Control `t` is the head of the window of steps `max(0, t + 1 - window)..=t` run from
//! `h_0 = tanh(W_init rho0 + b)`, as in [`crate::RecurrentNet::forward`]. Rather than re-running
//! that window at every step, a [`RecurrentState`] keeps every window that is still open (the
//! one of each start step `s > t - window`) and advances them all by the new input: the same
//! `window` cell updates per step, and the same arithmetic for each window as running it alone,
//! but the recurrent matrix product is batched over the windows, each weight read once for four
//! of them. The arithmetic is [`crate::kernels`]' (`Lin` with transposed weights,
//! on AVX2 + FMA where the CPU has it, [`Simd`]), with a branch-free `tanh` and `sigmoid` built
//! on its `exp`; the logits match candle's within 1e-5 (tested).

use super::config::{RecurrentConfig, RecurrentKind};
use super::names::{CELL_BIAS_HH, CELL_BIAS_IH, CELL_WEIGHT_HH, CELL_WEIGHT_IH, HEAD, INIT};
use crate::checkpoint::{BIAS, Tensors, WEIGHT, f32_weights, join, tensors_of_varmap};
use crate::error::{LearningError, Result};
use crate::kernels::{Lin, Simd, exp};
use candle_nn::VarMap;
use std::path::Path;

/// `tanh(x) = 1 - 2 / (1 + exp(2x))` (absolute error about 2e-7; saturates cleanly, since
/// [`exp`] clamps its argument).
#[inline(always)]
fn tanh<const FMA: bool>(x: f32) -> f32 {
    1.0 - 2.0 / (1.0 + exp::<FMA>(2.0 * x))
}

/// `sigmoid(x) = 1 / (1 + exp(-x))`.
#[inline(always)]
fn sigmoid<const FMA: bool>(x: f32) -> f32 {
    1.0 / (1.0 + exp::<FMA>(-x))
}

/// The network of a [`RecurrentConfig`] as plain f32 arrays.
#[derive(Clone, Debug)]
pub struct FastRecurrent {
    config: RecurrentConfig,
    simd: Simd,
    init: Lin,
    ih: Lin,
    hh: Lin,
    head: Lin,
}

/// One episode of a [`FastRecurrent`]: the hidden states of its open windows and scratch.
///
/// Window `s` (the steps `s..` from `h_0`) opens at step `s` and closes at step
/// `s + window - 1`, when its head gives that step's control; until then it is advanced one
/// step per call, together with the other open windows (at most `window`), in a ring of slots
/// `s % window`.
#[derive(Clone, Debug)]
pub struct RecurrentState {
    /// `h_0 = tanh(W_init rho0 + b)` of the episode.
    h0: Vec<f32>,
    steps: usize,
    /// `[window][hidden]`: the hidden state of window `s` in slot `s % window`.
    hs: Vec<f32>,
    /// `[gates hidden]`: the input projection of the current step (the same for every window).
    gx: Vec<f32>,
    /// `[window][gates hidden]`: each slot's recurrent projection, then its gates.
    gh: Vec<f32>,
    /// The step's scaled input: the channels' increments, then the controls held.
    x: Vec<f32>,
    logits: Vec<f32>,
}

impl FastRecurrent {
    /// The network of `config` from named tensors (the names of [`super::names`]).
    pub fn from_tensors(config: &RecurrentConfig, map: &Tensors) -> Result<Self> {
        config.validate()?;
        let h = config.hidden;
        let g = config.kind.gates() * h;
        let lin = |w: &str, b: &str, n_in: usize, n_out: usize| -> Result<Lin> {
            Ok(Lin::from_row_major(
                &f32_weights(map, w, &[n_out, n_in])?,
                f32_weights(map, b, &[n_out])?,
                n_in,
            ))
        };
        let layer = |prefix: &str, n_in: usize, n_out: usize| {
            lin(&join(prefix, WEIGHT), &join(prefix, BIAS), n_in, n_out)
        };
        Ok(Self {
            config: config.clone(),
            simd: Simd::detect(),
            init: layer(INIT, 8, h)?,
            ih: lin(CELL_WEIGHT_IH, CELL_BIAS_IH, config.inputs(), g)?,
            hh: lin(CELL_WEIGHT_HH, CELL_BIAS_HH, h, g)?,
            head: layer(HEAD, h, config.controls() * config.bins.count)?,
        })
    }

    /// The network of `config` from the variables of a [`VarMap`].
    pub fn from_varmap(config: &RecurrentConfig, varmap: &VarMap) -> Result<Self> {
        Self::from_tensors(config, &tensors_of_varmap(varmap)?)
    }

    /// The network of a safetensors weights file.
    pub fn load(config: &RecurrentConfig, weights: impl AsRef<Path>) -> Result<Self> {
        Self::from_tensors(config, &crate::checkpoint::read_tensors(weights.as_ref())?)
    }

    /// The network of safetensors weights held in memory.
    pub fn load_bytes(config: &RecurrentConfig, bytes: &[u8]) -> Result<Self> {
        Self::from_tensors(config, &crate::checkpoint::parse_tensors(bytes)?)
    }

    /// Its configuration.
    pub fn config(&self) -> &RecurrentConfig {
        &self.config
    }

    /// The instruction set in use ([`Simd::detect`] unless set by
    /// [`FastRecurrent::with_simd`]).
    pub fn simd(&self) -> Simd {
        self.simd
    }

    /// The same network on instruction set `simd`; an error if this CPU lacks it.
    pub fn with_simd(mut self, simd: Simd) -> Result<Self> {
        if !simd.available() {
            return Err(LearningError::Config(format!(
                "this CPU cannot run {simd:?}"
            )));
        }
        self.simd = simd;
        Ok(self)
    }

    /// An empty episode (call [`FastRecurrent::start`] before stepping).
    pub fn new_state(&self) -> RecurrentState {
        let c = &self.config;
        let g = c.kind.gates() * c.hidden;
        RecurrentState {
            h0: vec![0.0; c.hidden],
            steps: 0,
            hs: vec![0.0; c.window * c.hidden],
            gx: vec![0.0; g],
            gh: vec![0.0; c.window * g],
            x: vec![0.0; c.inputs()],
            logits: vec![0.0; c.controls() * c.bins.count],
        }
    }

    /// Starts an episode from the initial-state features ([`crate::data::dataset::rho_features`]).
    pub fn start(&self, s: &mut RecurrentState, rho0: &[f32; 8]) {
        s.steps = 0;
        #[cfg(target_arch = "x86_64")]
        if self.simd == Simd::Avx2Fma {
            // SAFETY: `simd` is `Avx2Fma` only when the CPU reported avx2 and fma
            // (`Simd::detect`, checked again by `with_simd`).
            unsafe { self.start_avx2(s, rho0) };
            return;
        }
        self.start_body::<false>(s, rho0);
    }

    /// Steps taken since [`FastRecurrent::start`].
    pub fn steps(&self, s: &RecurrentState) -> usize {
        s.steps
    }

    /// Step `t = steps()` of a network with one channel and one control: feeds the record
    /// increment `dr_t` and the control `applied` held over interval `t` to every open window,
    /// and returns the logits of control `t` (from the window of steps
    /// `max(0, t + 1 - window)..=t`). On a network of several channels or controls, the
    /// other inputs are 0 (use [`FastRecurrent::step_input`]).
    pub fn step<'s>(&self, s: &'s mut RecurrentState, dr: f32, applied: f32) -> &'s [f32] {
        s.x.iter_mut().for_each(|v| *v = 0.0);
        s.x[0] = dr * self.config.dr_scale as f32;
        s.x[self.config.channels] = applied * self.config.control_factor() as f32;
        self.run_step(s)
    }

    /// Step `t = steps()`: [`FastRecurrent::step`] with the step's record increments, one per
    /// channel, and the controls held over interval `t`, one per control; the logits are one
    /// block of `bins` per control. An error for another number of either than the network's.
    pub fn step_input<'s>(
        &self,
        s: &'s mut RecurrentState,
        dr: &[f32],
        applied: &[f64],
    ) -> Result<&'s [f32]> {
        let c = &self.config;
        if dr.len() != c.channels || applied.len() != c.controls() {
            return Err(LearningError::Config(format!(
                "the network reads {} record increments and {} controls per step, got {} and {}",
                c.channels,
                c.controls(),
                dr.len(),
                applied.len()
            )));
        }
        let scale = c.dr_scale as f32;
        for (x, &d) in s.x.iter_mut().zip(dr) {
            *x = d * scale;
        }
        for (k, (x, &u)) in s.x[c.channels..].iter_mut().zip(applied).enumerate() {
            *x = u as f32 * c.control_factor_of(k) as f32;
        }
        Ok(self.run_step(s))
    }

    /// Runs the step of the input in `s.x` on this network's instruction set.
    fn run_step<'s>(&self, s: &'s mut RecurrentState) -> &'s [f32] {
        #[cfg(target_arch = "x86_64")]
        if self.simd == Simd::Avx2Fma {
            // SAFETY: `simd` is `Avx2Fma` only when the CPU reported avx2 and fma
            // (`Simd::detect`, checked again by `with_simd`).
            unsafe { self.step_avx2(s) };
            return &s.logits;
        }
        self.step_body::<false>(s);
        &s.logits
    }

    /// The logits of the last step.
    pub fn logits<'s>(&self, s: &'s RecurrentState) -> &'s [f32] {
        &s.logits
    }

    /// [`FastRecurrent::start_body`] compiled for AVX2 + FMA.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    fn start_avx2(&self, s: &mut RecurrentState, rho0: &[f32; 8]) {
        self.start_body::<true>(s, rho0)
    }

    /// [`FastRecurrent::step_body`] compiled for AVX2 + FMA.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    fn step_avx2(&self, s: &mut RecurrentState) {
        self.step_body::<true>(s)
    }

    /// `h_0 = tanh(W_init rho0 + b)`.
    #[inline(always)]
    fn start_body<const FMA: bool>(&self, s: &mut RecurrentState, rho0: &[f32; 8]) {
        self.init.apply::<FMA>(rho0, &mut s.h0);
        for v in s.h0.iter_mut() {
            *v = tanh::<FMA>(*v);
        }
    }

    /// Opens window `t`, advances every open window by the input `s.x`, writes the logits of the
    /// oldest and closes it once it spans `window` steps. Each window's arithmetic is that of
    /// running it alone from `h_0` ([`Lin::apply_batch`] is bit-identical to [`Lin::apply`]).
    #[inline(always)]
    fn step_body<const FMA: bool>(&self, s: &mut RecurrentState) {
        let c = &self.config;
        let (w, hd) = (c.window, c.hidden);
        let g = c.kind.gates() * hd;
        let t = s.steps;
        let lo = (t + 1).saturating_sub(w);
        let open = t + 1 - lo;
        let slot = t % w;
        s.hs[slot * hd..(slot + 1) * hd].copy_from_slice(&s.h0);
        self.ih.apply::<FMA>(&s.x, &mut s.gx);
        // The open slots are lo % w, lo % w + 1, ... (mod w): at most two contiguous runs.
        let first = lo % w;
        let end = (first + open).min(w);
        self.hh
            .apply_batch::<FMA>(&s.hs[first * hd..end * hd], &mut s.gh[first * g..end * g]);
        let wrapped = first + open - end;
        if wrapped > 0 {
            self.hh
                .apply_batch::<FMA>(&s.hs[..wrapped * hd], &mut s.gh[..wrapped * g]);
        }
        for k in 0..open {
            let j = (first + k) % w;
            let h = &mut s.hs[j * hd..(j + 1) * hd];
            let gh = &mut s.gh[j * g..(j + 1) * g];
            match c.kind {
                RecurrentKind::Rnn => {
                    for ((h, gx), gh) in h.iter_mut().zip(&s.gx).zip(gh.iter()) {
                        *h = tanh::<FMA>(gx + gh);
                    }
                }
                RecurrentKind::Gru => {
                    let (xr, rest) = s.gx.split_at(hd);
                    let (xz, xn) = rest.split_at(hd);
                    let (hr, rest) = gh.split_at_mut(hd);
                    let (hz, hn) = rest.split_at_mut(hd);
                    // r into hr, z into hz, n into hn; then h = n + z (h - n).
                    for (r, x) in hr.iter_mut().zip(xr) {
                        *r = sigmoid::<FMA>(x + *r);
                    }
                    for (z, x) in hz.iter_mut().zip(xz) {
                        *z = sigmoid::<FMA>(x + *z);
                    }
                    for ((n, x), r) in hn.iter_mut().zip(xn).zip(hr.iter()) {
                        *n = tanh::<FMA>(x + r * *n);
                    }
                    for ((h, z), n) in h.iter_mut().zip(hz.iter()).zip(hn.iter()) {
                        *h = n + z * (*h - n);
                    }
                }
            }
        }
        self.head
            .apply::<FMA>(&s.hs[first * hd..(first + 1) * hd], &mut s.logits);
        s.steps += 1;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::recurrent::RecurrentNet;
    use candle_core::{Device, Tensor};

    #[test]
    fn fast_path_equals_the_candle_forward_pass() {
        let mut sets = vec![Simd::Portable];
        if Simd::detect() == Simd::Avx2Fma {
            sets.push(Simd::Avx2Fma);
        } else {
            eprintln!("this CPU has no AVX2 + FMA: only the portable path is checked");
        }
        let dev = Device::Cpu;
        for kind in [RecurrentKind::Rnn, RecurrentKind::Gru] {
            let cfg = RecurrentConfig {
                window: 12,
                ..RecurrentConfig::of(kind)
            };
            let (vm, net) = RecurrentNet::seeded(&cfg, 9).unwrap();
            let n = 30;
            let f = |k: usize| (((k as f64) * 0.754_877_7).fract() - 0.5) as f32;
            let rho0: [f32; 8] = std::array::from_fn(|k| f(k + 3));
            let dr: Vec<f32> = (0..n).map(|k| 0.4 * f(k + 50)).collect();
            let u: Vec<f32> = (0..n).map(|k| 8.0 * f(k + 90)).collect();
            // Candle: every control of the episode as one left-padded batch.
            let w = cfg.window;
            let (mut bdr, mut bu, mut bm) = (
                vec![0.0f32; n * w],
                vec![0.0f32; n * w],
                vec![0.0f32; n * w],
            );
            for t in 0..n {
                let len = (t + 1).min(w);
                for j in 0..len {
                    let (col, k) = (t * w + w - len + j, t + 1 - len + j);
                    bdr[col] = dr[k];
                    bu[col] = u[k];
                    bm[col] = 1.0;
                }
            }
            let rho = Tensor::from_vec(rho0.to_vec(), (1, 8), &dev)
                .unwrap()
                .repeat((n, 1))
                .unwrap();
            let full: Vec<Vec<f32>> = net
                .forward(
                    &rho,
                    &Tensor::from_vec(bdr, (n, w), &dev).unwrap(),
                    &Tensor::from_vec(bu, (n, w), &dev).unwrap(),
                    &Tensor::from_vec(bm, (n, w), &dev).unwrap(),
                )
                .unwrap()
                .to_vec2()
                .unwrap();
            for &simd in &sets {
                let fast = FastRecurrent::from_varmap(&cfg, &vm)
                    .unwrap()
                    .with_simd(simd)
                    .unwrap();
                let mut s = fast.new_state();
                // A state reused after another episode starts clean.
                fast.start(&mut s, &[0.3; 8]);
                fast.step(&mut s, 1.0, 2.0);
                fast.start(&mut s, &rho0);
                let mut worst = 0.0f32;
                for t in 0..n {
                    let logits = fast.step(&mut s, dr[t], u[t]);
                    for (a, b) in logits.iter().zip(&full[t]) {
                        worst = worst.max((a - b).abs());
                    }
                }
                assert_eq!(fast.steps(&s), n);
                assert!(
                    worst <= 1e-5,
                    "{kind} {simd:?}: max |logit difference| = {worst}"
                );
            }
        }
    }

    /// Two record channels and two controls (the second on other bounds): the fast path's
    /// logits are candle's within 1e-5, one block of bins per control, over windows that
    /// open, fill and slide; a step with another number of inputs is refused.
    #[test]
    fn several_channels_and_controls_match_the_candle_forward_pass() {
        use crate::Bins;
        let dev = Device::Cpu;
        for kind in [RecurrentKind::Rnn, RecurrentKind::Gru] {
            let cfg = RecurrentConfig {
                window: 5,
                hidden: 16,
                channels: 2,
                more_bins: vec![Bins {
                    count: 51,
                    min: -1.0,
                    max: 1.0,
                }],
                ..RecurrentConfig::of(kind)
            };
            assert_eq!(cfg.control_factor_of(1), 1.0);
            let (vm, net) = RecurrentNet::seeded(&cfg, 4).unwrap();
            let fast = FastRecurrent::from_varmap(&cfg, &vm).unwrap();
            let (n, w) = (12, cfg.window);
            let f = |k: usize| (((k as f64) * 0.754_877_7).fract() - 0.5) as f32;
            let rho0: [f32; 8] = std::array::from_fn(|k| f(k + 3));
            let dr: Vec<f32> = (0..2 * n).map(|k| 0.4 * f(k + 50)).collect();
            let u: Vec<f64> = (0..2 * n).map(|k| 4.0 * f(k + 90) as f64).collect();
            let mut s = fast.new_state();
            fast.start(&mut s, &rho0);
            let mut worst = 0.0f32;
            for t in 0..n {
                let logits = fast
                    .step_input(&mut s, &dr[2 * t..2 * t + 2], &u[2 * t..2 * t + 2])
                    .unwrap()
                    .to_vec();
                assert_eq!(logits.len(), 2 * 51);
                let len = (t + 1).min(w);
                let from = t + 1 - len;
                let window = |v: Vec<f32>| Tensor::from_vec(v, (1, len, 2), &dev).unwrap();
                let want: Vec<f32> = net
                    .forward(
                        &Tensor::from_vec(rho0.to_vec(), (1, 8), &dev).unwrap(),
                        &window(dr[2 * from..2 * (t + 1)].to_vec()),
                        &window(u[2 * from..2 * (t + 1)].iter().map(|&x| x as f32).collect()),
                        &Tensor::ones((1, len), crate::DTYPE, &dev).unwrap(),
                    )
                    .unwrap()
                    .squeeze(0)
                    .unwrap()
                    .to_vec1()
                    .unwrap();
                for (a, b) in logits.iter().zip(&want) {
                    worst = worst.max((a - b).abs());
                }
            }
            assert!(worst <= 1e-5, "{kind}: max |logit difference| = {worst}");
            assert!(fast.step_input(&mut s, &[0.1], &[0.0, 0.0]).is_err());
            assert!(fast.step_input(&mut s, &[0.1, 0.2], &[0.0]).is_err());
        }
    }

    #[test]
    fn fast_tanh_and_sigmoid_are_accurate() {
        let mut worst = 0.0f64;
        for k in 0..=20_000 {
            let x = -30.0 + 60.0 * k as f32 / 20_000.0;
            for (a, b) in [
                (tanh::<false>(x), (x as f64).tanh()),
                (tanh::<true>(x), (x as f64).tanh()),
                (sigmoid::<false>(x), 1.0 / (1.0 + (-x as f64).exp())),
            ] {
                worst = worst.max((a as f64 - b).abs());
            }
        }
        assert!(worst < 5e-7, "worst absolute error {worst}");
    }
}
