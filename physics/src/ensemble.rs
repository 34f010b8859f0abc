//! Per-step observables of trajectories and their ensemble statistics.
//!
//! A [`Probe`] turns a state into a fixed row of named numbers (`sx`, `sy`, `sz`, `fidelity`,
//! `energy`); an [`Accumulator`] sums rows over trajectories in a fixed order, so an ensemble
//! split into the same chunks gives bit-identical means on any number of threads.
//! [`run_parallel`] runs an ensemble that way on a rayon pool.

use crate::drift_frame::MovingTarget;
use crate::error::{PhysicsError, Result};
use crate::models::Model;
use crate::noise::WienerNoise;
use crate::qubit_batch::{Entries2, LANES, LaneNoise, QubitBatch, QubitLanes};
use crate::sparse::SparseOp;
use crate::sparse_batch::{LaneColumns, SparseBatch};
use crate::state::State;
use crate::stepper::Stepper;
use nalgebra::DVector;
use num_complex::Complex64;

/// What fidelity is measured against.
#[derive(Clone, Debug, PartialEq)]
pub enum Target {
    /// A pure qubit state given by its unit Bloch vector `n`: `F = (1 + n . r) / 2` with `r` the
    /// (reduced) qubit Bloch vector.
    Bloch([f64; 3]),
    /// A pure state of the whole system: `F = <psi_T| rho |psi_T>`.
    Pure(DVector<Complex64>),
}

/// Computes the per-step observables of one model.
#[derive(Clone, Debug)]
pub struct Probe {
    names: Vec<String>,
    ops: Vec<SparseOp>,
    target: Option<Target>,
    energy: SparseOp,
    /// The target carried by the drift, where it follows it.
    moving: Option<MovingTarget>,
}

