//! [`FastRecurrent`]: a trained [`crate::RecurrentNet`] as plain f32 arrays, for one control at
//! a time without allocation.
//!
//! A [`RecurrentState`] keeps the episode's initial-state features and the scaled inputs of its
//! last `window` steps (a ring). Each [`FastRecurrent::step`] appends step `t`'s input and
//! re-runs the window exactly as [`crate::RecurrentNet::forward`] does (from
//! `h_0 = tanh(W_init rho0 + b)` over steps `max(0, t + 1 - window)..=t`), so a step costs
//! `window` cell updates. The arithmetic is [`crate::kernels`]' (`Lin` with transposed weights,
//! on AVX2 + FMA where the CPU has it, [`Simd`]), with a branch-free `tanh` and `sigmoid` built
//! on its `exp`; the logits match candle's within 1e-5 (tested).

use crate::error::{LearningError, Result};
use crate::kernels::{Lin, Simd, exp};
use crate::recurrent::{RecurrentConfig, RecurrentKind};
use candle_core::{Device, Tensor};
use candle_nn::VarMap;
use std::collections::HashMap;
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

/// One episode of a [`FastRecurrent`]: its inputs so far (the last `window`) and scratch.
#[derive(Clone, Debug)]
pub struct RecurrentState {
    rho0: [f32; 8],
    /// Scaled inputs `(dr_k dr_scale, u_k control_scale)` of the last `window` steps, a ring
    /// indexed by `k % window`.
    inputs: Vec<[f32; 2]>,
    steps: usize,
    h: Vec<f32>,
    gx: Vec<f32>,
    gh: Vec<f32>,
    logits: Vec<f32>,
}

fn weights(map: &HashMap<String, Tensor>, name: &str, shape: &[usize]) -> Result<Vec<f32>> {
    let t = map
        .get(name)
        .ok_or_else(|| LearningError::Config(format!("weight {name} is missing")))?;
    if t.dims() != shape {
        return Err(LearningError::Config(format!(
            "weight {name} has shape {:?}, expected {shape:?}",
            t.dims()
        )));
    }
    Ok(t.flatten_all()?
        .to_dtype(candle_core::DType::F32)?
        .to_vec1::<f32>()?)
}

impl FastRecurrent {
    /// The network of `config` from named tensors (the names of [`crate::recurrent`]).
    pub fn from_tensors(config: &RecurrentConfig, map: &HashMap<String, Tensor>) -> Result<Self> {
        config.validate()?;
        let h = config.hidden;
        let g = config.kind.gates() * h;
        let lin = |w: &str, b: &str, n_in: usize, n_out: usize| -> Result<Lin> {
            Ok(Lin::from_row_major(
                &weights(map, w, &[n_out, n_in])?,
                weights(map, b, &[n_out])?,
                n_in,
            ))
        };
        Ok(Self {
            config: config.clone(),
            simd: Simd::detect(),
            init: lin("init.weight", "init.bias", 8, h)?,
            ih: lin("cell.weight_ih", "cell.bias_ih", 2, g)?,
            hh: lin("cell.weight_hh", "cell.bias_hh", h, g)?,
            head: lin("head.weight", "head.bias", h, config.bins.count)?,
        })
    }

    /// The network of `config` from the variables of a [`VarMap`].
    pub fn from_varmap(config: &RecurrentConfig, varmap: &VarMap) -> Result<Self> {
        let map: HashMap<String, Tensor> = varmap
            .data()
            .lock()
            .map_err(|_| LearningError::Config("the VarMap lock is poisoned".into()))?
            .iter()
            .map(|(k, v)| (k.clone(), v.as_tensor().clone()))
            .collect();
        Self::from_tensors(config, &map)
    }

