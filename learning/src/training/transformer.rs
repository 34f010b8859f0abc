//! Supervised training of the transformer ([`crate::transformer::PolicyNet`]): its config for
//! a dataset, the teacher-forced batches (strided or not) and the objective (cross-entropy plus
//! the optional fidelity loss).

use super::TrainNet;
use super::fidelity_loss::{expected_fidelity_loss, next_fidelities};
use crate::data::dataset::Dataset;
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
        fidelity_weight: f64,
        dev: &Device,
    ) -> Result<Tensor> {
        objective(self, data, idx, fidelity_weight, dev)
    }
}

/// The model config for `data`: `base` with the data's bins and `dr_scale = 1 / sqrt(dt s)`
/// for the stride `s` (a token's noise has unit variance); an error if the trajectories are
/// longer than the context or not a whole number of strides, or if the data are driven
/// ([`crate::data::dataset::Driver`]) and the network would read its applied controls (its
/// decoder tokens are teacher labels, which a driver did not apply).
pub fn config_for(base: &ModelConfig, data: &Dataset) -> Result<ModelConfig> {
    if base.control_input && data.config.driver.is_some() {
        return Err(LearningError::Config(
            "driven data label the teacher's controls along another policy's path, so a \
             transformer's decoder tokens (the previous labels) are not the controls applied: \
             train it record only (--record-only)"
                .into(),
        ));
    }
    let cfg = ModelConfig {
        bins: data.config.bins,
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
/// `dr [B, T]`, decoder tokens `[B, T]`, targets `[B T]` with `T = steps / stride`.
///
/// At stride 1 the target of step `k` is the teacher's bin. At stride `s > 1` token `j` carries
/// the sum of increments `j s .. (j + 1) s - 1`; its decision, made at step `k = (j + 1) s - 1`,
/// is held over the next `s` intervals, where the teacher applied its controls `k .. k + s - 1`
/// (fewer at the end of the episode). The target is the bin of their mean: the same total
/// rotation. (The teacher's control at step `k` alone would be a one-step rotation, which held
/// for `s` steps overshoots.) The decoder's tokens are the previous targets, shifted right.
pub fn batch(data: &Dataset, idx: &[usize], stride: usize, device: &Device) -> Result<[Tensor; 4]> {
    let sub = data.select(idx);
    let s = stride.max(1);
    let steps = data.steps;
    let (b, t) = (idx.len(), steps / s);
    let (dr, bins) = if s == 1 {
        (sub.dr, sub.bin)
    } else {
        let dr = sub
            .dr
            .chunks_exact(steps)
            .flat_map(|row| row.chunks_exact(s).take(t).map(|c| c.iter().sum::<f32>()))
            .collect();
        let grid = data.config.bins;
        let bins = sub
            .control
            .chunks_exact(steps)
            .flat_map(|row| {
                (0..t).map(move |j| {
                    let held = &row[(j + 1) * s - 1..((j + 2) * s - 1).min(steps)];
                    let mean = held.iter().map(|&c| c as f64).sum::<f64>() / held.len() as f64;
                    grid.index(mean) as u32
                })
            })
            .collect();
        (dr, bins)
    };
    let prev = shift_right(&bins, t, data.config.bins.count);
    Ok([
        Tensor::from_vec(sub.rho0, (b, 8), device)?,
        Tensor::from_vec(dr, (b, t), device)?,
        Tensor::from_vec(prev, (b, t), device)?,
        Tensor::from_vec(bins, b * t, device)?,
    ])
}

/// Mean cross-entropy per control of `net` on the trajectories `idx` of `data`.
pub fn loss_on(net: &PolicyNet, data: &Dataset, idx: &[usize]) -> Result<Tensor> {
    objective(net, data, idx, 0.0, &Device::Cpu)
}

/// The training objective on the trajectories `idx` of `data`: the mean cross-entropy plus
/// `fidelity_weight` times the fidelity loss ([`crate::training::fidelity_loss`]; skipped at 0).
pub fn objective(
    net: &PolicyNet,
    data: &Dataset,
    idx: &[usize],
    fidelity_weight: f64,
    dev: &Device,
) -> Result<Tensor> {
    let stride = net.config().stride;
    if fidelity_weight != 0.0 && stride != 1 {
        return Err(LearningError::Config(
            "the fidelity loss is built for stride 1".into(),
        ));
    }
    let [rho0, dr, prev, target] = batch(data, idx, stride, dev)?;
    let logits = net.forward(&rho0, &dr, &prev)?;
    let (b, t, n) = logits.dims3()?;
    let ce = candle_nn::loss::cross_entropy(&logits.reshape((b * t, n))?, &target)?;
    if fidelity_weight == 0.0 {
        return Ok(ce);
    }
    let table = next_fidelities(data, idx)?;
    let fl = expected_fidelity_loss(&logits, &table, dev)?;
    Ok((ce + fl.affine(fidelity_weight, 0.0)?)?)
}

#[cfg(test)]
mod tests {
    use crate::data::dataset::{DatasetConfig, Driver, generate_driven};
    use policies::{PolicyConfig, build};

    /// A driven dataset (its `applied` are the driver's controls, its labels the teacher's)
    /// cannot train a transformer that reads controls, only one that reads the record.
    #[test]
    fn driven_datasets_train_only_record_only_transformers() {
        let driver = PolicyConfig::Constant(policies::ConstantConfig { lambda: 1.5 });
        let cfg = DatasetConfig {
            trajectories: 24,
            steps: 30,
            shard_size: 10,
            seed: 5,
            driver: Some(Driver {
                policy: driver.to_string(),
                weights: None,
            }),
            ..DatasetConfig::default()
        };
        let make = || build(&driver);
        let data = generate_driven(&cfg, Some(&make), false).unwrap();
        let reads_controls = crate::ModelConfig::tiny();
        let e = crate::training::config_for(&reads_controls, &data).unwrap_err();
        assert!(e.to_string().contains("--record-only"), "{e}");
        let record_only = crate::ModelConfig {
            control_input: false,
            context: 64,
            ..crate::ModelConfig::tiny()
        };
        assert!(crate::training::config_for(&record_only, &data).is_ok());
    }
}
