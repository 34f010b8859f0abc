//! The in-process feedback loop of a simulator and a policy, with the protocol's timing, and
//! ensembles of such episodes.
//!
//! Timing: interval 0 is integrated under `spec.initial_control`; measurement `k` carries the
//! record `dr_k` of interval `k`; the policy answers control `k` from `dr_0..dr_k`, which the
//! simulator holds over interval `k + 1`. The policy never sees the record of the interval its
//! control acts on. The control answered to the last measurement is recorded but acts on no
//! interval.

use crate::{LaneRule, Observation, Policy, PolicyError, Result, check_controls};
use physics::ensemble::run_parallel_blocks;
use physics::{Controls, DelayLine, EpisodeSpec, LANES, PhysicsError, Simulator, SimulatorBlock};
use serde::{Deserialize, Serialize};
use std::sync::Mutex;

/// One episode's record, controls and outcomes.
#[derive(Clone, Debug, PartialEq)]
pub struct EpisodeRun {
    /// `dr[k]`: the record increments of interval `k` (one per channel), `k = 0..steps`.
    pub dr: Vec<Vec<f64>>,
    /// `controls[k]`: control `k`, the policy's answer to measurement `k`, held over interval
    /// `k + 1` (the last acts on no interval); for a model with several control Hamiltonians,
    /// [`EpisodeSpec::controls`] values per answer, row-major.
    pub controls: Vec<f64>,
    /// Fidelity of the true state at `t_k = k dt`, `k = 0..=steps` (`[0]` is the initial state).
    pub fidelity: Vec<f64>,
    /// Energy of the true state at `t_k`, `k = 0..=steps` (see `physics::Truth::energy`).
    pub energy: Vec<f64>,
}

impl EpisodeRun {
    /// The fidelity at the end of the episode.
    pub fn final_fidelity(&self) -> f64 {
        self.fidelity.last().copied().unwrap_or(f64::NAN)
    }

    /// The energy at the end of the episode.
    pub fn final_energy(&self) -> f64 {
        self.energy.last().copied().unwrap_or(f64::NAN)
    }

    /// The control held over interval `k`: the initial control for `k = 0`, else control
    /// `k - 1` (under a loop delay `K`, the initial control up to `k = K`, else control
    /// `k - 1 - K`).
    pub fn applied(&self, spec: &EpisodeSpec, k: usize) -> Option<f64> {
        spec.applied(&self.controls, k)
    }

    /// Every control held over interval `k` ([`EpisodeRun::applied`] of each).
    pub fn applied_controls(&self, spec: &EpisodeSpec, k: usize) -> Option<Controls> {
        spec.applied_controls(&self.controls, k)
    }
}

/// Accepts `lambda` as control `step` of `spec` by the simulator's own rule
/// ([`EpisodeSpec::check_controls`]); else [`PolicyError::BadControl`] with the simulator's
/// reason. A control is never clipped silently.
pub fn check_control(
    spec: &EpisodeSpec,
    policy: &str,
    step: u64,
    lambda: Controls,
) -> Result<Controls> {
    spec.check_controls(&lambda)
        .map_err(|why| PolicyError::BadControl {
            policy: policy.to_string(),
            reason: why.name(),
            step,
            lambda: lambda.to_string(),
            bounds: bounds_text(spec),
        })
}

/// What an episode accepts as a control, in words: "one finite value in [a, b]", or the count
/// and every control's bounds.
pub fn bounds_text(spec: &EpisodeSpec) -> String {
    let ranges: Vec<String> = spec
        .axes()
        .map(|a| format!("[{}, {}]", a.min, a.max))
        .collect();
    match ranges.as_slice() {
        [one] => format!("a control is one finite value in {one}"),
        all => format!(
            "a control is {} finite values, in {}",
            all.len(),
            all.join(", ")
        ),
    }
}