impl Probe {
    /// A probe of `model`'s observables, the fidelity to `target` (if any) and the energy
    /// `<H(lambda_E)>`, where `lambda_E` is the model's energy control or `applied` (one value
    /// per control Hamiltonian).
    pub fn new(model: &dyn Model, target: Option<Target>, applied: &[f64]) -> Result<Self> {
        match &target {
            Some(Target::Bloch(n)) => {
                if !model.has_qubit() {
                    return Err(PhysicsError::InvalidState(format!(
                        "a Bloch-vector target needs a model with one qubit; {} has none",
                        model.name()
                    )));
                }
                let len = (n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt();
                if !len.is_finite() || (len - 1.0).abs() > 1e-6 {
                    return Err(PhysicsError::InvalidState(format!(
                        "target Bloch vector {n:?} is not a unit vector"
                    )));
                }
            }
            Some(Target::Pure(v)) if v.len() != model.dim() => {
                return Err(PhysicsError::DimensionMismatch {
                    expected: model.dim(),
                    got: v.len(),
                });
            }
            Some(Target::Pure(_)) | None => {}
        }
        let mut names: Vec<String> = model.observables().iter().map(|(n, _)| n.clone()).collect();
        let ops = model.observables().iter().map(|(_, o)| o.clone()).collect();
        if target.is_some() {
            names.push("fidelity".into());
        }
        names.push("energy".into());
        let energy = match model.energy_control() {
            Some(l) => model.hamiltonian(l),
            None => model.hamiltonian_of(applied),
        };
        Ok(Self {
            names,
            ops,
            target,
            energy,
            moving: None,
        })
    }

    /// How many of the columns are the model's observables (the fidelity, if any, and the
    /// energy follow them).
    pub fn observable_count(&self) -> usize {
        self.ops.len()
    }

    /// Names of the columns [`Probe::measure`] writes.
    pub fn names(&self) -> &[String] {
        &self.names
    }

    /// The probe with its target carried by `model`'s drift ([`MovingTarget`]): the fidelity
    /// at time `t` is to `exp(-i H_drift t)` of the target ([`Probe::measure_at`]). A
    /// Bloch-vector target follows the drift of a bare qubit only.
    pub fn following_drift(mut self, model: &dyn Model) -> Result<Self> {
        if let Some(target) = &self.target {
            self.moving = Some(MovingTarget::new(model, target)?);
        }
        Ok(self)
    }

    /// Whether the target follows the drift (the fidelity depends on the time).
    pub fn follows_drift(&self) -> bool {
        self.moving.is_some()
    }

    /// Writes one row of observables of `state` into `out` (length `names().len()`), the
    /// fidelity to the target as it stands at time 0.
    pub fn measure(&self, state: &State, out: &mut [f64]) {
        self.measure_at(state, 0.0, out)
    }

    /// [`Probe::measure`] at time `t`: the fidelity to the target carried by the drift to `t`
    /// where it follows the drift ([`Probe::following_drift`]), else to the target itself.
    pub fn measure_at(&self, state: &State, t: f64, out: &mut [f64]) {
        let k = self.ops.len();
        for (o, op) in out.iter_mut().zip(&self.ops) {
            *o = state.expect(op).re;
        }
        let mut col = k;
        match (&self.target, &self.moving) {
            (Some(_), Some(m)) => {
                out[col] = state.fidelity_pure(&m.at(t));
                col += 1;
            }
            (Some(Target::Bloch(n)), None) => {
                out[col] = 0.5 * (1.0 + n[0] * out[0] + n[1] * out[1] + n[2] * out[2]);
                col += 1;
            }
            (Some(Target::Pure(v)), None) => {
                out[col] = state.fidelity_pure(v);
                col += 1;
            }
            (None, _) => {}
        }
        out[col] = state.expect(&self.energy).re;
    }
}

/// Runs one open-loop trajectory of `steps` steps under constant `lambda` and writes the probe's
/// row at every time `t_k = k dt`, `k = 0..=steps`, into `out` (row-major).
pub fn open_loop_trajectory(
    stepper: &mut Stepper,
    init: &State,
    lambda: &[f64],
    steps: usize,
    noise: &mut WienerNoise,
    probe: &Probe,
    out: &mut [f64],
) -> Result<()> {
    let k = probe.names().len();
    debug_assert_eq!(out.len(), (steps + 1) * k);
    let mut state = init.clone();
    let n = stepper.channels();
    let mut dw = vec![0.0; n];
    let mut dr = vec![0.0; n];
    probe.measure(&state, &mut out[..k]);
    for s in 1..=steps {
        noise.fill(&mut dw);
        stepper.simulate_controls(&mut state, lambda, &dw, &mut dr)?;
        probe.measure_at(
            &state,
            s as f64 * stepper.dt(),
            &mut out[s * k..(s + 1) * k],
        );
    }
    Ok(())
}

/// Running sums of rows over trajectories: mean and standard error of the mean per entry.
#[derive(Clone, Debug, PartialEq)]
pub struct Accumulator {
    len: usize,
    count: u64,
    sum: Vec<f64>,
    sum_sq: Vec<f64>,
}

impl Accumulator {
    /// An empty accumulator of rows of `len` numbers.
    pub fn new(len: usize) -> Self {
        Self {
            len,
            count: 0,
            sum: vec![0.0; len],
            sum_sq: vec![0.0; len],
        }
    }

    /// Adds one trajectory's values.
    pub fn add(&mut self, values: &[f64]) {
        assert_eq!(values.len(), self.len, "row length differs");
        for ((s, q), v) in self.sum.iter_mut().zip(&mut self.sum_sq).zip(values) {
            *s += v;
            *q += v * v;
        }
        self.count += 1;
    }

    /// Adds entry `index` of the next `n <= LANES` trajectories, one per lane in lane order
    /// (the sums [`Accumulator::add`] of their rows would form, entry by entry); count them
    /// with [`Accumulator::count_added`] once all their entries are in.
    #[inline]
    pub fn add_lanes(&mut self, index: usize, values: &[f64; LANES], n: usize) {
        let (mut s, mut q) = (self.sum[index], self.sum_sq[index]);
        for &v in values.iter().take(n) {
            s += v;
            q += v * v;
        }
        self.sum[index] = s;
        self.sum_sq[index] = q;
    }

