//! Policies against each other on the qubit scenarios ([`super::scenarios`]): mean fidelity vs
//! time with s.e. over common noise, both objectives (the time-averaged fidelity and the final
//! fidelity) with each policy's paired difference to a reference policy over the same noise,
//! the late mean, times to thresholds, and the inference time per step of each policy, with
//! one PNG plot per scenario.

use super::plot::{Curve, curves_png};
use super::scenarios::Scenario;
use crate::{LearningError, Result, policy_factory};
use physics::EpisodeSpec;
use policies::episode::{Estimate, run_ensemble, run_episode};
use policies::{Observation, Policy};
use serde::Serialize;
use std::collections::BTreeMap;
use std::path::Path;
use std::time::Instant;

/// A policy minus the reference policy, episode by episode over the same noise.
#[derive(Clone, Debug, Serialize)]
pub struct Paired {
    /// The reference policy.
    pub against: String,
    /// Difference of the time-averaged fidelities.
    pub average_fidelity: Estimate,
    /// Difference of the final fidelities.
    pub final_fidelity: Estimate,
}

/// One policy's results in one scenario.
#[derive(Debug, Serialize)]
pub struct PolicyEval {
    /// The policy's name.
    pub policy: String,
    /// The time-averaged fidelity, the mean of `F(t_k)` over `k = 1..N` (stabilisation).
    pub average_fidelity: Estimate,
    /// Fidelity at the end of the episode.
    pub final_fidelity: Estimate,
    /// This policy minus the reference (`null` for the reference itself, or without one).
    pub paired: Option<Paired>,
    /// Mean over the last half of the episode of the mean fidelity curve.
    pub late_fidelity: f64,
    /// First time the mean fidelity reaches each threshold (`null`: never).
    pub time_to_threshold: Vec<Option<f64>>,
    /// Mean fidelity at each time.
    pub mean: Vec<f64>,
    /// Its standard error.
    pub sem: Vec<f64>,
}

/// One scenario's results.
#[derive(Debug, Serialize)]
pub struct ScenarioEval {
    /// The scenario's name.
    pub name: String,
    /// What it is.
    pub about: String,
    /// Detection efficiency.
    pub eta: f64,
    /// Detuning.
    pub eps: f64,
    /// The qubit's target Bloch vector.
    pub target: [f64; 3],
    /// The transformer's weights (`null`: no shipped model for this scenario; not evaluated).
    pub transformer_weights: Option<String>,
    /// The weights of every learned policy evaluated (transformer, gru, rnn).
    pub weights: BTreeMap<String, String>,
    /// Trajectories per policy.
    pub trajectories: u64,
    /// The times of the curves.
    pub t: Vec<f64>,
    /// The fidelity thresholds of `time_to_threshold`.
    pub thresholds: Vec<f64>,
    /// Every policy's results.
    pub policies: Vec<PolicyEval>,
    /// The PNG of the mean curves.
    pub plot: String,
    /// Wall time of the scenario.
    pub seconds: f64,
}

/// Inference time of one policy.
#[derive(Debug, Serialize)]
pub struct Timing {
    /// The scenario whose episodes were timed.
    pub scenario: String,
    /// The policy.
    pub policy: String,
    /// Steps timed.
    pub steps: usize,
    /// Median of `act`, in microseconds.
    pub p50_us: f64,
    /// 99th percentile.
    pub p99_us: f64,
    /// Mean.
    pub mean_us: f64,
}

/// The weights given for the learned policies (`None`: the scenario's shipped model).
#[derive(Clone, Debug, Default)]
pub struct Weights {
    /// The transformer's.
    pub transformer: Option<String>,
    /// The GRU's.
    pub gru: Option<String>,
    /// The RNN's.
    pub rnn: Option<String>,
}

