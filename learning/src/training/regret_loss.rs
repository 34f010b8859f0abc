//! The regret loss against the dynamic-programming optimum: training on the time-averaged
//! fidelity itself rather than on a teacher's bins.
//!
//! For control `t` of a trajectory the filter state `rho_{t+1}` is rebuilt as for the fidelity
//! loss ([`super::filter_walk`]), and the optimal table of the data's setup
//! ([`policies::optimal::ActionValues`]) gives what each bin's control `lambda_b`, held over
//! interval `t + 1`, is worth over the rest of the episode when the optimum follows:
//! `Q_t(b) = E[V_{t+2}(Phi(rho_{t+1}, lambda_b, dr))]`, the expected sum of the fidelities
//! `F(t_{t+2}) .. F(t_N)`. The regret of bin `b` is `R_{t,b} = (max_b' Q_t(b') - Q_t(b)) / N`:
//! the time-averaged fidelity a trajectory gives up by that one decision. The loss is
//! `mean_trajectories sum_t sum_b p_{t,b} R_{t,b}`, `p = softmax(logits)`, to first order the
//! time-averaged fidelity the network's control distribution loses against the optimum over
//! the episode. On the network's own trajectories (a dataset driven by the network, `qloop
//! dataset --driver`) this is policy improvement on the objective, with the solved table as the
//! critic; it needs no labels, and it does not penalise choosing among controls that are
//! worth the same, where the cross-entropy to the optimum's bin does. As for the fidelity loss
//! the gradient flows through the softmax only (the table is data).

use super::fidelity_loss::softmax_expectation;
use super::filter_walk::{qubit_model, walk};
use crate::data::dataset::Dataset;
use crate::error::{LearningError, Result};
use candle_core::{Device, Tensor};
use policies::OptimalConfig;
use policies::optimal::ActionValues;

/// The optimal table of the setup of `data` (the qubit the data were generated on, their
/// step, horizon, bounds and target), or why there is none.
pub fn action_values(data: &Dataset) -> Result<ActionValues> {
    let cfg = &data.config;
    qubit_model(data)?;
    let spec = cfg.spec(0, cfg.initial_bloch(0))?;
    ActionValues::of(&spec, &OptimalConfig::default())
        .map_err(|e| LearningError::Config(format!("the regret loss needs the optimum: {e}")))
}

/// `R_{t,b}` for the trajectories `idx` of `data` against the table `values`:
/// `[idx.len() * steps * bins]`, row-major, each at least 0 (0 for the last control).
pub fn regrets(data: &Dataset, values: &ActionValues, idx: &[usize]) -> Result<Vec<f32>> {
    let cfg = &data.config;
    let model = qubit_model(data)?;
    let bins = cfg.bins.count;
    let steps = data.steps as f64;
    let mut out = Vec::with_capacity(idx.len() * data.steps * bins);
    let mut q = vec![0.0f64; bins];
    for &i in idx {
        walk(data, model.as_ref(), i, |t, state| {
            let r = state.bloch_vector()?;
            for (b, qb) in q.iter_mut().enumerate() {
                *qb = values.value(r, t, cfg.bins.centre(b)).unwrap_or(0.0);
            }
            let best = q.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
            out.extend(q.iter().map(|&qb| ((best - qb) / steps) as f32));
            Ok(())
        })?;
    }
    Ok(out)
}

/// `mean_trajectories sum_t sum_b softmax(logits)_{t,b} R_{t,b}` for logits `[B, T, bins]` and
/// the table of [`regrets`].
pub fn expected_regret_loss(logits: &Tensor, table: &[f32], device: &Device) -> Result<Tensor> {
    let b = logits.dim(0)?;
    let expected = softmax_expectation(logits, table, "regret", device)?;
    Ok((expected.sum_all()? / b as f64)?)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::dataset::{DatasetConfig, generate};
    use policies::PolicyConfig;

    /// On the optimum's own trajectories its bins regret (almost) nothing: it picks from 65
    /// controls, the bins are 51, so its control falls within half a bin of the best bin and
    /// loses a small fraction of what the worst bin would; and a distribution on its bins
    /// scores far below the uniform one.
    #[test]
    fn the_optimums_bins_regret_almost_nothing() {
        let data = generate(
            &DatasetConfig {
                trajectories: 6,
                teacher: PolicyConfig::Optimal(OptimalConfig::default()),
                ..DatasetConfig::default()
            },
            false,
        )
        .unwrap();
        let values = action_values(&data).unwrap();
        let idx: Vec<usize> = (0..data.len()).collect();
        let table = regrets(&data, &values, &idx).unwrap();
        let n = data.config.bins.count;
        super::super::fidelity_loss::assert_the_teachers_bins_regret_little(&table, &data.bin, n);
        let last = &table[(data.steps - 1) * n..data.steps * n];
        assert!(
            last.iter().all(|&r| r == 0.0),
            "the last control holds over nothing"
        );
        let dev = Device::Cpu;
        let shape = (data.len(), data.steps, n);
        let on_teacher = super::super::fidelity_loss::teacher_logits(&data.bin, shape, &dev);
        let uniform = Tensor::zeros(shape, candle_core::DType::F32, &dev).unwrap();
        let lt = expected_regret_loss(&on_teacher, &table, &dev)
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        let lu = expected_regret_loss(&uniform, &table, &dev)
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert!(lt >= 0.0 && lt < 0.05 * lu, "teacher {lt} vs uniform {lu}");
    }

    #[test]
    fn the_cavity_has_no_table() {
        let data = generate(
            &DatasetConfig {
                trajectories: 2,
                steps: 10,
                cavity: Some(crate::data::dataset::CavityMode::default()),
                ..DatasetConfig::default()
            },
            false,
        )
        .unwrap();
        let e = action_values(&data).err().unwrap().to_string();
        assert!(e.contains("cavity"), "{e}");
    }
}