    /// Empties it (no trajectories, every sum zero), keeping its storage.
    pub fn clear(&mut self) {
        self.count = 0;
        self.sum.fill(0.0);
        self.sum_sq.fill(0.0);
    }

    /// Counts `n` trajectories whose entries [`Accumulator::add_lanes`] added.
    pub fn count_added(&mut self, n: usize) {
        self.count += n as u64;
    }

    /// Adds another accumulator's sums (order matters for bit-identical floating sums).
    pub fn merge(&mut self, other: &Accumulator) {
        assert_eq!(other.len, self.len, "row length differs");
        for i in 0..self.len {
            self.sum[i] += other.sum[i];
            self.sum_sq[i] += other.sum_sq[i];
        }
        self.count += other.count;
    }

    /// Number of trajectories added.
    pub fn count(&self) -> u64 {
        self.count
    }

    /// Sample means.
    pub fn mean(&self) -> Vec<f64> {
        let n = self.count.max(1) as f64;
        self.sum.iter().map(|s| s / n).collect()
    }

    /// Standard errors of the means, `sqrt(var / n)` with the unbiased sample variance (0 for
    /// fewer than two trajectories).
    pub fn sem(&self) -> Vec<f64> {
        let n = self.count as f64;
        if self.count < 2 {
            return vec![0.0; self.len];
        }
        self.sum
            .iter()
            .zip(&self.sum_sq)
            .map(|(s, q)| {
                let var = ((q - s * s / n) / (n - 1.0)).max(0.0);
                (var / n).sqrt()
            })
            .collect()
    }
}

/// Trajectories per chunk of [`run_parallel`]: each chunk is summed sequentially and the
/// chunks are merged in index order, which fixes the floating-point summation order.
pub const CHUNK: usize = 32;

/// Runs `traj` trajectories on `threads` threads (0: all cores) and returns their accumulated
/// rows. `make` builds one worker's scratch (e.g. a stepper clone) per chunk; `run(worker, k,
/// row)` fills trajectory `k`'s row. `progress(n)` is called after each chunk of `n`
/// trajectories. The result does not depend on `threads`.
pub fn run_parallel<W, M, F>(
    traj: usize,
    row_len: usize,
    threads: usize,
    make: M,
    run: F,
    progress: &(dyn Fn(usize) + Sync),
) -> Result<Accumulator>
where
    M: Fn() -> W + Sync,
    F: Fn(&mut W, usize, &mut [f64]) -> Result<()> + Sync,
{
    run_parallel_blocks(
        traj,
        row_len,
        1,
        threads,
        || (make(), vec![0.0; row_len]),
        |(w, row), k, _, acc| {
            run(w, k, row)?;
            acc.add(row);
            Ok(())
        },
        progress,
    )
}

/// [`run_parallel`] for workers that run `block` trajectories at once: `run(worker, k, n, acc)`
/// adds the rows of trajectories `k..k + n` to `acc` (`n <= block`, less only in the last
/// block; `block` must divide [`CHUNK`]) in trajectory order, entry by entry, so the result
/// equals [`run_parallel`]'s whenever each row does, for any `block` and `threads`.
pub fn run_parallel_blocks<W, M, F>(
    traj: usize,
    row_len: usize,
    block: usize,
    threads: usize,
    make: M,
    run: F,
    progress: &(dyn Fn(usize) + Sync),
) -> Result<Accumulator>
where
    M: Fn() -> W + Sync,
    F: Fn(&mut W, usize, usize, &mut Accumulator) -> Result<()> + Sync,
{
    use rayon::prelude::*;
    if block == 0 || !CHUNK.is_multiple_of(block) {
        return Err(PhysicsError::Numerical(format!(
            "a block of {block} trajectories does not divide a chunk of {CHUNK}"
        )));
    }
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .map_err(|e| PhysicsError::Numerical(format!("cannot start {threads} threads: {e}")))?;
    // Chunks run in waves of a few per thread, each wave's accumulators reused by the next
    // and merged in chunk order: the sums of one pass over all chunks, in memory bounded by
    // the wave (a chunk's rows of a long ensemble are large) and with no allocation per
    // chunk.
    let chunks = traj.div_ceil(CHUNK);
    let wave = (WAVE_PER_THREAD * pool.current_num_threads()).min(chunks.max(1));
    let mut accs: Vec<Accumulator> = (0..wave).map(|_| Accumulator::new(row_len)).collect();
    let mut total = Accumulator::new(row_len);
    for start in (0..chunks).step_by(wave) {
        let here = wave.min(chunks - start);
        let done: Vec<Result<()>> = pool.install(|| {
            accs[..here]
                .par_iter_mut()
                .enumerate()
                .map(|(i, acc)| {
                    let c = start + i;
                    let mut worker = make();
                    acc.clear();
                    let range = c * CHUNK..((c + 1) * CHUNK).min(traj);
                    let n = range.len();
                    for first in range.clone().step_by(block) {
                        run(&mut worker, first, block.min(range.end - first), acc)?;
                    }
                    progress(n);
                    Ok(())
                })
                .collect()
        });
        // The first failing chunk's error, in chunk order, whatever the threads.
        done.into_iter().collect::<Result<()>>()?;
        for acc in &accs[..here] {
            total.merge(acc);
        }
    }
    Ok(total)
}

/// Chunks per thread in one wave of [`run_parallel_blocks`].
const WAVE_PER_THREAD: usize = 4;

/// The lane-wise form of a [`Probe`] on a qubit (a Bloch-vector target or none), for the
/// batched path ([`open_loop_block`]): the same columns, computed with the same arithmetic.
#[derive(Clone, Debug)]
pub struct LaneProbe {
    ops: Vec<Entries2>,
    target: Option<[f64; 3]>,
    energy: Entries2,
    columns: usize,
}

impl LaneProbe {
    /// The columns of every lane of `s` into `cols` (one array of lanes per column,
    /// [`Probe::names`] in order), stepped by `batch`: [`Probe::measure`] of each lane, bit for
    /// bit.
    pub fn observe(&self, batch: &QubitBatch, s: &QubitLanes, cols: &mut [[f64; LANES]]) {
        batch.observe(&self.ops, self.target, &self.energy, s, cols);
    }
}

impl Probe {
    /// Its lane-wise form, where it has one: 2x2 operators and no pure-state target.
    pub fn lanes(&self) -> Option<LaneProbe> {
        if self.moving.is_some() || self.energy.dim() != 2 || self.ops.iter().any(|o| o.dim() != 2)
        {
            return None;
        }
        let target = match &self.target {
            Some(Target::Bloch(n)) if self.ops.len() >= 3 => Some(*n),
            Some(_) => return None,
            None => None,
        };
        Some(LaneProbe {
            ops: self.ops.iter().map(Entries2::of).collect(),
            target,
            energy: Entries2::of(&self.energy),
            columns: self.names.len(),
        })
    }
}

/// An open-loop ensemble's set-up: the initial state, the constant control, the steps, the
/// noise seed (trajectory `k` draws from stream `k`) and the time step.
#[derive(Clone, Copy, Debug)]
pub struct OpenLoop<'a> {
    /// Every trajectory's initial state.
    pub init: &'a State,
    /// The controls held over every step (the batched paths, of one-control models, hold the
    /// first).
    pub lambda: crate::Controls,
    /// Steps per trajectory.
    pub steps: usize,
    /// Noise seed.
    pub seed: u64,
    /// Time step.
    pub dt: f64,
}