impl Weights {
    /// The weights of learned policy `name` in scenario `sc`: the given ones, else the
    /// scenario's shipped model (`Some(None)`: none shipped). `None`: an analytic policy.
    /// `name` may be `<policy>@<weights>` (e.g. `transformer@qubit-fig2-optimal`): a learned
    /// policy with those weights, so that one scenario can compare two networks.
    pub fn of(&self, sc: &Scenario, name: &str) -> Option<Option<String>> {
        if let Some((_, w)) = name.split_once('@') {
            return Some(Some(w.to_string()));
        }
        let base = name
            .parse::<policies::registry::PolicyName>()
            .map_or("", |n| n.base());
        let given = match base {
            "transformer" => &self.transformer,
            "gru" => &self.gru,
            "rnn" => &self.rnn,
            _ => return None,
        };
        Some(
            given
                .clone()
                .or_else(|| crate::registry::shipped_weights(name, sc.model)),
        )
    }
}

/// The policy of an evaluated name (`transformer@W` is `transformer`).
fn policy_of(name: &str) -> &str {
    name.split_once('@').map_or(name, |(p, _)| p)
}

/// How a scenario is evaluated.
#[derive(Clone, Copy, Debug)]
pub struct Options<'a> {
    /// Trajectories per policy (`None`: the scenario's).
    pub trajectories: Option<u64>,
    /// Noise seed (and seed of the random initial states).
    pub seed: u64,
    /// Fidelity thresholds whose first-passage time of the mean curve is reported.
    pub thresholds: &'a [f64],
    /// Threads of the ensembles (0: all cores).
    pub threads: usize,
    /// Folder of the plots.
    pub out: &'a Path,
    /// The learned policies' weights.
    pub weights: &'a Weights,
    /// The policy the others are paired with (`None`: greedy when evaluated, else the first).
    pub reference: Option<&'a str>,
}

/// A policy that records the wall time of each `act`.
struct Timed {
    inner: Box<dyn Policy>,
    micros: Vec<f64>,
}

impl Policy for Timed {
    fn name(&self) -> &str {
        self.inner.name()
    }

    fn reset(&mut self, spec: &EpisodeSpec) -> policies::Result<()> {
        self.inner.reset(spec)
    }

    fn act(&mut self, obs: &Observation<'_>) -> policies::Result<f64> {
        let t0 = Instant::now();
        let out = self.inner.act(obs);
        self.micros.push(t0.elapsed().as_secs_f64() * 1e6);
        out
    }
}

/// An error of `policy` in scenario `sc`.
fn in_scenario(sc: &Scenario, policy: &str, e: impl Into<LearningError>) -> LearningError {
    e.into().context(format!("{}: policy {policy}", sc.name))
}

