//! Supervised training of the transformer ([`crate::transformer::PolicyNet`]): its config for
//! a dataset, the teacher-forced batches (strided or not) and the objective (cross-entropy, the
//! fidelity loss, the regret loss and the rotation loss, weighted).

use super::fidelity_loss::{expected_fidelity_loss, next_fidelities};
use super::regret_loss::{action_values, expected_regret_loss, regrets};
use super::rotation_loss::{expected_rotation_loss, rotation_regrets};
use super::{Loss, TrainNet};
use crate::data::dataset::{Dataset, per_step_shape};
use crate::error::{LearningError, Result};
use crate::transformer::{ModelConfig, PolicyNet, shift_right};
use candle_core::{Device, Tensor};
use candle_nn::VarBuilder;

impl TrainNet for PolicyNet {
    type Config = ModelConfig;

    fn config_for(base: &ModelConfig, data: &Dataset) -> Result<ModelConfig> {
        config_for(base, data)
    }

    fn build(config: &ModelConfig, vb: VarBuilder) -> Result<Self> {
        PolicyNet::new(config, vb)
    }

    /// One sample per trajectory.
    fn samples(data: &Dataset) -> usize {
        data.len()
    }

    fn objective(
        &self,
        data: &Dataset,
        idx: &[usize],
        loss: &Loss,
        dev: &Device,
    ) -> Result<Tensor> {
        objective(self, data, idx, loss, dev)
    }
}

/// The model config for `data`: `base` with the data's bins and `dr_scale = 1 / sqrt(dt s)`
/// for the stride `s` (a token's noise has unit variance); an error if the trajectories are
/// longer than the context or not a whole number of strides.
pub fn config_for(base: &ModelConfig, data: &Dataset) -> Result<ModelConfig> {
    let cfg = ModelConfig {
        bins: data.config.bins,
        more_bins: data.config.more_bins.clone(),
        channels: data.channels(),
        dr_scale: 1.0 / (data.config.dt * base.stride.max(1) as f64).sqrt(),
        ..base.clone()
    };
    cfg.validate()?;
    if !data.steps.is_multiple_of(cfg.stride) {
        return Err(LearningError::Config(format!(
            "trajectories of {} steps are not a whole number of strides of {}",
            data.steps, cfg.stride
        )));
    }
    if cfg.tokens(data.steps) > cfg.context {
        return Err(LearningError::Config(format!(
            "trajectories of {} steps ({} tokens at stride {}) exceed the context of {}",
            data.steps,
            cfg.tokens(data.steps),
            cfg.stride,
            cfg.context
        )));
    }
    Ok(cfg)
}

/// One batch as tensors for a network of stride `stride`: `rho0 [B, 8]`, record tokens
/// `dr [B, T]`, decoder tokens `[B, T]`, targets `[B T]` with `T = steps / stride`. With `c`
/// record channels `dr` is `[B, T, c]`; with `m` controls the decoder tokens are `[B, T, m]`
/// and the targets `[B T m]` (step-major), each control's bins its own.
///
/// At stride 1 the target of step `k` is the teacher's bin. At stride `s > 1` token `j` carries
/// the sum of increments `j s .. (j + 1) s - 1`; its decision, made at step `k = (j + 1) s - 1`,
/// is held over the next `s` intervals, where the teacher applied its controls `k .. k + s - 1`
/// (fewer at the end of the episode). The target is the bin of their mean: the same total
/// rotation. (The teacher's control at step `k` alone would be a one-step rotation, which held
/// for `s` steps overshoots.) The decoder's tokens are the controls applied before, shifted
/// right: the previous targets, or in a driven dataset (DAgger) the bins of the driver's
/// controls at the decision steps, which is what the network reads in closed loop when it
/// drives.
pub fn batch(data: &Dataset, idx: &[usize], stride: usize, device: &Device) -> Result<[Tensor; 4]> {
    Ok(batch_and_applied(data, idx, stride, device)?.0)
}