/// The batched qubit path of one model and probe: the stepper's [`QubitBatch`] and the
/// probe's [`LaneProbe`].
#[derive(Clone, Debug)]
pub struct BatchedQubit<'a> {
    /// The batched stepper ([`crate::Stepper::qubit_batch`]).
    pub batch: QubitBatch,
    /// The probe.
    pub probe: &'a Probe,
    /// Its lane-wise form ([`Probe::lanes`]).
    pub lanes: LaneProbe,
}

impl<'a> BatchedQubit<'a> {
    /// The batched path of `stepper` and `probe`, where both have one.
    pub fn of(stepper: &crate::Stepper, probe: &'a Probe) -> Option<Self> {
        Some(Self {
            batch: stepper.qubit_batch()?,
            probe,
            lanes: probe.lanes()?,
        })
    }

    /// The probe's columns of every lane of `s` into `cols` (one array of lanes per column,
    /// [`Probe::names`] in order): [`Probe::measure`] of each lane, bit for bit.
    pub fn observe(&self, s: &QubitLanes, cols: &mut [[f64; LANES]]) {
        self.lanes.observe(&self.batch, s, cols);
    }

    /// Runs `traj` trajectories of `run` in blocks of [`LANES`] on `threads` threads
    /// ([`run_parallel_blocks`]): the accumulator [`run_parallel`] over
    /// [`open_loop_trajectory`] gives, bit for bit.
    pub fn ensemble(
        &self,
        run: OpenLoop<'_>,
        traj: usize,
        threads: usize,
        progress: &(dyn Fn(usize) + Sync),
    ) -> Result<Accumulator> {
        run_parallel_blocks(
            traj,
            (run.steps + 1) * self.lanes.columns,
            LANES,
            threads,
            || (),
            |_, first, n, acc| self.block(run, first as u64, n, acc),
            progress,
        )
    }

