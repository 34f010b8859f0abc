//! Replay and re-simulation of recordings (DESIGN.md, "Recording and replay").
//!
//! - [`replay`]: feeds each episode's recorded measurements to a policy and compares its
//!   controls with the recorded ones (bit for bit unless a tolerance is given).
//! - [`resim`]: re-runs the simulator from the recorded spec and seed with the recorded applied
//!   controls and compares every measurement bit for bit.

use anyhow::{Context, Result, bail};
use controller_node::Observation;
use messages::convert::episode_from_wire;
use messages::v1;
use physics::{EpisodeSpec, Simulator};
use recordings::Recording;
use serde::Serialize;
use std::collections::BTreeMap;

/// One episode of a recording.
#[derive(Clone, Debug)]
pub struct RecordedEpisode {
    /// The run id (from the spec's key).
    pub run: String,
    /// The spec.
    pub spec: EpisodeSpec,
    /// Measurements by step.
    pub measurements: BTreeMap<u64, v1::Measurement>,
    /// Truth by step (carries the control applied over each interval).
    pub truth: BTreeMap<u64, v1::Truth>,
    /// Every decodable control on the run's control key, in order.
    pub controls: Vec<v1::Control>,
    /// The outcome, if recorded.
    pub outcome: Option<v1::Outcome>,
    /// Standby controllers' controls by controller and step (first per step).
    pub shadow: BTreeMap<String, BTreeMap<u64, f64>>,
}

impl RecordedEpisode {
    /// The control held over interval `k`: the recorded truth's, else interval 0's initial
    /// control or the accepted control of step `k - 1`.
    pub fn applied(&self, k: u64) -> Option<f64> {
        if let Some(t) = self.truth.get(&k) {
            return Some(t.lambda);
        }
        if k == 0 {
            return Some(self.spec.initial_control);
        }
        self.accepted_control(k - 1).map(|c| c.lambda[0])
    }

    /// The control of step `k` that the simulator applied: the first recorded control for this
    /// episode and step whose value was applied over interval `k + 1` (or, without truth, the
    /// first finite in-bound one).
    pub fn accepted_control(&self, k: u64) -> Option<&v1::Control> {
        let applied_next = self.truth.get(&(k + 1)).map(|t| t.lambda);
        self.controls.iter().find(|c| {
            c.episode == self.spec.episode
                && c.step == k
                && c.lambda.len() == 1
                && self.spec.in_bounds(c.lambda[0])
                && applied_next.is_none_or(|a| a.to_bits() == c.lambda[0].to_bits())
        })
    }
}

