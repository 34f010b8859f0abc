//! The optimal feedback of the measured qubit, by dynamic programming (`--policy optimal`,
//! `optimal=final`): the finite-horizon Bellman recursion over the filter's Bloch vector
//! ([`bellman`]), solved once per episode setup on a grid ([`grid`]) with Gauss-Hermite
//! quadrature over the record ([`quadrature`]), and kept in a process-wide cache so that an
//! ensemble or a served run of many episodes solves it once, and on disk ([`store`]) so that
//! the next process reads it.
//!
//! At each step the policy updates its filter with the newest record and picks, among
//! `online_controls` controls evenly spaced over the bounds, the one that maximises the
//! expected value of the next state under the solved value function (one-step lookahead on
//! `V_{k+2}`). It applies to the bare qubit with a Bloch-vector target (any `eta`, `eps`,
//! `phi`, bounds, step and horizon); other models are refused at reset.
//!
//! Where greedy is myopic (it maximises the fidelity right after the next rotation), this
//! policy maximises the objective over the rest of the episode: the time-averaged fidelity
//! (`optimal`, the stabilisation problem) or the fidelity at the final time (`optimal=final`).

pub mod bellman;
pub mod grid;
pub mod quadrature;
pub mod store;

use crate::common::qubit_bloch;
use crate::common::{Setup, new_filter, restart_filter};
use crate::{Observation, Policy, PolicyError, Result};
use bellman::{Objective, Problem, Solution, control_grid, density};
use physics::{EpisodeSpec, Filter, ModelSpec, QubitKernel, Scheme, TargetSpec};
use serde::{Deserialize, Serialize};
use std::sync::{Arc, Mutex};

/// Options of the optimal policy. The defaults are where refining any of them further no
/// longer changes the Monte Carlo value on Fig. 2 beyond its error (`qloop optimal`
/// measures it; docs/results.md, "The optimal controller").
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct OptimalConfig {
    /// The objective [default: average].
    pub objective: Objective,
    /// Grid points per axis of the Bloch cube, 3..=129 [default: 31].
    pub grid: usize,
    /// Controls of the recursion, evenly spaced over the bounds, 2..=1025 [default: 17].
    pub controls: usize,
    /// Gauss-Hermite nodes of the record's noise, 1..=32 [default: 5].
    pub nodes: usize,
    /// Controls searched at each step, 2..=4097 [default: 65].
    pub online_controls: usize,
}

impl Default for OptimalConfig {
    fn default() -> Self {
        Self {
            objective: Objective::Average,
            grid: 31,
            controls: 17,
            nodes: 5,
            online_controls: 65,
        }
    }
}

impl OptimalConfig {
    /// Checks the sizes (`name`: the policy's name in the error).
    pub fn validate(&self, name: &str) -> Result<()> {
        for (what, v, lo, hi) in [
            ("grid", self.grid, 3, 129),
            ("controls", self.controls, 2, 1025),
            ("nodes", self.nodes, 1, 32),
            ("online_controls", self.online_controls, 2, 4097),
        ] {
            if !(lo..=hi).contains(&v) {
                return Err(PolicyError::InvalidName(
                    name.to_string(),
                    format!("{what} must lie in {lo}..={hi}, got {v}"),
                ));
            }
        }
        Ok(())
    }
}

/// What fixes a solved table: the episode's dynamics, horizon, bounds and target, and the
/// resolution (not its initial state, seed or index: one table serves them all).
#[derive(Clone, Debug, PartialEq, Serialize)]
struct Key {
    /// The store's format version.
    format: u32,
    model: ModelSpec,
    scheme: Scheme,
    dt: f64,
    steps: usize,
    target: [f64; 3],
    lambda_min: f64,
    lambda_max: f64,
    config: OptimalConfig,
}

/// A solved setup.
struct Solved {
    problem: Problem,
    solution: Solution,
}

/// Tables kept by this process (the most recent first).
static CACHE: Mutex<Vec<(Key, Arc<Solved>)>> = Mutex::new(Vec::new());

/// How many tables the cache keeps.
const CACHED: usize = 8;

/// The largest table the policy builds, in bytes (a 31^3 grid over 18000 steps): a spec of
/// more steps, or a finer grid, is refused at reset instead of exhausting the memory.
pub const MAX_TABLE_BYTES: u128 = 4 << 30;