/// [`batch`], and the bins of the controls applied at each decision step (`[B T]`, the
/// driver's in a driven dataset, the teacher's otherwise): the anchor's targets.
fn batch_and_applied(
    data: &Dataset,
    idx: &[usize],
    stride: usize,
    device: &Device,
) -> Result<([Tensor; 4], Vec<u32>)> {
    let sub = data.select(idx);
    let s = stride.max(1);
    let steps = data.steps;
    let (c, m) = (data.channels(), data.controls());
    let (b, t) = (idx.len(), steps / s);
    let grid = data.config.control_bins();
    let (dr, bins) = if s == 1 {
        (sub.dr, sub.bin)
    } else {
        // Channel q of token j: the sum of channel q's increments j s .. (j + 1) s - 1.
        let dr = sub
            .dr
            .chunks_exact(steps * c)
            .flat_map(|row| {
                (0..t).flat_map(move |j| {
                    (0..c).map(move |q| (j * s..(j + 1) * s).map(|k| row[k * c + q]).sum::<f32>())
                })
            })
            .collect();
        let bins = sub
            .control
            .chunks_exact(steps * m)
            .flat_map(|row| {
                (0..t).flat_map(move |j| {
                    (0..m).map(move |q| {
                        let held = (j + 1) * s - 1..((j + 2) * s - 1).min(steps);
                        let n = held.len() as f64;
                        let mean = held.map(|k| row[k * m + q] as f64).sum::<f64>() / n;
                        grid.of(q).index(mean) as u32
                    })
                })
            })
            .collect();
        (dr, bins)
    };
    // The decision of token j is applied from step (j + 1) s - 1 on.
    let applied: Vec<u32> = sub
        .applied
        .chunks_exact(steps * m)
        .flat_map(|row| {
            (0..t).flat_map(move |j| {
                (0..m).map(move |q| grid.of(q).index(row[((j + 1) * s - 1) * m + q] as f64) as u32)
            })
        })
        .collect();
    let prev = if data.config.driven() {
        shift_right(&applied, t, m, grid.count())
    } else {
        shift_right(&bins, t, m, grid.count())
    };
    Ok((
        [
            Tensor::from_vec(sub.rho0, (b, 8), device)?,
            Tensor::from_vec(dr, per_step_shape(b, t, c), device)?,
            Tensor::from_vec(prev, per_step_shape(b, t, m), device)?,
            Tensor::from_vec(bins, b * t * m, device)?,
        ],
        applied,
    ))
}

/// The decoder tokens a network of `cfg` would read in closed loop given its `logits`
/// `[B, T, controls x bins]`: the start token, then the bins of the controls its readout
/// takes from logits `0..T - 1` (as the served policy reads them), in the shape of the
/// batch's tokens (`[B, T]`, or `[B, T, controls]` with several).
fn own_tokens(logits: &Tensor, cfg: &ModelConfig) -> Result<Tensor> {
    let (b, t, n) = logits.dims3()?;
    let grid = cfg.control_bins();
    let m = grid.controls();
    let flat: Vec<f32> = logits.flatten_all()?.to_vec1()?;
    let mut tokens = Vec::with_capacity(b * t * m);
    for row in flat.chunks_exact(t * n) {
        tokens.extend(std::iter::repeat_n(grid.count() as u32, m));
        for l in row.chunks_exact(n).take(t - 1) {
            let read = grid.read(l, cfg.readout);
            tokens.extend(
                read.iter()
                    .enumerate()
                    .map(|(q, &v)| grid.of(q).index(v) as u32),
            );
        }
    }
    Ok(Tensor::from_vec(
        tokens,
        per_step_shape(b, t, m),
        logits.device(),
    )?)
}

/// `w term` (the term itself at weight 1).
fn weighted(term: Tensor, w: f64) -> Result<Tensor> {
    Ok(if w == 1.0 { term } else { term.affine(w, 0.0)? })
}

