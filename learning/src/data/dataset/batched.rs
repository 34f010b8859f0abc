//! The bare qubit's dataset under the greedy or PaQS teacher on blocks of [`LANES`]
//! trajectories: the batched Rouchon step ([`physics::QubitBatch`]) and the teacher's rule lane
//! by lane ([`policies::LaneRule`]) applied to the simulated states, which are the teacher's
//! filter states bit for bit (the same kernel, record and controls); a greedy teacher whose
//! filter assumes another bias (`greedy=eps:E`) decides on that filter, a batch of its model
//! updated by the true records ([`QubitBatch::update`], a lone filter's update bit for bit).
//! Trajectory `i` keeps its own initial state and noise stream, so the data are those of the
//! one-trajectory path, bit for bit (`tests.rs`), whatever the block or thread count.

use super::config::DatasetConfig;
use super::features::rho_features;
use super::storage::Dataset;
use crate::error::{LearningError, Result};
use indicatif::ProgressBar;
use physics::ensemble::{BatchedQubit, Probe};
use physics::qubit_batch::LaneNoise;
use physics::{LANES, QubitBatch, QubitLanes, SimulatorBlock, State, Stepper};
use policies::{Greedy, GreedyLanes, LaneRule, Policy, PolicyConfig};
use rayon::prelude::*;

/// The dataset of `cfg` on the batched path, written in place block by block, or `None`
/// where the path does not serve it (another system or teacher, a driver, exploration).
pub(super) fn dataset(cfg: &DatasetConfig, bar: &ProgressBar) -> Result<Option<Dataset>> {
    if cfg.cavity.is_some() || cfg.driven() || cfg.channels() != 1 || cfg.controls() != 1 {
        return Ok(None);
    }
    let spec = cfg.spec(0, cfg.initial_bloch(0))?;
    let (rule, assumed) = match policies::build(&cfg.teacher).lane_rule(&spec)? {
        Some(rule) => (rule, None),
        None => {
            // A greedy teacher whose filter assumes another bias (`greedy=eps:E`) decides on
            // that filter, run as a batch of the assumed model on the true records; the rule
            // is the plain one.
            let PolicyConfig::Greedy(g) = &cfg.teacher else {
                return Ok(None);
            };
            let Some(eps) = g.assume_eps else {
                return Ok(None);
            };
            if spec.delay_steps > 0 || physics::Detector::of(&spec, 1).is_some() {
                return Ok(None);
            }
            let plain = policies::GreedyConfig {
                assume_eps: None,
                ..g.clone()
            };
            let assumed = policies::assumed(&spec, Some(eps), "greedy")?;
            let Some(greedy) = GreedyLanes::of(&plain, &assumed)? else {
                return Ok(None);
            };
            (LaneRule::Greedy(greedy), Some(assumed))
        }
    };
    let filter = match &assumed {
        Some(a) => {
            let model = a.model.build()?;
            match Stepper::new(model.as_ref(), a.scheme, a.dt)?.qubit_batch() {
                Some(b) => Some(b),
                None => return Ok(None),
            }
        }
        None => None,
    };
    let model = spec.model.build()?;
    let stepper = Stepper::new(model.as_ref(), spec.scheme, spec.dt)?;
    let probe = Probe::new(
        model.as_ref(),
        Some(spec.target.to_target()),
        &spec.initial_controls(),
    )?;
    let Some(batched) = BatchedQubit::of(&stepper, &probe) else {
        return Ok(None);
    };
    let fidelity = probe
        .names()
        .iter()
        .position(|n| n == "fidelity")
        .ok_or_else(|| LearningError::Config("the probe has no fidelity column".into()))?;
    let run = Run {
        cfg,
        batched: &batched,
        rule: &rule,
        filter: filter.as_ref(),
        fidelity,
    };
    in_blocks(cfg, bar, |first, block| run.block(first, block)).map(Some)
}