/// Groups a recording's messages by run and episode.
pub fn episodes(rec: &Recording) -> Result<Vec<RecordedEpisode>> {
    let mut out: Vec<RecordedEpisode> = Vec::new();
    let run_of = |topic: &str| {
        topic
            .split('/')
            .skip_while(|c| *c != "run")
            .nth(1)
            .unwrap_or("")
            .to_string()
    };
    // Specs first: across keys the recorder's order is not the publication order, so a
    // measurement or control may be recorded before its episode's spec.
    use messages::Wire;
    for m in rec.messages.iter().filter(|m| m.topic.ends_with("/spec")) {
        let run = run_of(&m.topic);
        let w = v1::EpisodeSpec::decode_bytes(&m.data)?;
        if !out
            .iter()
            .any(|e| e.run == run && e.spec.episode == w.episode)
        {
            let spec = episode_from_wire(&w)
                .with_context(|| format!("recorded spec of episode {}", w.episode))?;
            out.push(RecordedEpisode {
                run,
                spec,
                measurements: BTreeMap::new(),
                truth: BTreeMap::new(),
                controls: Vec::new(),
                outcome: None,
                shadow: BTreeMap::new(),
            });
        }
    }
    for m in &rec.messages {
        let run = run_of(&m.topic);
        let find = |out: &mut Vec<RecordedEpisode>, episode: u64| {
            out.iter_mut()
                .position(|e| e.run == run && e.spec.episode == episode)
        };
        if m.topic.ends_with("/spec") {
            continue;
        } else if m.topic.ends_with("/measurement") {
            let x = v1::Measurement::decode_bytes(&m.data)?;
            if let Some(i) = find(&mut out, x.episode) {
                out[i].measurements.entry(x.step).or_insert(x);
            }
        } else if m.topic.ends_with("/truth") {
            let x = v1::Truth::decode_bytes(&m.data)?;
            if let Some(i) = find(&mut out, x.episode) {
                out[i].truth.entry(x.step).or_insert(x);
            }
        } else if m.topic.ends_with("/control") {
            // Bad input is recorded too: undecodable controls are skipped here.
            if let Ok(x) = v1::Control::decode_bytes(&m.data)
                && let Some(i) = find(&mut out, x.episode)
            {
                out[i].controls.push(x);
            }
        } else if m.topic.contains("/shadow/") {
            if let Ok(x) = v1::Control::decode_bytes(&m.data)
                && let Some(i) = find(&mut out, x.episode)
                && let [lambda] = x.lambda[..]
            {
                out[i]
                    .shadow
                    .entry(x.controller)
                    .or_default()
                    .entry(x.step)
                    .or_insert(lambda);
            }
        } else if m.topic.ends_with("/outcome") {
            let x = v1::Outcome::decode_bytes(&m.data)?;
            if let Some(i) = find(&mut out, x.episode) {
                out[i].outcome = Some(x);
            }
        }
    }
    if out.is_empty() {
        bail!("the recording has no episode spec");
    }
    Ok(out)
}

/// How a standby controller's controls differed from the applied ones in one episode.
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct ShadowDisagreement {
    /// Run id.
    pub run: String,
    /// Episode.
    pub episode: u64,
    /// The standby controller.
    pub controller: String,
    /// Steps where both a shadow control and the applied control are known.
    pub steps: usize,
    /// Mean |shadow - applied|.
    pub mean_abs: f64,
    /// Largest |shadow - applied|.
    pub max_abs: f64,
    /// Per step `(step, shadow - applied)`.
    pub per_step: Vec<(u64, f64)>,
}

/// The disagreement of every standby controller with the control that was applied (control
/// `k` is applied over interval `k + 1`, as recorded in the truth).
pub fn shadow_disagreement(eps: &[RecordedEpisode]) -> Vec<ShadowDisagreement> {
    let mut out = Vec::new();
    for ep in eps {
        for (controller, controls) in &ep.shadow {
            let per_step: Vec<(u64, f64)> = controls
                .iter()
                .filter_map(|(&k, &v)| ep.truth.get(&(k + 1)).map(|t| (k, v - t.lambda)))
                .collect();
            if per_step.is_empty() {
                continue;
            }
            let n = per_step.len();
            out.push(ShadowDisagreement {
                run: ep.run.clone(),
                episode: ep.spec.episode,
                controller: controller.clone(),
                steps: n,
                mean_abs: per_step.iter().map(|(_, d)| d.abs()).sum::<f64>() / n as f64,
                max_abs: per_step.iter().map(|(_, d)| d.abs()).fold(0.0, f64::max),
                per_step,
            });
        }
    }
    out
}

/// Where a comparison first failed.
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct Divergence {
    /// Run id.
    pub run: String,
    /// Episode.
    pub episode: u64,
    /// Step.
    pub step: u64,
    /// What was compared.
    pub what: String,
    /// The recorded value.
    pub recorded: f64,
    /// The recomputed value.
    pub computed: f64,
}

/// The result of a replay or a resim.
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct Comparison {
    /// Episodes compared.
    pub episodes: usize,
    /// Values compared.
    pub compared: usize,
    /// The first divergence, if any.
    pub divergence: Option<Divergence>,
}