/// Runs one episode of `spec` under `policy` (which is reset first) and returns its record,
/// controls, and the true state's fidelity and energy at every step.
pub fn run_episode(spec: &EpisodeSpec, policy: &mut dyn Policy) -> Result<EpisodeRun> {
    let mut sim = Simulator::new(spec.clone())?;
    check_controls(policy, spec)?;
    policy.reset(spec)?;
    let steps = spec.steps;
    let mut run = EpisodeRun {
        dr: Vec::with_capacity(steps),
        controls: Vec::with_capacity(steps),
        fidelity: Vec::with_capacity(steps + 1),
        energy: Vec::with_capacity(steps + 1),
    };
    let t0 = sim.truth();
    run.fidelity.push(t0.fidelity);
    run.energy.push(t0.energy);
    let mut lambda = spec.initial_controls();
    let mut line = DelayLine::new(spec);
    for k in 0..steps {
        let dr = sim
            .advance_controls(&lambda)?
            .ok_or_else(|| {
                PhysicsError::Numerical(format!("simulator ended after {k} of {steps} steps"))
            })?
            .to_vec();
        let truth = sim.truth();
        run.fidelity.push(truth.fidelity);
        run.energy.push(truth.energy);
        let step = k as u64;
        let next = policy.act_controls(&Observation {
            step,
            dr: &dr,
            applied: lambda,
        })?;
        let answer = check_control(spec, policy.name(), step, next)?;
        run.controls.extend_from_slice(&answer);
        lambda = line.push_controls(answer);
        run.dr.push(dr);
    }
    Ok(run)
}

/// Runs the episodes of `specs` (1..=[`LANES`] of them, equal but for their noise and initial
/// state), episode `l` under `policies[l]` (each reset first), side by side on the batched
/// path ([`SimulatorBlock`]): each run is [`run_episode`]'s, bit for bit (the same true
/// states, records and truths, and each policy sees what it would alone). `None` where the
/// model has no batched path or the specs differ in more.
pub fn run_episode_block(
    specs: &[EpisodeSpec],
    policies: &mut [Box<dyn Policy>],
) -> Result<Option<Vec<EpisodeRun>>> {
    if specs.is_empty() || specs.len() > LANES || policies.len() < specs.len() {
        return Ok(None);
    }
    let Ok(Some(mut block)) = SimulatorBlock::new(specs) else {
        return Ok(None);
    };
    let n = specs.len();
    let steps = specs[0].steps;
    let mut runs: Vec<EpisodeRun> = (0..n)
        .map(|_| EpisodeRun {
            dr: Vec::with_capacity(steps),
            controls: Vec::with_capacity(steps),
            fidelity: Vec::with_capacity(steps + 1),
            energy: Vec::with_capacity(steps + 1),
        })
        .collect();
    let (f0, e0) = block.fidelity_energy();
    for (l, (policy, run)) in policies.iter_mut().zip(&mut runs).enumerate() {
        policy.reset(&specs[l])?;
        run.fidelity.push(f0[l]);
        run.energy.push(e0[l]);
    }
    let mut lambda = [0.0; LANES];
    for (l, lam) in lambda.iter_mut().enumerate() {
        *lam = specs[l.min(n - 1)].initial_control;
    }
    let mut lines: Vec<DelayLine> = specs.iter().map(DelayLine::new).collect();
    let mut dr: Vec<[f64; LANES]> = Vec::new();
    for k in 0..steps {
        // Copied out: the truth is read from the block below.
        dr.clear();
        dr.extend_from_slice(block.advance(&lambda)?.ok_or_else(|| {
            PhysicsError::Numerical(format!("simulator ended after {k} of {steps} steps"))
        })?);
        let step = k as u64;
        let mut next = lambda;
        let (fidelity, energy) = block.fidelity_energy();
        for (l, (policy, run)) in policies.iter_mut().zip(&mut runs).enumerate() {
            run.fidelity.push(fidelity[l]);
            run.energy.push(energy[l]);
            let own: Vec<f64> = dr.iter().map(|d| d[l]).collect();
            let c = policy.act_controls(&Observation {
                step,
                dr: &own,
                applied: Controls::one(lambda[l]),
            })?;
            let answer = check_control(&specs[l], policy.name(), step, c)?;
            run.controls.push(answer.first());
            next[l] = lines[l].push(answer.first());
            run.dr.push(own);
        }
        // Lanes past the episodes follow the last one.
        for l in n..LANES {
            next[l] = next[n - 1];
        }
        lambda = next;
    }
    Ok(Some(runs))
}

/// The fidelity, energy and controls of a block's episodes run under a lane rule, by step:
/// `fidelity[k][l]` and `energy[k][l]` at `t_k`, `k = 0..=steps`, and `controls[k][l]`, control
/// `k` (as [`EpisodeRun`] holds them for one episode).
struct LaneRuns {
    fidelity: Vec<[f64; LANES]>,
    energy: Vec<[f64; LANES]>,
    controls: Vec<[f64; LANES]>,
}

