//! Supervised training of the recurrent baselines: the windows of a batch of (trajectory, step)
//! samples, the [`TrainNet`] of [`RecurrentNet`], and networks of fresh seeded weights.

use super::init::seeded_var_builder;
use super::{Loss, TrainNet};
use crate::DTYPE;
use crate::data::dataset::{Dataset, per_step_shape};
use crate::error::{LearningError, Result};
use crate::recurrent::{RecurrentConfig, RecurrentNet};
use candle_core::{Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use rand::SeedableRng;
use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng;

/// Validation samples of a recurrent training run at most: a fixed pseudo-random subset of
/// the validation set's (trajectory, step) pairs when it has more (each pair costs a whole
/// window of steps, so validating on every pair of a long-episode dataset would dominate).
pub const MAX_VALIDATION_SAMPLES: usize = 8192;

impl RecurrentNet {
    /// A network of `cfg` on the CPU with fresh weights drawn from `seed`
    /// ([`seeded_var_builder`]), and the [`VarMap`] that holds them.
    pub fn seeded(cfg: &RecurrentConfig, seed: u64) -> Result<(VarMap, Self)> {
        let vm = VarMap::new();
        let net = Self::new(cfg, seeded_var_builder(&vm, seed, DTYPE, &Device::Cpu))?;
        Ok((vm, net))
    }
}

/// The windows of the training samples `samples` of `data`: sample `p` is control `t = p %
/// steps` of trajectory `p / steps`. Returns `rho0 [B, 8]`, `dr [B, W]`, `applied [B, W]`
/// (the data's `applied` controls: the driver's in a driven dataset), `mask [B, W]` and the
/// teacher's bins `[B]` (u32), left-padded to the longest window of the
/// batch `W <= window`. The control applied over interval 0 is 0 (the data's initial control).
/// With `c` record channels and `m` controls, `dr` is `[B, W, c]`, `applied` `[B, W, m]`
/// and the bins `[B m]` (sample-major).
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
    let (c, m) = (data.channels(), data.controls());
    let mut rho0 = Vec::with_capacity(b * 8);
    let mut dr = vec![0.0f32; b * width * c];
    let mut applied = vec![0.0f32; b * width * m];
    let mut mask = vec![0.0f32; b * width];
    let mut target = Vec::with_capacity(b * m);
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
            let step = i * t_max + k;
            dr[col * c..(col + 1) * c].copy_from_slice(&data.dr[step * c..(step + 1) * c]);
            if k > 0 {
                applied[col * m..(col + 1) * m]
                    .copy_from_slice(&data.applied[(step - 1) * m..step * m]);
            }
            mask[col] = 1.0;
        }
        let step = i * t_max + t;
        target.extend_from_slice(&data.bin[step * m..(step + 1) * m]);
    }
    Ok([
        Tensor::from_vec(rho0, (b, 8), device)?,
        Tensor::from_vec(dr, per_step_shape(b, width, c), device)?,
        Tensor::from_vec(applied, per_step_shape(b, width, m), device)?,
        Tensor::from_vec(mask, (b, width), device)?,
        Tensor::from_vec(target, b * m, device)?,
    ])
}

impl TrainNet for RecurrentNet {
    type Config = RecurrentConfig;

    /// `base` with the data's bins, channels, `dr_scale = 1 / sqrt(dt)` and `control_scale =
    /// 1 / lambda_max`.
    fn config_for(base: &RecurrentConfig, data: &Dataset) -> Result<RecurrentConfig> {
        let cfg = RecurrentConfig {
            bins: data.config.bins,
            more_bins: data.config.more_bins.clone(),
            channels: data.channels(),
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

    /// The mean cross-entropy of the controls `idx` (times its weight); the fidelity, regret,
    /// rotation and anchor losses are the transformer's only (an error when a weight is set).
    fn objective(
        &self,
        data: &Dataset,
        idx: &[usize],
        loss: &Loss,
        dev: &Device,
    ) -> Result<Tensor> {
        if loss.beyond_cross_entropy() || loss.cross_entropy != 1.0 {
            return Err(LearningError::Config(
                "the recurrent networks train on the cross-entropy alone (weight 1); the \
                 fidelity, regret, rotation and anchor losses are the transformer's"
                    .into(),
            ));
        }
        let [rho0, dr, applied, mask, target] = windows(data, idx, self.config().window, dev)?;
        let logits = self.forward(&rho0, &dr, &applied, &mask)?;
        // One row of bins per (sample, control): the targets' order.
        let logits = logits.reshape((idx.len() * data.controls(), data.config.bins.count))?;
        Ok(candle_nn::loss::cross_entropy(&logits, &target)?)
    }
}

/// The candle network's own tests, here because they draw seeded weights and cut windows out
/// of a dataset.
#[cfg(test)]
mod tests {
    use super::*;
    use crate::recurrent::RecurrentKind;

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
}