/// Mean cross-entropy per control of `net` on the trajectories `idx` of `data`.
pub fn loss_on(net: &PolicyNet, data: &Dataset, idx: &[usize]) -> Result<Tensor> {
    objective(net, data, idx, &Loss::CROSS_ENTROPY, &Device::Cpu)
}

/// The training objective on the trajectories `idx` of `data`: the mean cross-entropy, the
/// fidelity loss ([`crate::training::fidelity_loss`]), the regret loss
/// ([`crate::training::regret_loss`]) and the rotation loss
/// ([`crate::training::rotation_loss`]), weighted by `loss` (a term of weight 0 is skipped).
pub fn objective(
    net: &PolicyNet,
    data: &Dataset,
    idx: &[usize],
    loss: &Loss,
    dev: &Device,
) -> Result<Tensor> {
    let stride = net.config().stride;
    if loss.needs_stride_one() && stride != 1 {
        return Err(LearningError::Config(
            "the fidelity, regret and anchor losses are built for stride 1".into(),
        ));
    }
    if (loss.fidelity != 0.0 || loss.regret != 0.0 || loss.rotation != 0.0)
        && (data.channels() > 1 || data.controls() > 1)
    {
        return Err(LearningError::Config(
            "the fidelity, regret and rotation losses are built for one record channel and one control"
                .into(),
        ));
    }
    let ([rho0, dr, mut prev, target], applied) = batch_and_applied(data, idx, stride, dev)?;
    if net.config().control_input {
        for _ in 0..loss.own_tokens {
            prev = own_tokens(&net.forward(&rho0, &dr, &prev)?.detach(), net.config())?;
        }
    }
    let logits = net.forward(&rho0, &dr, &prev)?;
    let (b, t, _) = logits.dims3()?;
    // One row of bins per (trajectory, step, control): the targets' order.
    let (m, n) = (net.config().controls(), net.config().bins.count);
    let rows = b * t * m;
    let mut terms = Vec::new();
    if loss.cross_entropy != 0.0 {
        let ce = candle_nn::loss::cross_entropy(&logits.reshape((rows, n))?, &target)?;
        terms.push(weighted(ce, loss.cross_entropy)?);
    }
    if loss.fidelity != 0.0 {
        let table = next_fidelities(data, idx)?;
        let fl = expected_fidelity_loss(&logits, &table, dev)?;
        terms.push(weighted(fl, loss.fidelity)?);
    }
    if loss.anchor != 0.0 {
        let applied = Tensor::from_vec(applied, rows, dev)?;
        let anchor = candle_nn::loss::cross_entropy(&logits.reshape((rows, n))?, &applied)?;
        terms.push(weighted(anchor, loss.anchor)?);
    }
    if loss.regret != 0.0 {
        let table = regrets(data, &action_values(data)?, idx)?;
        let rl = expected_regret_loss(&logits, &table, dev)?;
        terms.push(weighted(rl, loss.regret)?);
    }
    if loss.rotation != 0.0 {
        let table = rotation_regrets(data, idx, stride)?;
        let rl = expected_rotation_loss(&logits, &table, dev)?;
        terms.push(weighted(rl, loss.rotation)?);
    }
    let mut terms = terms.into_iter();
    let first = terms
        .next()
        .ok_or_else(|| LearningError::Config("every loss weight is 0".into()))?;
    terms.try_fold(first, |acc, term| Ok((acc + term)?))
}

#[cfg(test)]
mod tests {
    use crate::data::dataset::{DatasetConfig, Driver, generate_driven};
    use policies::{PolicyConfig, build};