/// Runs the qubit episodes of `specs` (1..=[`LANES`] of them, equal but for their noise and
/// initial state) side by side on the batched path under `rule`, the lane form of the policy
/// `name` ([`Policy::lane_rule`]) applied to the lanes' true states: each lane's numbers are
/// those [`run_episode`] gives its episode under the policy, bit for bit. `None` where the
/// specs have no qubit block.
fn run_rule_block(specs: &[EpisodeSpec], rule: &LaneRule, name: &str) -> Result<Option<LaneRuns>> {
    let Ok(Some(mut block)) = SimulatorBlock::new(specs) else {
        return Ok(None);
    };
    let Some(&initial) = block.qubit_lanes() else {
        return Ok(None);
    };
    let (n, steps) = (specs.len(), specs[0].steps);
    let mut runs = LaneRuns {
        fidelity: Vec::with_capacity(steps + 1),
        energy: Vec::with_capacity(steps + 1),
        controls: Vec::with_capacity(steps),
    };
    let (f0, e0) = block.fidelity_energy();
    runs.fidelity.push(f0);
    runs.energy.push(e0);
    let mut lambda = [0.0; LANES];
    for (l, lam) in lambda.iter_mut().enumerate() {
        *lam = specs[l.min(n - 1)].initial_control;
    }
    let mut lines: Vec<DelayLine> = specs.iter().map(DelayLine::new).collect();
    let (mut before, mut next) = (initial, [0.0; LANES]);
    for k in 0..steps {
        let dr = match block.advance(&lambda)? {
            Some([dr]) => *dr,
            _ => {
                return Err(PhysicsError::Numerical(format!(
                    "the block ended after {k} of {steps} steps or has several channels"
                ))
                .into());
            }
        };
        let (fidelity, energy) = block.fidelity_energy();
        runs.fidelity.push(fidelity);
        runs.energy.push(energy);
        let after = block
            .qubit_lanes()
            .ok_or_else(|| PhysicsError::Numerical("the block left the qubit kernel".into()))?;
        rule.act(&before, after, &lambda, &dr, &mut next)?;
        if rule.reads_before() {
            before = *after;
        }
        let mut controls = [0.0; LANES];
        for l in 0..n {
            let answer = check_control(&specs[l], name, k as u64, Controls::one(next[l]))?;
            controls[l] = answer.first();
            next[l] = lines[l].push(answer.first());
        }
        // Lanes past the episodes follow the last one.
        for l in n..LANES {
            next[l] = next[n - 1];
        }
        runs.controls.push(controls);
        lambda = next;
    }
    Ok(Some(runs))
}

/// A per-step mean with its standard error.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Curve {
    /// Means per step.
    pub mean: Vec<f64>,
    /// Standard errors of the means (unbiased sample variance; 0 for one episode).
    pub sem: Vec<f64>,
}

/// A mean with its standard error.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Estimate {
    /// The mean.
    pub mean: f64,
    /// Its standard error.
    pub sem: f64,
}

impl Curve {
    /// The last entry.
    pub fn last(&self) -> Estimate {
        Estimate {
            mean: self.mean.last().copied().unwrap_or(f64::NAN),
            sem: self.sem.last().copied().unwrap_or(f64::NAN),
        }
    }
}

/// Ensemble statistics of [`run_ensemble`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EnsembleSummary {
    /// Number of episodes.
    pub episodes: u64,
    /// Times `t_k = k dt`, `k = 0..=steps`.
    pub t: Vec<f64>,
    /// Fidelity at `t_0..t_steps`.
    pub fidelity: Curve,
    /// Energy at `t_0..t_steps`.
    pub energy: Curve,
    /// Control `k`, `k = 0..steps` (the first, of a model with several).
    pub controls: Curve,
    /// Each episode's returns, by episode index (for paired comparisons over common noise;
    /// not serialised).
    #[serde(skip)]
    pub returns: Vec<Returns>,
}

/// One episode's two fidelity objectives.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Returns {
    /// The time-averaged fidelity, the mean of `F(t_k)` over `k = 1..N` (the fidelity after
    /// each interval; `F(t_0)` is the initial state's, which no control changes).
    pub average: f64,
    /// The final fidelity `F(t_N)`.
    pub last: f64,
}

impl Returns {
    /// The returns of a fidelity curve `F(t_0) .. F(t_N)`.
    pub fn of(fidelity: &[f64]) -> Self {
        let n = fidelity.len().saturating_sub(1);
        Self {
            average: if n == 0 {
                f64::NAN
            } else {
                fidelity[1..].iter().sum::<f64>() / n as f64
            },
            last: fidelity.last().copied().unwrap_or(f64::NAN),
        }
    }
}