/// Evaluates `policies` on scenario `sc`, every policy on the same noise streams and initial
/// states (common random numbers), and draws `<out>/<scenario>-fidelity.png`. A learned
/// policy with neither given nor shipped weights is skipped with a warning. `done` is called
/// after each policy.
pub fn evaluate(
    opts: &Options<'_>,
    sc: &Scenario,
    policies: &[String],
    done: &dyn Fn(),
) -> Result<ScenarioEval> {
    let start = Instant::now();
    let trajectories = opts.trajectories.unwrap_or(sc.trajectories);
    let mut weights = BTreeMap::new();
    let first = sc.spec(opts.seed, 0)?;
    first.validate()?;
    let t: Vec<f64> = (0..=first.steps).map(|k| k as f64 * first.dt).collect();
    let mut out = Vec::new();
    let mut curves = Vec::new();
    let mut summaries = Vec::new();
    for name in policies {
        let make = match opts.weights.of(sc, name) {
            Some(None) => {
                tracing::warn!(
                    scenario = sc.name,
                    policy = name.as_str(),
                    "no shipped {name} model for this scenario (train it with scripts/train-models.sh, or give its weights); skipped"
                );
                done();
                continue;
            }
            Some(Some(w)) => {
                let make = policy_factory(policy_of(name), Some(&w))?;
                weights.insert(name.clone(), w);
                make
            }
            None => policy_factory(name, None)?,
        };
        // Every episode's spec differs from the first only in its index and initial state,
        // both valid by construction.
        let spec_for = |k: u64| sc.spec(opts.seed, k).expect("validated by the first spec");
        let summary = run_ensemble(spec_for, trajectories, &*make, opts.threads)
            .map_err(|e| in_scenario(sc, name, e))?;
        let f = &summary.fidelity;
        let half = f.mean.len() / 2;
        let late = f.mean[half..].iter().sum::<f64>() / (f.mean.len() - half) as f64;
        let time_to_threshold = opts
            .thresholds
            .iter()
            .map(|&thr| f.mean.iter().position(|&m| m >= thr).map(|k| t[k]))
            .collect();
        curves.push(Curve {
            name: name.clone(),
            t: t.clone(),
            mean: f.mean.clone(),
            sem: f.sem.clone(),
        });
        done();
        out.push(PolicyEval {
            policy: name.clone(),
            average_fidelity: summary.average_fidelity(),
            final_fidelity: summary.final_fidelity(),
            paired: None,
            late_fidelity: late,
            time_to_threshold,
            mean: f.mean.clone(),
            sem: f.sem.clone(),
        });
        summaries.push(summary);
    }
    let reference = opts
        .reference
        .and_then(|r| out.iter().position(|p| p.policy == r))
        .or_else(|| out.iter().position(|p| p.policy == "greedy"))
        .or((!out.is_empty()).then_some(0));
    if let Some(r) = reference {
        let against = out[r].policy.clone();
        for (i, p) in out.iter_mut().enumerate() {
            let (a, b) = (&summaries[i], &summaries[r]);
            if i == r {
                continue;
            }
            if let (Some(avg), Some(last)) = (a.paired(b, |x| x.average), a.paired(b, |x| x.last)) {
                p.paired = Some(Paired {
                    against: against.clone(),
                    average_fidelity: avg,
                    final_fidelity: last,
                });
            }
        }
    }
    let plot = opts.out.join(format!("{}-fidelity.png", sc.name));
    curves_png(
        &plot,
        &format!(
            "{}: mean fidelity, {} trajectories per policy",
            sc.name, trajectories
        ),
        if sc.cavity {
            "t (1/Omega)"
        } else {
            "t (1/kappa)"
        },
        "fidelity",
        &curves,
    )?;
    Ok(ScenarioEval {
        name: sc.name.into(),
        about: sc.about.into(),
        eta: sc.eta,
        eps: sc.eps,
        target: sc.target,
        transformer_weights: weights.get("transformer").cloned(),
        weights,
        trajectories,
        t,
        thresholds: opts.thresholds.to_vec(),
        policies: out,
        plot: plot.display().to_string(),
        seconds: start.elapsed().as_secs_f64(),
    })
}

/// Per-step inference time of each of `policies` over `episodes` episodes of `sc`, one
/// thread, one run (learned policies without weights are skipped).
pub fn inference_times(
    opts: &Options<'_>,
    sc: &Scenario,
    policies: &[String],
    episodes: usize,
) -> Result<Vec<Timing>> {
    let mut out = Vec::new();
    for name in policies {
        let w = match opts.weights.of(sc, name) {
            Some(None) => continue,
            w => w.flatten(),
        };
        let make = policy_factory(policy_of(name), w.as_deref())?;
        let mut timed = Timed {
            inner: make(),
            micros: Vec::new(),
        };
        for k in 0..episodes as u64 {
            run_episode(&sc.spec(opts.seed, k)?, &mut timed)
                .map_err(|e| in_scenario(sc, name, e))?;
        }
        let mut v = timed.micros;
        let mean = v.iter().sum::<f64>() / v.len().max(1) as f64;
        v.sort_by(f64::total_cmp);
        let quantile = |p| physics::stats::percentile(&v, p).unwrap_or(f64::NAN);
        out.push(Timing {
            scenario: sc.name.to_string(),
            policy: name.clone(),
            steps: v.len(),
            p50_us: quantile(0.5),
            p99_us: quantile(0.99),
            mean_us: mean,
        });
    }
    Ok(out)
}