    /// `k` passes of the network's own readout fix its first `k` decoder tokens to what it
    /// reads in closed loop (decoding one control at a time): after `T` passes all of them.
    #[test]
    fn own_token_passes_reach_the_closed_loop_tokens() {
        use super::*;
        let data = crate::data::dataset::generate(
            &DatasetConfig {
                trajectories: 3,
                steps: 12,
                seed: 9,
                ..DatasetConfig::default()
            },
            false,
        )
        .unwrap();
        let cfg = config_for(&ModelConfig::tiny(), &data).unwrap();
        let varmap = candle_nn::VarMap::new();
        let vb = crate::training::init::seeded_var_builder(&varmap, 2, crate::DTYPE, &Device::Cpu);
        let net = PolicyNet::new(&cfg, vb).unwrap();
        let idx = [0usize, 1, 2];
        let [rho0, dr, data_tokens, _] = batch(&data, &idx, 1, &Device::Cpu).unwrap();
        let t = data.steps;
        // Closed loop: token j + 1 is the readout of control j given tokens 0..=j.
        let mut closed = vec![vec![cfg.bins.count as u32]; idx.len()];
        for j in 0..t - 1 {
            let prev: Vec<u32> = closed
                .iter()
                .flat_map(|row| row.iter().copied().chain(std::iter::repeat(0)).take(t))
                .collect();
            let prev = Tensor::from_vec(prev, (idx.len(), t), &Device::Cpu).unwrap();
            let logits: Vec<Vec<Vec<f32>>> =
                net.forward(&rho0, &dr, &prev).unwrap().to_vec3().unwrap();
            for (row, l) in closed.iter_mut().zip(&logits) {
                row.push(cfg.bins.index(cfg.bins.read(&l[j], cfg.readout)) as u32);
            }
        }
        let mut tokens = data_tokens.clone();
        let mut exact = Vec::new();
        for _ in 0..t {
            tokens = own_tokens(&net.forward(&rho0, &dr, &tokens).unwrap(), &cfg).unwrap();
            let got: Vec<Vec<u32>> = tokens.to_vec2().unwrap();
            exact.push(
                (0..t)
                    .take_while(|&j| got.iter().zip(&closed).all(|(g, c)| g[j] == c[j]))
                    .count(),
            );
        }
        for (k, &e) in exact.iter().enumerate() {
            assert!(e >= (k + 2).min(t), "pass {}: {e} tokens exact", k + 1);
        }
        let start: Vec<Vec<u32>> = data_tokens.to_vec2().unwrap();
        assert_ne!(
            start, closed,
            "the test needs data tokens that are not the network's"
        );
    }