    /// Runs `LANES` trajectories `first..first + LANES` of `run` side by side and adds the probe
    /// rows of the first `n` of them to `acc` in trajectory order: the sums
    /// [`Accumulator::add`] of [`open_loop_trajectory`]'s rows would give, bit for bit
    /// (`physics/tests/batched.rs`).
    pub fn block(
        &self,
        run: OpenLoop<'_>,
        first: u64,
        n: usize,
        acc: &mut Accumulator,
    ) -> Result<()> {
        let mut state = QubitLanes::of_state(run.init)?;
        open_loop_block(
            self.probe,
            self.lanes.columns,
            1,
            run,
            first,
            n,
            acc,
            |control, dw, dr, cols| {
                self.batch
                    .simulate_summed(&mut state, control, &dw[0], &mut dr[0]);
                self.observe(&state, cols);
            },
        )
    }
}

/// The open-loop block driver shared by the batched paths: the initial row, then per step
/// the lanes' noise (one increment per channel), `step(control, dw, dr, cols)` (advance and
/// observe every lane) and the first `n` lanes' columns added to `acc` in trajectory order.
#[allow(clippy::too_many_arguments)]
fn open_loop_block(
    probe: &Probe,
    columns: usize,
    channels: usize,
    run: OpenLoop<'_>,
    first: u64,
    n: usize,
    acc: &mut Accumulator,
    mut step: impl FnMut(&[f64; LANES], &[[f64; LANES]], &mut [[f64; LANES]], &mut [[f64; LANES]]),
) -> Result<()> {
    let OpenLoop {
        init,
        lambda,
        steps,
        seed,
        dt,
    } = run;
    let k = columns;
    if n > LANES || acc.len != (steps + 1) * k {
        return Err(PhysicsError::Numerical(format!(
            "at most {LANES} trajectories into rows of {} numbers",
            (steps + 1) * k
        )));
    }
    let mut first_row = vec![0.0; k];
    probe.measure(init, &mut first_row);
    for (j, &v) in first_row.iter().enumerate() {
        acc.add_lanes(j, &[v; LANES], n);
    }
    let mut noise = LaneNoise::new(seed, first, dt);
    let control = [lambda.first(); LANES];
    let mut dw = vec![[0.0; LANES]; channels];
    let mut dr = vec![[0.0; LANES]; channels];
    let mut cols = vec![[0.0; LANES]; k];
    for s in 1..=steps {
        noise.fill_channels(&mut dw);
        step(&control, &dw, &mut dr, &mut cols);
        for (j, c) in cols.iter().enumerate() {
            acc.add_lanes(s * k + j, c, n);
        }
    }
    acc.count_added(n);
    Ok(())
}

