//! The rotation loss: the greedy rule's own objective, scored for every bin in the teacher's
//! filter state, at any stride and on the qubit coupled to a cavity mode.
//!
//! For decision `j` of a trajectory (made at step `k = (j + 1) s - 1` for a network of stride
//! `s`, after the record of interval `k`, and held over the next `n = min(s, steps - k)`
//! intervals) the filter state the decision is made in is rebuilt along the stored record and
//! applied controls ([`super::filter_walk`]), and its reduced qubit's Bloch vector `r` read.
//! Holding bin `b`'s control `lambda_b` rotates `r` about `x` (the control Hamiltonian
//! `sx / 2` of both built-in models) by `Phi_b = n lambda_b dt`, after which the reduced
//! fidelity to the target `m` is
//!
//! ```text
//! F_b = (1 + m_x r_x + A cos Phi_b + B sin Phi_b) / 2,   A = m_y r_y + m_z r_z,   B = m_z r_y - m_y r_z
//! ```
//!
//! (docs/physics.md, "Greedy": the instantaneous-rotation form, with the drift and the
//! dissipation over the held intervals left out). The regret of bin `b` is
//! `R_{j,b} = max_b' F_b' - F_b`, and the loss is `mean_{trajectories, decisions} sum_b p_{j,b}
//! R_{j,b}`, `p = softmax(logits)`: the reduced fidelity the network's control distribution
//! gives up, right after its held rotation, against the best bin.
//!
//! Beside the cross-entropy this weights each decision by what it is worth: where the filter's
//! state sits near the rotation axis's plane of indifference (`B` near 0, which on the cavity is
//! most of the late episode, where the teacher's bang-bang control changes sign every few
//! steps) every bin scores nearly the same and the loss asks little; where a wrong sign costs
//! fidelity it asks a lot. The cross-entropy asks the same of both. The gradient flows through
//! the softmax only (the table is data).

use super::fidelity_loss::softmax_expectation;
use super::filter_walk::{data_model, reduced_bloch, walk};
use crate::data::dataset::Dataset;
use crate::error::{LearningError, Result};
use candle_core::{Device, Tensor};

/// `R_{j,b}` for the trajectories `idx` of `data` and a network of stride `stride`:
/// `[idx.len() * (steps / stride) * bins]`, row-major, each at least 0 and 0 at the best bin.
pub fn rotation_regrets(data: &Dataset, idx: &[usize], stride: usize) -> Result<Vec<f32>> {
    let cfg = &data.config;
    let model = data_model(data)?;
    let s = stride.max(1);
    let steps = data.steps;
    if !steps.is_multiple_of(s) {
        return Err(LearningError::Config(format!(
            "trajectories of {steps} steps are not a whole number of strides of {s}"
        )));
    }
    let bins = cfg.bins.count;
    let m = cfg.target;
    let mut out = Vec::with_capacity(idx.len() * (steps / s) * bins);
    let mut f = vec![0.0f64; bins];
    for &i in idx {
        walk(data, model.as_ref(), i, |k, state| {
            if (k + 1) % s != 0 {
                return Ok(());
            }
            let r = reduced_bloch(state)?;
            let a = m[1] * r[1] + m[2] * r[2];
            let b = m[2] * r[1] - m[1] * r[2];
            let held = s.min(steps - k) as f64;
            for (j, fj) in f.iter_mut().enumerate() {
                let phi = held * cfg.bins.centre(j) * cfg.dt;
                *fj = 0.5 * (a * phi.cos() + b * phi.sin());
            }
            let best = f.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
            out.extend(f.iter().map(|&fj| (best - fj) as f32));
            Ok(())
        })?;
    }
    Ok(out)
}

