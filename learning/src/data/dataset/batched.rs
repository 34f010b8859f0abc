//! The bare qubit's dataset under the greedy teacher on blocks of [`LANES`] trajectories: the
//! batched Rouchon step ([`physics::QubitBatch`]) and the greedy rule lane by lane
//! ([`policies::GreedyLanes`]) applied to the simulated states, which are the teacher's filter
//! states bit for bit (the same kernel, record and controls). Trajectory `i` keeps its own
//! initial state and noise stream, so the data are those of the one-trajectory path, bit for
//! bit (`tests.rs`), whatever the block or thread count.

use super::config::DatasetConfig;
use super::features::rho_features;
use super::generate::Trajectory;
use crate::error::{LearningError, Result};
use indicatif::ProgressBar;
use physics::ensemble::{BatchedQubit, Probe};
use physics::qubit_batch::LaneNoise;
use physics::{LANES, QubitLanes, State, Stepper};
use policies::{GreedyLanes, PolicyConfig};
use rayon::prelude::*;

/// The trajectories of `cfg` on the batched path, or `None` where it does not serve them
/// (another system or teacher, a driver, exploration).
pub(super) fn trajectories(
    cfg: &DatasetConfig,
    bar: &ProgressBar,
) -> Result<Option<Vec<Trajectory>>> {
    let PolicyConfig::Greedy(g) = &cfg.teacher else {
        return Ok(None);
    };
    if cfg.cavity.is_some() || cfg.driven() {
        return Ok(None);
    }
    let spec = cfg.spec(0, cfg.initial_bloch(0))?;
    let Some(greedy) = GreedyLanes::of(g, &spec)? else {
        return Ok(None);
    };
    let model = spec.model.build()?;
    let stepper = Stepper::new(model.as_ref(), spec.scheme, spec.dt)?;
    let probe = Probe::new(
        model.as_ref(),
        Some(spec.target.to_target()),
        spec.initial_control,
    )?;
    let Some(batched) = BatchedQubit::of(&stepper, &probe) else {
        return Ok(None);
    };
    let fidelity = probe
        .names()
        .iter()
        .position(|&n| n == "fidelity")
        .ok_or_else(|| LearningError::Config("the probe has no fidelity column".into()))?;
    let n = cfg.trajectories;
    let blocks: Vec<Vec<Trajectory>> = (0..n.div_ceil(LANES))
        .into_par_iter()
        .map(|b| {
            let first = b * LANES;
            let keep = LANES.min(n - first);
            let block = block(cfg, &batched, &greedy, fidelity, first, keep);
            bar.inc(keep as u64);
            block
        })
        .collect::<Result<_>>()?;
    Ok(Some(blocks.into_iter().flatten().collect()))
}

/// Trajectories `first..first + keep` (`keep <= LANES`; the block's other lanes run and are
/// dropped).
fn block(
    cfg: &DatasetConfig,
    batched: &BatchedQubit<'_>,
    greedy: &GreedyLanes,
    fidelity: usize,
    first: usize,
    keep: usize,
) -> Result<Vec<Trajectory>> {
    let steps = cfg.steps;
    let mut state = QubitLanes::default();
    let mut lambda = [0.0; LANES];
    let mut out = Vec::with_capacity(LANES);
    for (l, lambda) in lambda.iter_mut().enumerate() {
        // As the one-trajectory path: the spec's initial state, made a density matrix.
        let i = (first + l) as u64;
        let r = cfg.initial_bloch(i);
        let spec = cfg.spec(i, r)?;
        state.set(l, &spec.initial.to_state()?.into_density())?;
        *lambda = spec.initial_control;
        out.push(Trajectory {
            rho0: rho_features(&State::from_bloch(r)?)?,
            dr: Vec::with_capacity(steps),
            control: Vec::with_capacity(steps),
            bin: Vec::with_capacity(steps),
            final_fidelity: 0.0,
            applied: Vec::new(),
        });
    }
    let mut noise = LaneNoise::new(cfg.seed, first as u64, cfg.dt);
    let (mut dw, mut dr, mut next) = ([0.0; LANES], [0.0; LANES], [0.0; LANES]);
    for _ in 0..steps {
        noise.fill(&mut dw);
        batched.batch.simulate(&mut state, &lambda, &dw, &mut dr);
        greedy.act(&state, &mut next)?;
        for (l, t) in out.iter_mut().enumerate() {
            t.dr.push(dr[l] as f32);
            t.control.push(next[l] as f32);
            t.bin.push(cfg.bins.index(next[l]) as u32);
        }
        lambda = next;
    }
    let mut cols = vec![[0.0; LANES]; batched.probe.names().len()];
    batched.observe(&state, &mut cols);
    out.truncate(keep);
    for (l, t) in out.iter_mut().enumerate() {
        t.final_fidelity = cols[fidelity][l] as f32;
        t.applied = t.control.clone();
    }
    Ok(out)
}