/// The batched path of a model without a fixed-size kernel (the cavity, the Ising chain):
/// the stepper's [`SparseBatch`] (Rouchon or SSE) and the probe's [`LaneColumns`].
#[derive(Clone, Debug)]
pub struct BatchedSparse<'a> {
    /// The batched stepper ([`crate::Stepper::sparse_batch`]).
    pub batch: SparseBatch,
    /// The probe.
    pub probe: &'a Probe,
    /// Its lane-wise columns.
    pub columns: LaneColumns,
}

impl Probe {
    /// Its columns on blocks of the sparse batched path ([`LaneColumns`], the same numbers as
    /// [`Probe::measure`]), where they have a lane-wise form (`pure`: the lanes are state
    /// vectors).
    pub fn lane_columns(&self, pure: bool) -> Option<LaneColumns> {
        if self.moving.is_some() {
            return None;
        }
        LaneColumns::new(&self.ops, self.target.as_ref(), &self.energy, pure)
    }
}

impl<'a> BatchedSparse<'a> {
    /// The batched path of `stepper` and `probe`, where both have one (a pure-state target of
    /// density matrices has none).
    pub fn of(stepper: &crate::Stepper, probe: &'a Probe) -> Option<Self> {
        let batch = stepper.sparse_batch()?;
        let pure = stepper.scheme().pure_states();
        let columns = probe.lane_columns(pure)?;
        Some(Self {
            batch,
            probe,
            columns,
        })
    }

    /// Runs `traj` trajectories of `run` in blocks of [`LANES`] on `threads` threads: the
    /// accumulator [`run_parallel`] over [`open_loop_trajectory`] gives, bit for bit.
    pub fn ensemble(
        &self,
        run: OpenLoop<'_>,
        traj: usize,
        threads: usize,
        progress: &(dyn Fn(usize) + Sync),
    ) -> Result<Accumulator> {
        run_parallel_blocks(
            traj,
            (run.steps + 1) * self.columns.len(),
            LANES,
            threads,
            || self.batch.clone(),
            |batch, first, n, acc| self.block_with(batch, run, first as u64, n, acc),
            progress,
        )
    }

    /// [`BatchedQubit::block`] for this path: trajectories `first..first + LANES` side by side,
    /// the rows of the first `n` added to `acc`.
    pub fn block(
        &self,
        run: OpenLoop<'_>,
        first: u64,
        n: usize,
        acc: &mut Accumulator,
    ) -> Result<()> {
        self.block_with(&mut self.batch.clone(), run, first, n, acc)
    }