/// `mean_{trajectories, decisions} sum_b softmax(logits)_{j,b} R_{j,b}` for logits
/// `[B, T, bins]` and the table of [`rotation_regrets`].
pub fn expected_rotation_loss(logits: &Tensor, table: &[f32], device: &Device) -> Result<Tensor> {
    Ok(softmax_expectation(logits, table, "rotation", device)?.mean_all()?)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::dataset::{CavityMode, DatasetConfig, generate};
    use crate::training::fidelity_loss::teacher_logits;
    use physics::{Filter, Scheme, State};

    fn cavity_data(steps: usize) -> Dataset {
        generate(
            &DatasetConfig {
                trajectories: 3,
                steps,
                seed: 4,
                cavity: Some(CavityMode::default()),
                ..DatasetConfig::default()
            },
            false,
        )
        .unwrap()
    }

    /// At stride 1 the table is the greedy teacher's own objective: its control (the rule's
    /// exact maximiser) is within one bin of the best bin, so its bin regrets a small fraction
    /// of what the worst bin would, and the loss of a network on the teacher's bins is far
    /// below the uniform distribution's.
    #[test]
    fn the_greedy_teachers_bins_regret_little_on_the_cavity() {
        let data = cavity_data(60);
        let idx: Vec<usize> = (0..data.len()).collect();
        let table = rotation_regrets(&data, &idx, 1).unwrap();
        let n = data.config.bins.count;
        assert_eq!(table.len(), data.len() * data.steps * n);
        super::super::fidelity_loss::assert_the_teachers_bins_regret_little(&table, &data.bin, n);
        let dev = Device::Cpu;
        let shape = (data.len(), data.steps, n);
        let on_teacher = teacher_logits(&data.bin, shape, &dev);
        let uniform = Tensor::zeros(shape, candle_core::DType::F32, &dev).unwrap();
        let loss = |l: &Tensor| {
            expected_rotation_loss(l, &table, &dev)
                .unwrap()
                .to_scalar::<f32>()
                .unwrap()
        };
        let (lt, lu) = (loss(&on_teacher), loss(&uniform));
        assert!(lt >= 0.0 && lt < 0.02 * lu, "teacher {lt} vs uniform {lu}");
    }

    /// A stride-`s` row is the closed form at the decision step's filter state, rebuilt here
    /// with an independent filter and the exact reduced fidelity of the rotated state.
    #[test]
    fn a_strided_row_is_the_rotated_states_fidelity() {
        let data = cavity_data(40);
        let (s, i, j) = (10usize, 2usize, 1usize);
        let table = rotation_regrets(&data, &[i], s).unwrap();
        let n = data.config.bins.count;
        let row = &table[j * n..(j + 1) * n];
        let model = data.config.model().build().unwrap();
        let qubit =
            super::super::filter_walk::state_of_features(&data.rho0[8 * i..8 * i + 8]).unwrap();
        let mut filter = Filter::new(
            model.as_ref(),
            Scheme::Rouchon,
            data.config.dt,
            qubit.tensor(&State::basis(6, 0).unwrap()),
        )
        .unwrap();
        let k = (j + 1) * s - 1;
        for t in 0..=k {
            let applied = if t == 0 {
                0.0
            } else {
                data.applied[i * 40 + t - 1] as f64
            };
            filter
                .update(&[applied], &[data.dr[i * 40 + t] as f64])
                .unwrap();
        }
        let r = reduced_bloch(filter.state()).unwrap();
        // Rotating by phi about x: (x, y, z) -> (x, y cos phi - z sin phi, y sin phi + z cos phi).
        let fid = |b: usize| {
            let phi = s as f64 * data.config.bins.centre(b) * data.config.dt;
            let y = r[1] * phi.cos() - r[2] * phi.sin();
            0.5 * (1.0 + y)
        };
        let best = (0..n).map(fid).fold(f64::NEG_INFINITY, f64::max);
        for (b, &got) in row.iter().enumerate() {
            assert!(
                (got as f64 - (best - fid(b))).abs() < 1e-6,
                "bin {b}: {got} vs {}",
                best - fid(b)
            );
        }
    }

    #[test]
    fn ragged_strides_are_refused() {
        let data = cavity_data(40);
        let e = rotation_regrets(&data, &[0], 3).unwrap_err().to_string();
        assert!(e.contains("strides of 3"), "{e}");
    }
}
