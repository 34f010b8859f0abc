//! The fidelity loss through the simulated next state (`docs/physics.md`, "What the learned
//! policies see": the paper's second loss beside cross-entropy).
//!
//! For control `t` of a teacher trajectory the filter state `rho_{t+1}` (after `dr_0..dr_t`, with
//! the controls applied (the teacher's, or a driver's in a driven dataset), from the stored initial
//! state) is propagated one noise-free step (`dW = 0`, so `dr` is its mean; the same Rouchon map
//! the simulator uses) under each bin's control `lambda_b`, giving the next-state fidelities
//! `F_{t,b}`. The loss is `1 - mean_t sum_b p_{t,b} F_{t,b}`, `p = softmax(logits)`: one minus the
//! fidelity the network's control distribution reaches in expectation one step ahead. Its gradient
//! flows through the softmax only (the table is data), so it needs no differentiable simulator; it
//! rewards putting probability on every bin that does as well as the teacher's, where the
//! cross-entropy rewards the teacher's bin alone.

use super::filter_walk::{qubit_model, walk};
use crate::data::dataset::Dataset;
use crate::error::{LearningError, Result};
use candle_core::{D, Device, Tensor};
use physics::{Scheme, State};

/// `F_{t,b}` for the trajectories `idx` of `data`: `[idx.len() * steps * bins]`, row-major.
pub fn next_fidelities(data: &Dataset, idx: &[usize]) -> Result<Vec<f32>> {
    let cfg = &data.config;
    let model = qubit_model(data)?;
    let bins = cfg.bins.count;
    let n = cfg.target;
    let fidelity = |s: &State| -> Result<f64> {
        let r = s.bloch_vector()?;
        Ok(0.5 * (1.0 + n[0] * r[0] + n[1] * r[1] + n[2] * r[2]))
    };
    let mut out = Vec::with_capacity(idx.len() * data.steps * bins);
    let mut probe = physics::Stepper::new(model.as_ref(), Scheme::Rouchon, cfg.dt)?;
    let mut dr_mean = [0.0f64];
    for &i in idx {
        walk(data, model.as_ref(), i, |_, state| {
            for b in 0..bins {
                let mut s = state.clone();
                probe.simulate(&mut s, cfg.bins.centre(b), &[0.0], &mut dr_mean)?;
                out.push(fidelity(&s)? as f32);
            }
            Ok(())
        })?;
    }
    Ok(out)
}

/// `sum_b softmax(logits)_{t,b} table_{t,b}` for logits `[B, T, bins]` and a table of the same
/// size (row-major), as `[B, T]`: the expectation of a per-bin score under the network's
/// control distribution (`what` names the table in the error).
pub fn softmax_expectation(
    logits: &Tensor,
    table: &[f32],
    what: &str,
    device: &Device,
) -> Result<Tensor> {
    let (b, t, n) = logits.dims3()?;
    if table.len() != b * t * n {
        return Err(LearningError::Config(format!(
            "{what} table of {} entries for logits {b} x {t} x {n}",
            table.len()
        )));
    }
    let scores = Tensor::from_slice(table, (b, t, n), device)?;
    let p = candle_nn::ops::softmax(logits, D::Minus1)?;
    Ok((p * scores)?.sum(D::Minus1)?)
}

/// `1 - mean_t sum_b softmax(logits)_{t,b} F_{t,b}` for logits `[B, T, bins]` and the table of
/// [`next_fidelities`].
pub fn expected_fidelity_loss(logits: &Tensor, table: &[f32], device: &Device) -> Result<Tensor> {
    let expected = softmax_expectation(logits, table, "fidelity", device)?.mean_all()?;
    Ok(expected.affine(-1.0, 1.0)?)
}

/// Logits `[rows, steps, bins]` whose softmax sits on each sample's bin in `bins` (30 nats
/// above the others): a network that plays those bins, for the losses' tests.
#[cfg(test)]
pub(crate) fn teacher_logits(bins: &[u32], shape: (usize, usize, usize), dev: &Device) -> Tensor {
    let n = shape.2;
    let one_hot: Vec<f32> = bins
        .iter()
        .flat_map(|&b| (0..n).map(move |k| if k == b as usize { 30.0 } else { 0.0 }))
        .collect();
    Tensor::from_vec(one_hot, shape, dev).expect("one logit per bin of each sample")
}

/// For a regret table (`bins` entries per row, row-major) and the teacher's bin of each row:
/// every regret is non-negative, each row has a best bin (regret 0), and the teacher's bins
/// regret under 2% of what the worst bins would.
#[cfg(test)]
pub(crate) fn assert_the_teachers_bins_regret_little(
    table: &[f32],
    teacher_bins: &[u32],
    bins: usize,
) {
    let (mut teacher, mut worst) = (0.0f64, 0.0f64);
    for (row, &bin) in table.chunks(bins).zip(teacher_bins) {
        assert!(row.iter().all(|&r| r >= 0.0));
        assert!(row.contains(&0.0));
        teacher += row[bin as usize] as f64;
        worst += row.iter().cloned().fold(0.0f32, f32::max) as f64;
    }
    assert!(worst > 0.0);
    assert!(teacher < 0.02 * worst, "teacher {teacher}, worst {worst}");
}

#[cfg(test)]
mod tests {
    use super::super::filter_walk::state_of_features;
    use super::*;
    use crate::data::dataset::{DatasetConfig, generate, rho_features};

    #[test]
    fn features_round_trip_to_the_state() {
        let s = State::from_bloch([0.3, -0.5, 0.6]).unwrap();
        let back = state_of_features(&rho_features(&s).unwrap()).unwrap();
        let (a, b) = (s.bloch_vector().unwrap(), back.bloch_vector().unwrap());
        for k in 0..3 {
            assert!((a[k] - b[k]).abs() < 1e-6);
        }
    }

    /// The greedy teacher maximises the next-state fidelity, so its bin scores (almost) the
    /// best entry of the table at every step, and the loss of a distribution concentrated on
    /// the teacher's bins is at most that of the uniform distribution.
    #[test]
    fn the_teachers_bin_is_near_the_best_next_state() {
        let data = generate(
            &DatasetConfig {
                trajectories: 4,
                steps: 30,
                ..DatasetConfig::default()
            },
            false,
        )
        .unwrap();
        let idx = [0usize, 1, 2, 3];
        let table = next_fidelities(&data, &idx).unwrap();
        let (t_len, n) = (data.steps, data.config.bins.count);
        let mut worst_gap = 0.0f32;
        let mut spread = 0.0f32;
        for (row, &teacher) in table.chunks(n).zip(&data.bin) {
            let best = row.iter().cloned().fold(f32::MIN, f32::max);
            let lo = row.iter().cloned().fold(f32::MAX, f32::min);
            worst_gap = worst_gap.max(best - row[teacher as usize]);
            spread = spread.max(best - lo);
        }
        // The teacher optimises the exact rotation and is binned: a gap far below the spread.
        assert!(spread > 1e-3, "the table does not depend on the control");
        assert!(
            worst_gap < 0.05 * spread,
            "gap {worst_gap}, spread {spread}"
        );
        let dev = Device::Cpu;
        let teacher = teacher_logits(&data.bin, (4, t_len, n), &dev);
        let uniform = Tensor::zeros((4, t_len, n), candle_core::DType::F32, &dev).unwrap();
        let lt = expected_fidelity_loss(&teacher, &table, &dev)
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        let lu = expected_fidelity_loss(&uniform, &table, &dev)
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert!(lt < lu, "teacher {lt} vs uniform {lu}");
        assert!((0.0..1.0).contains(&lt));
    }
}