/// The dataset of `cfg` with its rows written block by block, in parallel, by `block(first,
/// rows)` (trajectories `first..first + rows.fid.len()`); the teacher applied its own labels.
fn in_blocks(
    cfg: &DatasetConfig,
    bar: &ProgressBar,
    block: impl Fn(usize, Block<'_>) -> Result<()> + Sync,
) -> Result<Dataset> {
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
    out.rho0
        .par_chunks_mut(LANES * 8)
        .zip(out.dr.par_chunks_mut(LANES * t))
        .zip(out.control.par_chunks_mut(LANES * t))
        .zip(out.bin.par_chunks_mut(LANES * t))
        .zip(out.final_fidelity.par_chunks_mut(LANES))
        .enumerate()
        .try_for_each(|(b, ((((rho0, dr), control), bin), fid))| {
            let done = fid.len() as u64;
            block(
                b * LANES,
                Block {
                    rho0,
                    dr,
                    control,
                    bin,
                    fid,
                },
            )?;
            bar.inc(done);
            Ok::<_, LearningError>(())
        })?;
    out.applied = out.control.clone();
    Ok(out)
}

/// The dataset of `cfg` for a model with a batched sparse path (the cavity) under a greedy
/// teacher whose filter is the truth ([`Greedy::filters_the_truth`]): the episodes stepped
/// [`LANES`] side by side ([`SimulatorBlock`]), each lane's teacher deciding on the lane's true
/// state, which is its filter's state bit for bit. `None` where it does not serve.
pub(super) fn sparse_dataset(cfg: &DatasetConfig, bar: &ProgressBar) -> Result<Option<Dataset>> {
    let PolicyConfig::Greedy(g) = &cfg.teacher else {
        return Ok(None);
    };
    if cfg.driven()
        || cfg.channels() != 1
        || cfg.controls() != 1
        || !Greedy::new(g.clone()).filters_the_truth()
    {
        return Ok(None);
    }
    let spec = cfg.spec(0, cfg.initial_bloch(0))?;
    if SimulatorBlock::new(std::slice::from_ref(&spec))?.is_none() {
        return Ok(None);
    }
    in_blocks(cfg, bar, |first, out| sparse_block(cfg, g, first, out)).map(Some)
}

/// Trajectories `first..first + out.fid.len()` of [`sparse_dataset`] into `out`.
fn sparse_block(
    cfg: &DatasetConfig,
    g: &policies::GreedyConfig,
    first: usize,
    out: Block<'_>,
) -> Result<()> {
    let (steps, keep) = (cfg.steps, out.fid.len());
    let mut specs = Vec::with_capacity(keep);
    for l in 0..keep {
        let i = (first + l) as u64;
        let r = cfg.initial_bloch(i);
        specs.push(cfg.spec(i, r)?);
        out.rho0[l * 8..(l + 1) * 8].copy_from_slice(&rho_features(&State::from_bloch(r)?)?);
    }
    let mut block = SimulatorBlock::new(&specs)?
        .ok_or_else(|| LearningError::Config("the model has no batched path".into()))?;
    let mut teachers = Vec::with_capacity(keep);
    for spec in &specs {
        let mut t = Greedy::new(g.clone());
        t.reset(spec)?;
        teachers.push(t);
    }
    let mut lambda = [0.0; LANES];
    for (l, lam) in lambda.iter_mut().enumerate() {
        *lam = specs[l.min(keep - 1)].initial_control;
    }
    for k in 0..steps {
        let dr = block
            .advance(&lambda)?
            .and_then(|d| d.first().copied())
            .ok_or_else(|| LearningError::Config(format!("the block ended at step {k}")))?;
        let mut next = lambda;
        for (l, teacher) in teachers.iter_mut().enumerate() {
            let step = k as u64;
            let state = || block.state(l);
            let c = teacher.act_on_state(step, lambda[l], &state)?;
            next[l] = policies::episode::check_control(&specs[l], teacher.name(), step, c.into())?
                .first();
            let at = l * steps + k;
            out.dr[at] = dr[l] as f32;
            out.control[at] = next[l] as f32;
            out.bin[at] = cfg.bins.index(next[l]) as u32;
        }
        // Lanes past the block's trajectories follow its last one.
        for l in keep..LANES {
            next[l] = next[keep - 1];
        }
        lambda = next;
    }
    for (l, f) in out.fid.iter_mut().enumerate() {
        *f = block.truth(l).fidelity as f32;
    }
    Ok(())
}

/// What every block shares.
struct Run<'a> {
    cfg: &'a DatasetConfig,
    batched: &'a BatchedQubit<'a>,
    /// The teacher's rule on the lanes.
    rule: &'a LaneRule,
    /// The teacher's filter where it is not the truth (an assumed bias): a batch of its model.
    filter: Option<&'a QubitBatch>,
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
        // The filter starts where the truth does (the spec's initial state, as a density);
        // `before` holds the teacher's filter states before the newest record.
        let mut filtered = state;
        let mut before = state;
        for k in 0..steps {
            noise.fill(&mut dw);
            self.batched
                .batch
                .simulate(&mut state, &lambda, &dw, &mut dr);
            let after = match self.filter {
                Some(f) => {
                    f.update(&mut filtered, &lambda, &dr);
                    &filtered
                }
                None => &state,
            };
            self.rule.act(&before, after, &lambda, &dr, &mut next)?;
            if self.rule.reads_before() {
                before = *after;
            }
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
