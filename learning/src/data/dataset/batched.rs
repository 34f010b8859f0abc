//! The bare qubit's dataset under the greedy teacher on blocks of [`LANES`] trajectories: the
//! batched Rouchon step ([`physics::QubitBatch`]) and the greedy rule lane by lane
//! ([`policies::GreedyLanes`]) applied to the simulated states, which are the teacher's filter
//! states bit for bit (the same kernel, record and controls). Trajectory `i` keeps its own
//! initial state and noise stream, so the data are those of the one-trajectory path, bit for
//! bit (`tests.rs`), whatever the block or thread count.

use super::config::DatasetConfig;
use super::features::rho_features;
use super::storage::Dataset;
use crate::error::{LearningError, Result};
use indicatif::ProgressBar;
use physics::ensemble::{BatchedQubit, Probe};
use physics::qubit_batch::LaneNoise;
use physics::{LANES, QubitLanes, State, Stepper};
use policies::{GreedyLanes, PolicyConfig};
use rayon::prelude::*;

/// The dataset of `cfg` on the batched path, written in place block by block, or `None`
/// where the path does not serve it (another system or teacher, a driver, exploration).
pub(super) fn dataset(cfg: &DatasetConfig, bar: &ProgressBar) -> Result<Option<Dataset>> {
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
    let (n, t) = (cfg.trajectories, cfg.steps);
    let mut out = Dataset {
        config: cfg.clone(),
        steps: t,
        rho0: vec![0.0; n * 8],
        dr: vec![0.0; n * t],
        control: vec![0.0; n * t],
        bin: vec![0; n * t],
        final_fidelity: vec![0.0; n],
        applied: Vec::new(),
    };
    let run = Run {
        cfg,
        batched: &batched,
        greedy: &greedy,
        fidelity,
    };
    out.rho0
        .par_chunks_mut(LANES * 8)
        .zip(out.dr.par_chunks_mut(LANES * t))
        .zip(out.control.par_chunks_mut(LANES * t))
        .zip(out.bin.par_chunks_mut(LANES * t))
        .zip(out.final_fidelity.par_chunks_mut(LANES))
        .enumerate()
        .try_for_each(|(b, ((((rho0, dr), control), bin), fid))| {
            run.block(
                b * LANES,
                Block {
                    rho0,
                    dr,
                    control,
                    bin,
                    fid,
                },
            )?;
            bar.inc(fid.len() as u64);
            Ok::<_, LearningError>(())
        })?;
    // The teacher applied its own labels.
    out.applied = out.control.clone();
    Ok(Some(out))
}

/// What every block shares.
struct Run<'a> {
    cfg: &'a DatasetConfig,
    batched: &'a BatchedQubit<'a>,
    greedy: &'a GreedyLanes,
    fidelity: usize,
}

/// One block's rows of the dataset's tensors (fewer than [`LANES`] trajectories in the last).
struct Block<'a> {
    rho0: &'a mut [f32],
    dr: &'a mut [f32],
    control: &'a mut [f32],
    bin: &'a mut [u32],
    fid: &'a mut [f32],
}

impl Run<'_> {
    /// Trajectories `first..first + out.fid.len()` into `out` (the block's other lanes run and
    /// are dropped).
    fn block(&self, first: usize, out: Block<'_>) -> Result<()> {
        let cfg = self.cfg;
        let (steps, keep) = (cfg.steps, out.fid.len());
        let mut state = QubitLanes::default();
        let mut lambda = [0.0; LANES];
        for (l, lambda) in lambda.iter_mut().enumerate() {
            // As the one-trajectory path: the spec's initial state, made a density matrix.
            let i = (first + l) as u64;
            let r = cfg.initial_bloch(i);
            let spec = cfg.spec(i, r)?;
            state.set(l, &spec.initial.to_state()?.into_density())?;
            *lambda = spec.initial_control;
            if l < keep {
                out.rho0[l * 8..(l + 1) * 8]
                    .copy_from_slice(&rho_features(&State::from_bloch(r)?)?);
            }
        }
        let mut noise = LaneNoise::new(cfg.seed, first as u64, cfg.dt);
        let (mut dw, mut dr, mut next) = ([0.0; LANES], [0.0; LANES], [0.0; LANES]);
        for k in 0..steps {
            noise.fill(&mut dw);
            self.batched
                .batch
                .simulate(&mut state, &lambda, &dw, &mut dr);
            self.greedy.act(&state, &mut next)?;
            for l in 0..keep {
                let at = l * steps + k;
                out.dr[at] = dr[l] as f32;
                out.control[at] = next[l] as f32;
                out.bin[at] = cfg.bins.index(next[l]) as u32;
            }
            lambda = next;
        }
        let mut cols = vec![[0.0; LANES]; self.batched.probe.names().len()];
        self.batched.observe(&state, &mut cols);
        for (l, f) in out.fid.iter_mut().enumerate() {
            *f = cols[self.fidelity][l] as f32;
        }
        Ok(())
    }
}