    fn block_with(
        &self,
        batch: &mut SparseBatch,
        run: OpenLoop<'_>,
        first: u64,
        n: usize,
        acc: &mut Accumulator,
    ) -> Result<()> {
        let mut state = batch.lanes_of(run.init)?;
        let channels = batch.channels();
        open_loop_block(
            self.probe,
            self.columns.len(),
            channels,
            run,
            first,
            n,
            acc,
            |control, dw, dr, cols| {
                batch.simulate(&mut state, control, dw, dr);
                self.columns.observe(&state, cols);
            },
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn accumulator_mean_and_sem() {
        let mut a = Accumulator::new(2);
        for v in [[1.0, 10.0], [2.0, 10.0], [3.0, 10.0], [4.0, 10.0]] {
            a.add(&v);
        }
        assert_eq!(a.mean(), vec![2.5, 10.0]);
        let sem = a.sem();
        // Sample variance of 1..4 is 5/3; s.e. = sqrt(5/3 / 4).
        assert!((sem[0] - (5.0f64 / 12.0).sqrt()).abs() < 1e-15);
        assert_eq!(sem[1], 0.0);
    }

    #[test]
    fn parallel_ensemble_does_not_depend_on_thread_count() {
        use crate::models::{Qubit, QubitParams};
        use crate::stepper::Scheme;
        let q = Qubit::new(QubitParams::default()).unwrap();
        let probe = Probe::new(&q, Some(Target::Bloch([0.0, 1.0, 0.0])), &[0.0]).unwrap();
        let init = State::from_bloch([0.0, 0.0, 1.0]).unwrap();
        let steps = 50;
        let row = (steps + 1) * probe.names().len();
        let run = |threads| {
            run_parallel(
                100,
                row,
                threads,
                || Stepper::new(&q, Scheme::Rouchon, 0.03).unwrap(),
                |stepper, k, out| {
                    let mut noise = WienerNoise::new(9, k as u64, 0.03);
                    open_loop_trajectory(stepper, &init, &[1.0], steps, &mut noise, &probe, out)
                },
                &|_| {},
            )
            .unwrap()
        };
        let one = run(1);
        assert_eq!(one.count(), 100);
        assert_eq!(one, run(2));
    }

    /// Row `k` of the wave tests: a few numbers of `k` whose sums round differently in
    /// another order.
    fn row_of(k: usize, out: &mut [f64]) {
        for (j, o) in out.iter_mut().enumerate() {
            *o = 1.0 / (k as f64 + 1.0) + 1e-3 * j as f64 * (k as f64).sqrt();
        }
    }

    #[test]
    fn chunks_run_in_waves_sum_as_one_pass_in_trajectory_order() {
        // 23 chunks and a partial one: several waves on 1 and 2 threads, each equal bit for
        // bit to one sequential pass over the chunks, each chunk summed from zero.
        let traj = 23 * CHUNK + 5;
        let mut want = Accumulator::new(3);
        for c in 0..traj.div_ceil(CHUNK) {
            let mut chunk = Accumulator::new(3);
            for k in c * CHUNK..((c + 1) * CHUNK).min(traj) {
                let mut row = [0.0; 3];
                row_of(k, &mut row);
                chunk.add(&row);
            }
            want.merge(&chunk);
        }
        for threads in [1, 2] {
            let got = run_parallel(
                traj,
                3,
                threads,
                || (),
                |_, k, out| {
                    row_of(k, out);
                    Ok(())
                },
                &|_| {},
            )
            .unwrap();
            assert_eq!(got.count(), traj as u64);
            let bits = |a: &Accumulator| {
                (a.sum.iter().chain(&a.sum_sq))
                    .map(|x| x.to_bits())
                    .collect::<Vec<_>>()
            };
            assert_eq!(bits(&got), bits(&want), "{threads} threads");
        }
    }

    #[test]
    fn the_first_failing_chunk_is_reported_whatever_the_threads() {
        // Trajectories 450 (chunk 14) and 200 (chunk 6) fail: chunk 6 comes first, in its wave
        // or an earlier one, on any number of threads.
        for threads in [1, 2] {
            let err = run_parallel(
                30 * CHUNK,
                1,
                threads,
                || (),
                |_, k, out| {
                    if k == 450 || k == 200 {
                        return Err(PhysicsError::Numerical(format!("trajectory {k} failed")));
                    }
                    out[0] = k as f64;
                    Ok(())
                },
                &|_| {},
            )
            .unwrap_err();
            assert!(
                err.to_string().contains("trajectory 200"),
                "{threads} threads: {err}"
            );
        }
    }
}