    /// Two channels and two controls at stride 3: a record token holds each channel's sum
    /// over its three intervals, a target each control's bin of the mean it held over the
    /// next three, the decoder tokens the previous targets after two start tokens; and the
    /// objective of a network of the data's config is finite.
    #[test]
    fn strided_batches_of_two_channels_and_controls_sum_and_bin_each() {
        use super::*;
        let data = crate::data::dataset::generate(
            &crate::data::dataset::tests::two_channel_config(),
            false,
        )
        .unwrap();
        let (s, steps, dev) = (3, data.steps, Device::Cpu);
        let t = steps / s;
        let [_, dr, prev, target] = batch(&data, &[2, 5], s, &dev).unwrap();
        assert_eq!(dr.dims(), &[2, t, 2]);
        assert_eq!(prev.dims(), &[2, t, 2]);
        let dr: Vec<Vec<Vec<f32>>> = dr.to_vec3().unwrap();
        let prev: Vec<Vec<Vec<u32>>> = prev.to_vec3().unwrap();
        let target: Vec<u32> = target.to_vec1().unwrap();
        let grid = data.config.control_bins();
        for (row, i) in [2usize, 5].into_iter().enumerate() {
            for j in 0..t {
                for q in 0..2 {
                    let sum: f32 = (j * s..(j + 1) * s)
                        .map(|k| data.dr[(i * steps + k) * 2 + q])
                        .sum();
                    assert_eq!(dr[row][j][q], sum);
                    let held: Vec<f64> = ((j + 1) * s - 1..((j + 2) * s - 1).min(steps))
                        .map(|k| data.control[(i * steps + k) * 2 + q] as f64)
                        .collect();
                    let mean = held.iter().sum::<f64>() / held.len() as f64;
                    let bin = grid.of(q).index(mean) as u32;
                    assert_eq!(target[(row * t + j) * 2 + q], bin, "{i} {j} {q}");
                    let want_prev = if j == 0 {
                        grid.count() as u32
                    } else {
                        target[(row * t + j - 1) * 2 + q]
                    };
                    assert_eq!(prev[row][j][q], want_prev);
                }
            }
        }
        let cfg = config_for(
            &ModelConfig {
                stride: s,
                ..ModelConfig::tiny()
            },
            &data,
        )
        .unwrap();
        assert_eq!((cfg.channels, cfg.controls()), (2, 2));
        let varmap = candle_nn::VarMap::new();
        let vb = crate::training::init::seeded_var_builder(&varmap, 2, crate::DTYPE, &dev);
        let net = PolicyNet::new(&cfg, vb).unwrap();
        let l = loss_on(&net, &data, &[0, 1, 2]).unwrap();
        assert!(l.to_scalar::<f32>().unwrap().is_finite());
        let fidelity = Loss {
            fidelity: 1.0,
            ..Loss::CROSS_ENTROPY
        };
        // At stride 1, so that the refusal is the one of several channels and controls.
        let unstrided = ModelConfig { stride: 1, ..cfg };
        let fresh = candle_nn::VarMap::new();
        let net = PolicyNet::new(
            &unstrided,
            crate::training::init::seeded_var_builder(&fresh, 3, crate::DTYPE, &dev),
        )
        .unwrap();
        assert!(objective(&net, &data, &[0], &fidelity, &dev).is_err());
    }

    /// A driven dataset (its `applied` are the driver's controls, its labels the teacher's)
    /// feeds the driver's controls to the decoder and the teacher's bins as targets, at any
    /// stride; teacher data feed the previous targets.
    #[test]
    fn driven_datasets_feed_the_drivers_controls_to_the_decoder() {
        let driver = PolicyConfig::Constant(policies::ConstantConfig { lambda: 1.5 });
        let base = DatasetConfig {
            trajectories: 24,
            steps: 30,
            shard_size: 10,
            seed: 5,
            ..DatasetConfig::default()
        };
        let cfg = DatasetConfig {
            driver: Some(Driver {
                policy: driver.to_string(),
                weights: None,
            }),
            ..base.clone()
        };
        let make = || build(&driver);
        let data = generate_driven(&cfg, Some(&make), false).unwrap();
        assert!(crate::training::config_for(&crate::ModelConfig::tiny(), &data).is_ok());
        let grid = data.config.bins;
        let (start, held) = (grid.count as u32, grid.index(1.5) as u32);
        let dev = candle_core::Device::Cpu;
        for stride in [1usize, 2, 3] {
            let [_, _, prev, target] =
                crate::training::batch(&data, &[0, 3], stride, &dev).unwrap();
            let prev: Vec<Vec<u32>> = prev.to_vec2().unwrap();
            for row in &prev {
                assert_eq!(row[0], start);
                assert!(
                    row[1..].iter().all(|&b| b == held),
                    "stride {stride}: {row:?}"
                );
            }
            let target: Vec<u32> = target.to_vec1().unwrap();
            assert!(
                target.iter().any(|&b| b != held),
                "the teacher's labels vary"
            );
        }
        let teacher = crate::data::dataset::generate(&base, false).unwrap();
        let [_, _, prev, target] = crate::training::batch(&teacher, &[1], 1, &dev).unwrap();
        let (prev, target): (Vec<Vec<u32>>, Vec<u32>) =
            (prev.to_vec2().unwrap(), target.to_vec1().unwrap());
        assert_eq!(prev[0][1..], target[..target.len() - 1]);
    }
}