/// The target's Bloch vector of `spec`, or why the optimal policy does not apply to it.
fn bloch_target(spec: &EpisodeSpec, name: &str) -> Result<[f64; 3]> {
    let unsupported = |reason: String| PolicyError::Unsupported {
        policy: name.to_string(),
        reason,
    };
    let ModelSpec::Qubit(_) = &spec.model else {
        return Err(unsupported(format!(
            "the dynamic program is over the qubit's Bloch ball; {} is not the bare qubit",
            spec.model.name()
        )));
    };
    let TargetSpec::Bloch(target) = spec.target else {
        return Err(unsupported("it needs a Bloch-vector target".into()));
    };
    Ok(target)
}

/// The problem of `spec` under `config`, or why the optimal policy does not apply.
pub fn problem_of(spec: &EpisodeSpec, config: &OptimalConfig, name: &str) -> Result<Problem> {
    let target = bloch_target(spec, name)?;
    let model = spec.model.build()?;
    let channel = &model.channels()[0];
    Ok(Problem {
        kernel: QubitKernel::new(
            model.h_drift(),
            model.h_control(),
            &channel.op,
            channel.eta,
            spec.dt,
        ),
        scheme: spec.scheme,
        dt: spec.dt,
        eta: channel.eta,
        steps: spec.steps,
        controls: control_grid(spec.lambda_min, spec.lambda_max, config.controls),
        target,
        objective: config.objective,
        quadrature: Vec::new(),
    }
    .with_nodes(config.nodes))
}

/// The solved table of `spec` under `config`, from the cache, else from the store, else
/// solved now (the model is built only then: a reset that finds its table is cheap).
fn solved(spec: &EpisodeSpec, config: &OptimalConfig, name: &str) -> Result<Arc<Solved>> {
    config.validate(name)?;
    let target = bloch_target(spec, name)?;
    let bytes = (config.grid as u128).pow(3) * spec.steps.max(1) as u128 * 8;
    if bytes > MAX_TABLE_BYTES {
        return Err(PolicyError::Unsupported {
            policy: name.to_string(),
            reason: format!(
                "its table would hold {:.1} GB ({}^3 grid x {} steps), above the {} GB it builds: use fewer steps or a smaller grid",
                bytes as f64 / 1e9,
                config.grid,
                spec.steps,
                MAX_TABLE_BYTES >> 30
            ),
        });
    }
    let key = Key {
        format: 1,
        model: spec.model.clone(),
        scheme: spec.scheme,
        dt: spec.dt,
        steps: spec.steps,
        target,
        lambda_min: spec.lambda_min,
        lambda_max: spec.lambda_max,
        // The controls searched per step do not change the table.
        config: OptimalConfig {
            online_controls: 0,
            ..config.clone()
        },
    };
    let lock = || {
        CACHE
            .lock()
            .unwrap_or_else(|poisoned| poisoned.into_inner())
    };
    if let Some((_, s)) = lock().iter().find(|(k, _)| *k == key) {
        return Ok(s.clone());
    }
    let problem = problem_of(spec, config, name)?;
    let stored = store::folder().zip(serde_json::to_string(&key).ok());
    let loaded = stored
        .as_ref()
        .and_then(|(dir, text)| store::load(dir, text))
        .filter(|s| s.grid.points() == config.grid && s.values.len() == spec.steps.max(1));
    let solution = match loaded {
        Some(s) => s,
        None => {
            let start = std::time::Instant::now();
            let solution = problem.solve(config.grid);
            tracing::debug!(
                policy = name,
                grid = config.grid,
                controls = config.controls,
                steps = spec.steps,
                seconds = start.elapsed().as_secs_f64(),
                "solved the dynamic program"
            );
            if let Some((dir, text)) = &stored {
                store::save(dir, text, &solution);
            }
            solution
        }
    };
    let s = Arc::new(Solved { problem, solution });
    let mut cache = lock();
    cache.retain(|(k, _)| *k != key);
    cache.insert(0, (key, s.clone()));
    cache.truncate(CACHED);
    Ok(s)
}

/// The expected return of `spec`'s episode under the optimal policy of `config`, as the
/// solved table predicts it: the time-averaged fidelity over `t_1..t_N` (average) or the
/// final fidelity (final).
pub fn predicted_value(spec: &EpisodeSpec, config: &OptimalConfig) -> Result<f64> {
    let s = solved(spec, config, "optimal")?;
    let rho0 = density(qubit_bloch(&spec.initial.to_state()?));
    let v = s
        .solution
        .episode_value(&s.problem, &rho0, spec.initial_control);
    Ok(match config.objective {
        Objective::Average => v / spec.steps as f64,
        Objective::Final => v,
    })
}

/// The solved table of a spec as action values: what each control, decided at a step from
/// the filter's state, is worth over the rest of the episode when the optimum follows. It is
/// the critic a learned policy trains against (the regret loss of the `learning` crate).
#[derive(Clone)]
pub struct ActionValues {
    solved: Arc<Solved>,
    steps: usize,
}