/// Replays every episode through the policy named `policy` (default: the recorded controller's
/// id parsed as a policy name; `transformer` with `weights`, see
/// [`crate::policies::policy_by_name`]) and compares controls: equal bits when `tolerance` is
/// 0, else `|diff| <= tolerance`.
pub fn replay(
    rec: &Recording,
    policy: Option<&str>,
    weights: Option<&str>,
    tolerance: f64,
) -> Result<Comparison> {
    let mut compared = 0;
    let eps = episodes(rec)?;
    for ep in &eps {
        let Some(first) = ep.accepted_control(0) else {
            bail!(
                "episode {} of run {} has no accepted control to compare",
                ep.spec.episode,
                ep.run
            )
        };
        let cfg = policy.unwrap_or(&first.controller);
        let mut p = crate::policies::policy_by_name(cfg, weights).with_context(|| {
            format!("recorded controller {cfg:?} is not a policy name; give --policy")
        })?;
        p.reset(&ep.spec)?;
        for (&k, m) in &ep.measurements {
            // What the controller saw: the applied control carried by the measurement, else the
            // one the truth recorded.
            let applied = match m.applied {
                Some(a) => a,
                None => ep.applied(k).with_context(|| {
                    format!(
                        "episode {} step {k}: applied control unknown",
                        ep.spec.episode
                    )
                })?,
            };
            let got = p.act(&Observation {
                step: k,
                dr: &m.dr,
                applied,
            })?;
            let Some(rec_ctrl) = ep.accepted_control(k) else {
                continue;
            };
            let want = rec_ctrl.lambda[0];
            compared += 1;
            let same = if tolerance == 0.0 {
                got.to_bits() == want.to_bits()
            } else {
                (got - want).abs() <= tolerance
            };
            if !same {
                return Ok(Comparison {
                    episodes: eps.len(),
                    compared,
                    divergence: Some(Divergence {
                        run: ep.run.clone(),
                        episode: ep.spec.episode,
                        step: k,
                        what: format!("control of {cfg}"),
                        recorded: want,
                        computed: got,
                    }),
                });
            }
        }
    }
    Ok(Comparison {
        episodes: eps.len(),
        compared,
        divergence: None,
    })
}

/// Re-simulates every episode from its spec and seed under the recorded applied controls and
/// compares each measurement's record increments bit for bit (and the truth's fidelity).
pub fn resim(rec: &Recording) -> Result<Comparison> {
    let mut compared = 0;
    let eps = episodes(rec)?;
    for ep in &eps {
        let mut sim = Simulator::new(ep.spec.clone())?;
        for (&k, m) in &ep.measurements {
            if k != sim.steps_done() as u64 {
                bail!(
                    "episode {} of run {}: measurement {k} recorded without its predecessors",
                    ep.spec.episode,
                    ep.run
                );
            }
            let lambda = ep.applied(k).with_context(|| {
                format!(
                    "episode {} step {k}: applied control unknown (no truth channel)",
                    ep.spec.episode
                )
            })?;
            let Some(dr) = sim.advance(lambda)? else {
                bail!("episode {}: more measurements than steps", ep.spec.episode)
            };
            for (j, (a, b)) in m.dr.iter().zip(dr.iter()).enumerate() {
                compared += 1;
                if a.to_bits() != b.to_bits() || m.dr.len() != dr.len() {
                    return Ok(Comparison {
                        episodes: eps.len(),
                        compared,
                        divergence: Some(Divergence {
                            run: ep.run.clone(),
                            episode: ep.spec.episode,
                            step: k,
                            what: format!("dr[{j}]"),
                            recorded: *a,
                            computed: *b,
                        }),
                    });
                }
            }
            if let Some(t) = ep.truth.get(&k) {
                let f = sim.truth().fidelity;
                compared += 1;
                if f.to_bits() != t.fidelity.to_bits() {
                    return Ok(Comparison {
                        episodes: eps.len(),
                        compared,
                        divergence: Some(Divergence {
                            run: ep.run.clone(),
                            episode: ep.spec.episode,
                            step: k,
                            what: "fidelity".into(),
                            recorded: t.fidelity,
                            computed: f,
                        }),
                    });
                }
            }
        }
    }
    Ok(Comparison {
        episodes: eps.len(),
        compared,
        divergence: None,
    })
}