    /// The network of a safetensors weights file.
    pub fn load(config: &RecurrentConfig, weights: impl AsRef<Path>) -> Result<Self> {
        let map = candle_core::safetensors::load(weights.as_ref(), &Device::Cpu)?;
        Self::from_tensors(config, &map)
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
            rho0: [0.0; 8],
            inputs: vec![[0.0; 2]; c.window],
            steps: 0,
            h: vec![0.0; c.hidden],
            gx: vec![0.0; g],
            gh: vec![0.0; g],
            logits: vec![0.0; c.bins.count],
        }
    }

    /// Starts an episode from the initial-state features ([`crate::dataset::rho_features`]).
    pub fn start(&self, s: &mut RecurrentState, rho0: &[f32; 8]) {
        s.rho0 = *rho0;
        s.steps = 0;
    }

    /// Steps taken since [`FastRecurrent::start`].
    pub fn steps(&self, s: &RecurrentState) -> usize {
        s.steps
    }

    /// Step `t = steps()`: appends the record increment `dr_t` and the control `applied` held
    /// over interval `t`, runs the window and returns the logits of control `t`.
    pub fn step<'s>(&self, s: &'s mut RecurrentState, dr: f32, applied: f32) -> &'s [f32] {
        let w = self.config.window;
        s.inputs[s.steps % w] = [
            dr * self.config.dr_scale as f32,
            applied * self.config.control_scale as f32,
        ];
        s.steps += 1;
        #[cfg(target_arch = "x86_64")]
        if self.simd == Simd::Avx2Fma {
            // SAFETY: `simd` is `Avx2Fma` only when the CPU reported avx2 and fma
            // (`Simd::detect`, checked again by `with_simd`).
            unsafe { self.window_avx2(s) };
            return &s.logits;
        }
        self.window_body::<false>(s);
        &s.logits
    }

    /// The logits of the last step.
    pub fn logits<'s>(&self, s: &'s RecurrentState) -> &'s [f32] {
        &s.logits
    }

    /// [`FastRecurrent::window_body`] compiled for AVX2 + FMA.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    fn window_avx2(&self, s: &mut RecurrentState) {
        self.window_body::<true>(s)
    }

    /// Runs the window ending at the last step from `h_0` and writes the logits.
    #[inline(always)]
    fn window_body<const FMA: bool>(&self, s: &mut RecurrentState) {
        let c = &self.config;
        let (w, hd) = (c.window, c.hidden);
        self.init.apply::<FMA>(&s.rho0, &mut s.h);
        for v in s.h.iter_mut() {
            *v = tanh::<FMA>(*v);
        }
        let len = s.steps.min(w);
        for k in s.steps - len..s.steps {
            let x = s.inputs[k % w];
            self.ih.apply::<FMA>(&x, &mut s.gx);
            self.hh.apply::<FMA>(&s.h, &mut s.gh);
            match c.kind {
                RecurrentKind::Rnn => {
                    for ((h, gx), gh) in s.h.iter_mut().zip(&s.gx).zip(&s.gh) {
                        *h = tanh::<FMA>(gx + gh);
                    }
                }
                RecurrentKind::Gru => {
                    let (xr, rest) = s.gx.split_at_mut(hd);
                    let (xz, xn) = rest.split_at_mut(hd);
                    let (hr, rest) = s.gh.split_at(hd);
                    let (hz, hn) = rest.split_at(hd);
                    // r into xr, z into xz, n into xn; then h = n + z (h - n).
                    for (x, h) in xr.iter_mut().zip(hr) {
                        *x = sigmoid::<FMA>(*x + h);
                    }
                    for (x, h) in xz.iter_mut().zip(hz) {
                        *x = sigmoid::<FMA>(*x + h);
                    }
                    for ((x, r), h) in xn.iter_mut().zip(xr.iter()).zip(hn) {
                        *x = tanh::<FMA>(*x + r * h);
                    }
                    for ((h, z), n) in s.h.iter_mut().zip(xz.iter()).zip(xn.iter()) {
                        *h = n + z * (*h - n);
                    }
                }
            }
        }
        self.head.apply::<FMA>(&s.h, &mut s.logits);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::recurrent::RecurrentNet;
    use crate::transformer::DTYPE;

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
            let vm = VarMap::new();
            let net = RecurrentNet::new(&cfg, crate::init::seeded_var_builder(&vm, 9, DTYPE, &dev))
                .unwrap();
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