impl Estimate {
    /// Mean and standard error of `values`.
    pub fn of(values: impl IntoIterator<Item = f64>) -> Self {
        let (mean, sem) = physics::stats::mean_sem(values);
        Self { mean, sem }
    }
}

impl EnsembleSummary {
    /// Mean and standard error of the final fidelity.
    pub fn final_fidelity(&self) -> Estimate {
        self.fidelity.last()
    }

    /// Mean and standard error of the final energy.
    pub fn final_energy(&self) -> Estimate {
        self.energy.last()
    }

    /// Mean and standard error of the time-averaged fidelity ([`Returns::average`]).
    pub fn average_fidelity(&self) -> Estimate {
        Estimate::of(self.returns.iter().map(|r| r.average))
    }

    /// Mean and standard error, episode by episode over common noise, of `f(self) - f(other)`
    /// for a return `f` (`None`: the ensembles differ in size).
    pub fn paired(&self, other: &Self, f: impl Fn(&Returns) -> f64) -> Option<Estimate> {
        (self.returns.len() == other.returns.len()).then(|| {
            Estimate::of(
                self.returns
                    .iter()
                    .zip(&other.returns)
                    .map(|(a, b)| f(a) - f(b)),
            )
        })
    }
}

/// Runs `episodes` episodes, episode `k` with spec `spec_for_episode(k)` under a policy from
/// `make_policy` (one per chunk of [`physics::ensemble::CHUNK`] episodes, reset before each
/// episode), on `threads` threads (0: all cores). Every episode must have the same number of
/// steps and time step. The result does not depend on `threads`; on failure the error of the
/// lowest-numbered failing episode is returned.
pub fn run_ensemble(
    spec_for_episode: impl Fn(u64) -> EpisodeSpec + Sync,
    episodes: u64,
    make_policy: impl Fn() -> Box<dyn Policy> + Sync,
    threads: usize,
) -> Result<EnsembleSummary> {
    let first = spec_for_episode(0);
    first.validate()?;
    // Reset one policy before the pool starts: a policy that prepares a table per setup
    // (optimal) prepares it once, here, instead of on every thread at once.
    let mut probe = make_policy();
    probe.reset(&first)?;
    let (steps, dt) = (first.steps, first.dt);
    let traj = usize::try_from(episodes).map_err(|_| PhysicsError::InvalidParameter {
        name: "episodes",
        value: episodes as f64,
        reason: "too many episodes for this platform",
    })?;
    let row_len = 3 * steps + 2;
    let returns = Mutex::new(vec![Returns::default(); traj]);
    let failures: Mutex<Vec<(usize, PolicyError)>> = Mutex::new(Vec::new());
    let fail = |k: usize, e: PolicyError| {
        let msg = e.to_string();
        if let Ok(mut f) = failures.lock() {
            f.push((k, e));
        }
        PhysicsError::Numerical(format!("episode {k}: {msg}"))
    };
    // Sixteen episodes side by side where the model has the sparse batched path (the cavity,
    // the chain), or the qubit's under a policy with a lane rule (greedy, PaQS: the rule on
    // the lanes' true states; zero, constant) or one that acts cheaply (random, one per lane),
    // each run bit-identical to its episode alone; else one by one (the qubit's step is too
    // cheap beside a policy's own filter or network for a block to pay: measured slower).
    let first_block = SimulatorBlock::new(std::slice::from_ref(&first))
        .ok()
        .flatten();
    let qubit = first_block
        .as_ref()
        .is_some_and(|b| b.qubit_lanes().is_some());
    let rule = if qubit {
        probe.lane_rule(&first)?
    } else {
        None
    };
    let name = probe.name().to_string();
    // A cheap policy (random) runs one per lane on the qubit's block.
    let batched = first_block.is_some_and(|b| b.is_sparse())
        || rule.is_some()
        || (qubit && probe.acts_cheaply());
    let block = if batched { LANES } else { 1 };
    let width = first.controls();
    // Episode `k`'s returns, from its row's fidelity curve.
    let keep_returns = |k: usize, row: &[f64]| {
        if let Ok(mut r) = returns.lock() {
            r[k] = Returns::of(&row[..=steps]);
        }
    };
    let record = |k: usize, run: &EpisodeRun, row: &mut [f64]| {
        row[..=steps].copy_from_slice(&run.fidelity);
        row[steps + 1..2 * steps + 2].copy_from_slice(&run.energy);
        // The first control of each answer (one per control Hamiltonian).
        for (to, c) in row[2 * steps + 2..]
            .iter_mut()
            .zip(run.controls.iter().step_by(width))
        {
            *to = *c;
        }
        keep_returns(k, row);
    };
    // Lane `l` of a rule block, as `record` writes an episode's run.
    let record_lane = |k: usize, runs: &LaneRuns, l: usize, row: &mut [f64]| {
        for (to, f) in row[..=steps].iter_mut().zip(&runs.fidelity) {
            *to = f[l];
        }
        for (to, e) in row[steps + 1..2 * steps + 2].iter_mut().zip(&runs.energy) {
            *to = e[l];
        }
        for (to, c) in row[2 * steps + 2..].iter_mut().zip(&runs.controls) {
            *to = c[l];
        }
        keep_returns(k, row);
    };
    let acc = run_parallel_blocks(
        traj,
        row_len,
        block,
        threads,
        || {
            (
                (0..block).map(|_| make_policy()).collect::<Vec<_>>(),
                vec![0.0; row_len],
            )
        },
        |(policies, row), first_k, n, acc| {
            let specs: Vec<EpisodeSpec> = (first_k..first_k + n)
                .map(|k| spec_for_episode(k as u64))
                .collect();
            for (j, spec) in specs.iter().enumerate() {
                if spec.steps != steps || spec.dt != dt {
                    return Err(fail(
                        first_k + j,
                        PhysicsError::InvalidParameter {
                            name: "steps",
                            value: spec.steps as f64,
                            reason: "every episode of an ensemble needs the same steps and dt",
                        }
                        .into(),
                    ));
                }
            }
            // A failure side by side is run again one by one, which names the
            // lowest-numbered failing episode as the sequential loop does.
            if n > 1
                && let Some(rule) = &rule
                && let Ok(Some(runs)) = run_rule_block(&specs, rule, &name)
            {
                for j in 0..n {
                    record_lane(first_k + j, &runs, j, row);
                    acc.add(row);
                }
                return Ok(());
            }
            let together = if n > 1 && rule.is_none() {
                run_episode_block(&specs, policies).ok().flatten()
            } else {
                None
            };
            match together {
                Some(runs) => {
                    for (j, run) in runs.iter().enumerate() {
                        record(first_k + j, run, row);
                        acc.add(row);
                    }
                }
                None => {
                    for (j, spec) in specs.iter().enumerate() {
                        let k = first_k + j;
                        let run =
                            run_episode(spec, policies[j].as_mut()).map_err(|e| fail(k, e))?;
                        record(k, &run, row);
                        acc.add(row);
                    }
                }
            }
            Ok(())
        },
        &|_| {},
    );
    let acc = match acc {
        Ok(acc) => acc,
        Err(e) => {
            let mut list = failures.into_inner().unwrap_or_else(|p| p.into_inner());
            list.sort_by_key(|(k, _)| *k);
            return Err(match list.into_iter().next() {
                Some((_, policy_error)) => policy_error,
                None => e.into(),
            });
        }
    };
    let (mean, sem) = (acc.mean(), acc.sem());
    let curve = |r: std::ops::Range<usize>| Curve {
        mean: mean[r.clone()].to_vec(),
        sem: sem[r].to_vec(),
    };
    Ok(EnsembleSummary {
        episodes,
        t: (0..=steps).map(|k| k as f64 * dt).collect(),
        fidelity: curve(0..steps + 1),
        energy: curve(steps + 1..2 * steps + 2),
        controls: curve(2 * steps + 2..row_len),
        returns: returns.into_inner().unwrap_or_else(|p| p.into_inner()),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{Constant, ConstantConfig, Zero};
    use physics::models::{ModelSpec, QubitParams};
    use physics::{Scheme, State, StateData, TargetSpec};

    fn spec(steps: usize) -> EpisodeSpec {
        EpisodeSpec {
            model: ModelSpec::Qubit(QubitParams::default()),
            scheme: Scheme::Rouchon,
            dt: 0.03,
            steps,
            seed: 3,
            episode: 0,
            initial: StateData::from_state(&State::from_bloch([0.0, 0.0, -1.0]).unwrap()),
            target: TargetSpec::Bloch([0.0, 1.0, 0.0]),
            lambda_min: -4.0,
            lambda_max: 4.0,
            initial_control: 0.7,
            delay_steps: 0,
            detector_bandwidth: 0.0,
            more_controls: Vec::new(),
            target_follows_drift: false,
        }
    }

    /// A policy that records what it sees and answers a fixed sequence.
    struct Script {
        answers: Vec<f64>,
        seen: Vec<(u64, f64, f64)>,
    }

    impl Policy for Script {
        fn name(&self) -> &str {
            "script"
        }
        fn reset(&mut self, _spec: &EpisodeSpec) -> Result<()> {
            self.seen.clear();
            Ok(())
        }
        fn act(&mut self, obs: &Observation<'_>) -> Result<f64> {
            self.seen.push((obs.step, obs.dr[0], obs.applied.first()));
            Ok(self.answers[obs.step as usize])
        }
    }

    /// The loop follows the timing of docs/physics.md: interval 0 under the initial control, interval k+1
    /// under control k; the simulator driven by hand with those controls gives the same record.
    #[test]
    fn timing_matches_design() {
        let s = spec(6);
        let answers = vec![0.1, -0.2, 0.3, -0.4, 0.5, -0.6];
        let mut p = Script {
            answers: answers.clone(),
            seen: Vec::new(),
        };
        let run = run_episode(&s, &mut p).unwrap();
        assert_eq!(run.controls, answers);
        assert_eq!(run.fidelity.len(), 7);
        assert_eq!(run.energy.len(), 7);
        assert_eq!(run.dr.len(), 6);
        let mut sim = Simulator::new(s.clone()).unwrap();
        assert_eq!(sim.truth().fidelity, run.fidelity[0]);
        let held: Vec<f64> = std::iter::once(0.7)
            .chain(answers[..5].iter().copied())
            .collect();
        for (k, &lambda) in held.iter().enumerate() {
            assert_eq!(run.applied(&s, k), Some(lambda));
            let dr = sim.advance(lambda).unwrap().unwrap()[0];
            assert_eq!(dr.to_bits(), run.dr[k][0].to_bits(), "interval {k}");
            assert_eq!(p.seen[k], (k as u64, dr, lambda));
            assert_eq!(sim.truth().fidelity, run.fidelity[k + 1]);
        }
        // Initial state -z, target +y: F(0) = 1/2.
        assert!((run.fidelity[0] - 0.5).abs() < 1e-15);
    }

    #[test]
    fn bad_controls_are_rejected() {
        for bad in [f64::NAN, f64::INFINITY, 4.5, -4.0001] {
            let mut p = Script {
                answers: vec![0.0, bad, 0.0],
                seen: Vec::new(),
            };
            let err = run_episode(&spec(3), &mut p).unwrap_err();
            assert!(
                matches!(err, PolicyError::BadControl { step: 1, .. }),
                "{bad}: {err}"
            );
        }
    }

    #[test]
    fn ensemble_is_thread_count_independent_and_matches_single_runs() {
        let make = |e: u64| EpisodeSpec {
            episode: e,
            ..spec(20)
        };
        let policy =
            || -> Box<dyn Policy> { Box::new(Constant::new(ConstantConfig { lambda: 1.5 })) };
        let one = run_ensemble(make, 70, policy, 1).unwrap();
        let three = run_ensemble(make, 70, policy, 3).unwrap();
        assert_eq!(one, three);
        assert_eq!(one.fidelity.mean.len(), 21);
        assert_eq!(one.controls.mean, vec![1.5; 20]);
        // The mean of the final fidelities of single runs (summed in the same chunk order).
        let mut chunks = Vec::new();
        for c in 0..70usize.div_ceil(physics::ensemble::CHUNK) {
            let mut s = 0.0;
            for e in c * physics::ensemble::CHUNK..((c + 1) * physics::ensemble::CHUNK).min(70) {
                let mut p = Constant::new(ConstantConfig { lambda: 1.5 });
                s += run_episode(&make(e as u64), &mut p)
                    .unwrap()
                    .final_fidelity();
            }
            chunks.push(s);
        }
        let mean = chunks.iter().sum::<f64>() / 70.0;
        assert_eq!(one.final_fidelity().mean, mean);
        assert!(one.final_fidelity().sem > 0.0);
    }

    #[test]
    fn ensemble_reports_the_first_failing_episode() {
        // Episodes 40 and later have an invalid initial control of 9 + episode.
        let make = |e: u64| EpisodeSpec {
            episode: e,
            initial_control: if e >= 40 { 9.0 + e as f64 } else { 0.0 },
            delay_steps: 0,
            detector_bandwidth: 0.0,
            more_controls: Vec::new(),
            target_follows_drift: false,
            ..spec(5)
        };
        let err = run_ensemble(make, 100, || Box::new(Zero::new()), 4).unwrap_err();
        assert!(
            matches!(
                err,
                PolicyError::Physics(PhysicsError::InvalidParameter {
                    name: "initial_control",
                    value: 49.0,
                    ..
                })
            ),
            "{err}"
        );
    }

    /// Cavity episodes side by side (a partial block, two initial states, a policy that fails
    /// in one lane only) against the same episodes one by one: the same runs, bit for bit;
    /// and `run_ensemble` on the batched path against a sequential loop, on 1 and 2 threads.
    /// A policy with its lane rule hidden: the ensemble runs it one episode at a time.
    struct Alone(Box<dyn Policy>);

    impl Policy for Alone {
        fn name(&self) -> &str {
            self.0.name()
        }
        fn reset(&mut self, spec: &EpisodeSpec) -> Result<()> {
            self.0.reset(spec)
        }
        fn act(&mut self, obs: &Observation<'_>) -> Result<f64> {
            self.0.act(obs)
        }
    }

    /// The qubit scenarios and policies with a lane rule: the paper's Fig. 2 qubit, and a
    /// biased qubit with a measurement phase, an inefficient detector, a mixed initial state
    /// and tight bounds (which clip the constant), under greedy, PaQS, PaQS with another
    /// epsilon, zero and a constant.
    fn lane_rule_cases() -> Vec<(EpisodeSpec, &'static str)> {
        let fig2 = EpisodeSpec {
            steps: 80,
            ..physics::presets::FIG2.spec()
        };
        let biased = EpisodeSpec {
            model: ModelSpec::Qubit(QubitParams {
                eps: 0.4,
                phi: 0.3,
                eta: 0.7,
                ..Default::default()
            }),
            initial: StateData::from_state(
                &State::from_bloch([0.3, -0.2, 0.5]).unwrap().into_density(),
            ),
            lambda_min: -1.0,
            lambda_max: 2.5,
            initial_control: 0.2,
            target: TargetSpec::Bloch([0.0, 0.6, 0.8]),
            ..fig2.clone()
        };
        let mut cases = Vec::new();
        for spec in [fig2, biased] {
            for name in ["greedy", "paqs", "paqs=0.05", "zero", "constant=3.1"] {
                cases.push((spec.clone(), name));
            }
        }
        cases
    }

    /// Each lane of a rule block is its episode under the policy alone, bit for bit (blocks of
    /// sixteen and of five, initial states differing between lanes).
    #[test]
    fn a_lane_rule_block_is_its_episodes_under_the_policy_alone() {
        for (base, name) in lane_rule_cases() {
            let make = || crate::build(&name.parse::<crate::PolicyConfig>().unwrap());
            let rule = make().lane_rule(&base).unwrap().expect("a lane rule");
            for n in [LANES, 5] {
                let specs: Vec<EpisodeSpec> = (0..n as u64)
                    .map(|k| EpisodeSpec {
                        episode: 10 + k,
                        initial: if k % 4 == 3 {
                            StateData::from_state(&State::from_bloch([0.0, 0.0, 1.0]).unwrap())
                        } else {
                            base.initial.clone()
                        },
                        ..base.clone()
                    })
                    .collect();
                let runs = run_rule_block(&specs, &rule, name).unwrap().unwrap();
                for (l, spec) in specs.iter().enumerate() {
                    let alone = run_episode(spec, make().as_mut()).unwrap();
                    let lane = |col: &[[f64; LANES]]| col.iter().map(|c| c[l]).collect::<Vec<_>>();
                    assert_eq!(lane(&runs.fidelity), alone.fidelity, "{name} lane {l}");
                    assert_eq!(lane(&runs.energy), alone.energy, "{name} lane {l}");
                    assert_eq!(lane(&runs.controls), alone.controls, "{name} lane {l}");
                }
            }
        }
    }

    /// The qubit ensemble under a policy with a lane rule (run on lanes), or one that acts
    /// cheaply (random, one per lane on the block), is the ensemble of the policy run one
    /// episode at a time, bit for bit, whatever the thread count; a policy
    /// whose filter is not the truth, or a delayed loop under PaQS, has no lane rule.
    #[test]
    fn qubit_ensembles_on_lanes_are_the_episodes_one_by_one() {
        // And the random policy, which runs one per lane on the block (it acts cheaply).
        let mut cases = lane_rule_cases();
        let randoms: Vec<_> = cases
            .iter()
            .filter(|(_, n)| *n == "greedy")
            .map(|(s, _)| (s.clone(), "random"))
            .collect();
        cases.extend(randoms);
        for (base, name) in cases {
            let spec_for = |k: u64| EpisodeSpec {
                episode: k,
                ..base.clone()
            };
            let make = || crate::build(&name.parse::<crate::PolicyConfig>().unwrap());
            let alone = || -> Box<dyn Policy> { Box::new(Alone(make())) };
            // 37 episodes: two full blocks and a partial one.
            let reference = run_ensemble(spec_for, 37, alone, 1).unwrap();
            for threads in [1, 2] {
                let lanes = run_ensemble(spec_for, 37, make, threads).unwrap();
                assert_eq!(lanes, reference, "{name}, {threads} threads");
            }
        }
        let fig2 = physics::presets::FIG2.spec();
        let assumed = crate::build(&"greedy=eps:0.3".parse::<crate::PolicyConfig>().unwrap());
        assert!(assumed.lane_rule(&fig2).unwrap().is_none());
        let delayed = EpisodeSpec {
            delay_steps: 2,
            ..fig2
        };
        assert!(
            crate::Paqs::default()
                .lane_rule(&delayed)
                .unwrap()
                .is_none()
        );
    }

    #[test]
    fn episodes_side_by_side_are_the_episodes_alone() {
        use physics::presets;
        let base = EpisodeSpec {
            steps: 40,
            ..presets::CAVITY.spec(presets::PAPER_INITIAL_BLOCH).unwrap()
        };
        let other = presets::CAVITY.spec([0.0, 0.0, 1.0]).unwrap().initial;
        let spec_for = |k: u64| EpisodeSpec {
            episode: k,
            initial: if k % 3 == 1 {
                other.clone()
            } else {
                base.initial.clone()
            },
            ..base.clone()
        };
        let greedy = || -> Box<dyn Policy> {
            Box::new(crate::Greedy::new(crate::GreedyConfig {
                hold: 3,
                ..Default::default()
            }))
        };
        let specs: Vec<EpisodeSpec> = (0..5).map(spec_for).collect();
        let mut policies: Vec<Box<dyn Policy>> = (0..LANES).map(|_| greedy()).collect();
        let together = run_episode_block(&specs, &mut policies).unwrap().unwrap();
        for (spec, run) in specs.iter().zip(&together) {
            let alone = run_episode(spec, greedy().as_mut()).unwrap();
            assert_eq!(run, &alone, "episode {}", spec.episode);
        }
        // The bare qubit's block (its own batched kernel), under greedy and PaQS.
        let qubit = |k: u64| EpisodeSpec {
            episode: k,
            steps: 60,
            ..presets::FIG2.spec()
        };
        let qspecs: Vec<EpisodeSpec> = (0..7).map(qubit).collect();
        for name in ["greedy", "paqs"] {
            let make = || crate::build(&name.parse::<crate::PolicyConfig>().unwrap());
            let mut lanes: Vec<Box<dyn Policy>> = (0..LANES).map(|_| make()).collect();
            let together = run_episode_block(&qspecs, &mut lanes).unwrap().unwrap();
            for (spec, run) in qspecs.iter().zip(&together) {
                assert_eq!(run, &run_episode(spec, make().as_mut()).unwrap(), "{name}");
            }
        }
        // A policy failing in one lane fails the block.
        let mut failing: Vec<Box<dyn Policy>> = (0..LANES)
            .map(|l| -> Box<dyn Policy> {
                if l == 2 {
                    Box::new(Script {
                        answers: vec![f64::NAN; 40],
                        seen: Vec::new(),
                    })
                } else {
                    Box::new(Zero::new())
                }
            })
            .collect();
        assert!(run_episode_block(&specs, &mut failing).is_err());
        let traj = 19;
        let mut sequential = physics::ensemble::Accumulator::new(3 * 40 + 2);
        let mut returns = Vec::new();
        for k in 0..traj {
            let run = run_episode(&spec_for(k), greedy().as_mut()).unwrap();
            let row: Vec<f64> = run
                .fidelity
                .iter()
                .chain(&run.energy)
                .chain(&run.controls)
                .copied()
                .collect();
            sequential.add(&row);
            returns.push(Returns::of(&run.fidelity));
        }
        for threads in [1, 2] {
            let e = run_ensemble(spec_for, traj, greedy, threads).unwrap();
            assert_eq!(e.returns, returns, "{threads} threads");
            let (mean, sem) = (sequential.mean(), sequential.sem());
            assert_eq!(e.fidelity.mean, mean[..41].to_vec());
            assert_eq!(e.fidelity.sem, sem[..41].to_vec());
            assert_eq!(e.controls.mean, mean[82..].to_vec());
        }
    }
}