impl ActionValues {
    /// The table of `spec` under `config` (from the cache or the store, else solved now), or
    /// why the optimal policy does not apply to `spec`.
    pub fn of(spec: &EpisodeSpec, config: &OptimalConfig) -> Result<Self> {
        spec.validate()?;
        Ok(Self {
            solved: solved(spec, config, "optimal")?,
            steps: spec.steps,
        })
    }

    /// `Q_k(rho, a) = E[V_{k+2}(Phi(rho, a, dr))]` for the control `a` decided at step `k`
    /// from the filter's state `rho = rho_{k+1}` (after the record of interval `k`) and held
    /// over interval `k + 1`, where `V_j` sums the objective's rewards from `t_j` on; `None`
    /// for the last step, whose control holds over no interval. `rho` is a Bloch vector.
    pub fn value(&self, rho: [f64; 3], step: usize, a: f64) -> Option<f64> {
        let next = step + 2;
        if next > self.steps {
            return None;
        }
        let s = &self.solved;
        Some(
            s.problem
                .expected(&s.solution.grid, s.solution.value(next), &density(rho), a),
        )
    }
}

/// The dynamic-programming policy.
pub struct Optimal {
    config: OptimalConfig,
    name: String,
    solved: Option<Arc<Solved>>,
    online: Vec<f64>,
    filter: Option<(Setup, Filter)>,
    steps: u64,
    fallback: f64,
    ready: bool,
}

impl Optimal {
    /// The policy of `config`.
    pub fn new(config: OptimalConfig) -> Self {
        let name = match config.objective {
            Objective::Average => "optimal".to_string(),
            Objective::Final => "optimal=final".to_string(),
        };
        Self {
            config,
            name,
            solved: None,
            online: Vec::new(),
            filter: None,
            steps: 0,
            fallback: 0.0,
            ready: false,
        }
    }
}

impl Policy for Optimal {
    fn name(&self) -> &str {
        &self.name
    }

    fn reset(&mut self, spec: &EpisodeSpec) -> Result<()> {
        self.ready = false;
        spec.validate()?;
        crate::common::fixed_target_only(spec, &self.name, "greedy=lookahead follows it")?;
        self.config.validate(&self.name)?;
        self.solved = Some(solved(spec, &self.config, &self.name)?);
        self.online = control_grid(
            spec.lambda_min,
            spec.lambda_max,
            self.config.online_controls,
        );
        // The filter is rebuilt when the model, scheme or step changes, restarted otherwise.
        let setup = Setup::of(spec);
        match &mut self.filter {
            Some((s, f)) if *s == setup => restart_filter(f, spec)?,
            _ => {
                self.filter = None;
                self.filter = Some((setup, new_filter(spec.model.build()?.as_ref(), spec)?));
            }
        }
        self.steps = spec.steps as u64;
        self.fallback = spec.clip(0.0);
        self.ready = true;
        Ok(())
    }

    fn act(&mut self, obs: &Observation<'_>) -> Result<f64> {
        let (Some(s), Some((_, filter))) = (&self.solved, self.filter.as_mut()) else {
            return Err(PolicyError::NotReset(self.name.clone()));
        };
        if !self.ready {
            return Err(PolicyError::NotReset(self.name.clone()));
        }
        filter.update(&obs.applied, obs.dr)?;
        // The filter now holds rho_{k+1}; the control is held over interval k + 1, which
        // leads to rho_{k+2}. After the last interval nothing is held: any valid value.
        let next = obs.step + 2;
        if next > self.steps {
            return Ok(self.fallback);
        }
        let rho = density(qubit_bloch(filter.state()));
        let v = s.solution.value(next as usize);
        Ok(s.problem.best(&s.solution.grid, v, &rho, &self.online).0)
    }
}

impl crate::registry::Analytic for Optimal {
    type Config = OptimalConfig;
    const NAME: &'static str = "optimal";
    fn parse(value: Option<&str>) -> std::result::Result<OptimalConfig, String> {
        let objective = match value {
            None => Objective::Average,
            Some(v) => v.parse().map_err(|_| {
                format!("optimal takes average or final (the objective), got {v:?}")
            })?,
        };
        Ok(OptimalConfig {
            objective,
            ..OptimalConfig::default()
        })
    }
    fn value(config: &OptimalConfig) -> Option<String> {
        (config.objective == Objective::Final).then(|| "final".to_string())
    }
    fn from_config(config: OptimalConfig) -> Self {
        Optimal::new(config)
    }
}

#[cfg(test)]
mod tests;
