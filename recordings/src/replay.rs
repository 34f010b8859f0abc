//! Replay and re-simulation of recordings.
//!
//! - [`replay`]: feeds each episode's recorded measurements to a policy through a
//!   [`ControllerSession`], as the live controller received them, and compares its controls
//!   with the ones the simulator applied (bit for bit unless a tolerance is given).
//! - [`resim`]: re-runs the simulator from the recorded spec and seed with the recorded applied
//!   controls and compares every measurement bit for bit.
//!
//! Both read a recording by the protocol's own rules (the `protocol` crate): an episode's spec
//! is the one its measurements name by digest (another spec put on the spec key, by a spoofing
//! peer or a stale node, is counted and left out), and the control of step `k` that was applied
//! is the first control of the controller that measurement `k` names as active that passes the
//! simulator's acceptance rule ([`protocol::control_value`]).

use crate::Recording;
use messages::convert::episode_from_wire;
use messages::{Wire, v1};
use physics::{Controls, EpisodeSpec, Simulator};
use policies::{Observation, Policy, PolicyError};
use protocol::{ControllerSession, MeasurementEvent, Role, SpecEvent, control_value, spec_digest};
use serde::Serialize;
use std::collections::BTreeMap;

/// Why a recording cannot be replayed or re-simulated (a divergence is not an error: it is
/// the [`Comparison`]'s result).
#[derive(Debug, thiserror::Error)]
pub enum ReplayError {
    /// The recording lacks or contradicts what the comparison needs.
    #[error("{0}")]
    Record(String),
    /// The replayed policy failed.
    #[error(transparent)]
    Policy(#[from] PolicyError),
    /// The simulator refused the recorded spec or failed.
    #[error(transparent)]
    Physics(#[from] physics::PhysicsError),
}

/// Builds the replayed policy from its name (e.g. the policy registry).
pub type BuildPolicy<'a> = &'a dyn Fn(&str) -> std::result::Result<Box<dyn Policy>, PolicyError>;

/// Result alias of replay and resim.
pub type Result<T> = std::result::Result<T, ReplayError>;

macro_rules! bail {
    ($($t:tt)*) => {
        return Err(ReplayError::Record(format!($($t)*)))
    };
}

/// One episode of a recording.
#[derive(Clone, Debug)]
pub struct RecordedEpisode {
    /// The run id (from the spec's key).
    pub run: String,
    /// The spec the simulator served (the one its measurements name).
    pub spec: EpisodeSpec,
    /// The spec as published.
    pub spec_bytes: Vec<u8>,
    /// Its digest (`protocol::spec_digest` of `spec_bytes`), computed once.
    pub digest: u64,
    /// Measurements by step (the first of each step that names this spec).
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
    /// The controls held over interval `k`: the recorded truth's, else interval 0's initial
    /// controls or the accepted control of step `k - 1`.
    pub fn applied(&self, k: u64) -> Option<Controls> {
        if let Some(t) = self.truth.get(&k) {
            return truth_controls(t);
        }
        // Under a loop delay K interval k holds control k - 1 - K (the initial one before).
        let delay = self.spec.delay_steps as u64;
        if k <= delay {
            return Some(self.spec.initial_controls());
        }
        self.accepted_control(k - 1 - delay)
            .and_then(|c| Controls::from_slice(&c.lambda))
    }

    /// The control of step `k` that the simulator applied: the first recorded control for this
    /// episode and step, from the controller that measurement `k` names as active (any sender
    /// when it names none), that passes [`protocol::control_value`]; where the truth of
    /// interval `k + 1` (`k + 1 + K` under a loop delay `K`) is recorded, its values must be
    /// the ones applied there (otherwise the control came too late and the step ran on the
    /// fallback).
    pub fn accepted_control(&self, k: u64) -> Option<&v1::Control> {
        let active = self
            .measurements
            .get(&k)
            .map(|m| m.active.as_str())
            .filter(|a| !a.is_empty());
        let acts_on = k + 1 + self.spec.delay_steps as u64;
        let applied_next = self.truth.get(&acts_on).map(truth_controls);
        self.controls.iter().find(|c| {
            c.episode == self.spec.episode
                && c.step == k
                && active.is_none_or(|a| a == c.controller)
                && control_value(&self.spec, &c.lambda).is_ok_and(|v| {
                    applied_next.is_none_or(|a| a.is_some_and(|a| same_bits(&a, &v)))
                })
        })
    }
}

/// The controls a truth message says were held over its interval.
fn truth_controls(t: &v1::Truth) -> Option<Controls> {
    Controls::from_parts(t.lambda, &t.more_lambda)
}

/// Whether two lists of values are equal bit for bit.
fn same_bits(a: &[f64], b: &[f64]) -> bool {
    a.len() == b.len() && a.iter().zip(b).all(|(x, y)| x.to_bits() == y.to_bits())
}

/// A recording's episodes and what was left out of them.
#[derive(Clone, Debug, Default)]
pub struct RecordedRun {
    /// Episodes, by run and episode number.
    pub episodes: Vec<RecordedEpisode>,
    /// Messages left out, by what they were: `undecodable <leaf>`, `invalid spec`, `unserved
    /// spec` (a spec no measurement names), `foreign measurement` (naming another spec).
    pub ignored: BTreeMap<String, u64>,
}

/// The run id of a key `<prefix>/run/<run>/<what>`.
fn run_of(topic: &str) -> String {
    topic
        .split('/')
        .skip_while(|c| *c != "run")
        .nth(1)
        .unwrap_or("")
        .to_string()
}

/// What a key `<prefix>/run/<run>/<what>` carries: `spec`, `measurement`, `shadow/<id>`, ...
fn what_of(topic: &str) -> &str {
    let mut parts = topic.splitn(2, "/run/");
    let (_, Some(rest)) = (parts.next(), parts.next()) else {
        return "";
    };
    rest.split_once('/').map_or("", |(_, what)| what)
}

/// Groups a recording's messages by run and episode (see [`read_run`]); fails if the recording
/// has no usable episode spec.
pub fn episodes(rec: &Recording) -> Result<Vec<RecordedEpisode>> {
    Ok(read_run(rec)?.episodes)
}

/// Groups a recording's messages by run and episode, by the protocol's rules: the spec of an
/// episode is the one its measurements name by digest (the one most of them name; the first
/// valid one where they name none); undecodable messages, invalid specs, specs no measurement names and measurements
/// naming another spec are counted in [`RecordedRun::ignored`].
pub fn read_run(rec: &Recording) -> Result<RecordedRun> {
    let mut ignored: BTreeMap<String, u64> = BTreeMap::new();
    let mut skip = |what: &str| *ignored.entry(what.to_string()).or_default() += 1;
    // Specs first: across keys the recorder's order is not the publication order, so a
    // measurement or control may be recorded before its episode's spec.
    let mut specs: Vec<(String, u64, u64, Vec<u8>, EpisodeSpec)> = Vec::new();
    for m in rec.messages.iter().filter(|m| what_of(&m.topic) == "spec") {
        let Ok(w) = v1::EpisodeSpec::decode_bytes(&m.data) else {
            skip("undecodable spec");
            continue;
        };
        let run = run_of(&m.topic);
        let digest = spec_digest(&m.data);
        if specs.iter().any(|s| s.0 == run && s.2 == digest) {
            continue;
        }
        match episode_from_wire(&w) {
            Ok(spec) => specs.push((run, w.episode, digest, m.data.clone(), spec)),
            Err(_) => skip("invalid spec"),
        }
    }
    // The digest the simulator's measurements name, per run and episode: the one most
    // measurements name (a peer that puts a measurement of its own does not outnumber the
    // simulator's, one per step), the first named on a tie.
    let mut counts: BTreeMap<(String, u64), Vec<(u64, u64)>> = BTreeMap::new();
    for m in rec
        .messages
        .iter()
        .filter(|m| what_of(&m.topic) == "measurement")
    {
        if let Ok(x) = v1::Measurement::decode_bytes(&m.data)
            && x.spec_digest != 0
        {
            let named = counts.entry((run_of(&m.topic), x.episode)).or_default();
            match named.iter_mut().find(|(d, _)| *d == x.spec_digest) {
                Some((_, n)) => *n += 1,
                None => named.push((x.spec_digest, 1)),
            }
        }
    }
    let named: BTreeMap<(String, u64), u64> = counts
        .into_iter()
        .filter_map(|(key, named)| {
            let most = named.iter().map(|(_, n)| *n).max()?;
            named
                .iter()
                .find(|(_, n)| *n == most)
                .map(|(d, _)| (key, *d))
        })
        .collect();
    let mut out: Vec<RecordedEpisode> = Vec::new();
    for (run, episode, digest, bytes, spec) in specs {
        let served = match named.get(&(run.clone(), episode)) {
            Some(&d) => d == digest,
            None => !out
                .iter()
                .any(|e| e.run == run && e.spec.episode == episode),
        };
        if !served {
            skip("unserved spec");
            continue;
        }
        out.push(RecordedEpisode {
            run,
            spec,
            spec_bytes: bytes,
            digest,
            measurements: BTreeMap::new(),
            truth: BTreeMap::new(),
            controls: Vec::new(),
            outcome: None,
            shadow: BTreeMap::new(),
        });
    }
    for m in &rec.messages {
        let run = run_of(&m.topic);
        let find = |out: &mut Vec<RecordedEpisode>, episode: u64| {
            out.iter_mut()
                .position(|e| e.run == run && e.spec.episode == episode)
        };
        let leaf = what_of(&m.topic);
        if leaf == "spec" {
            continue;
        } else if leaf == "measurement" {
            let Ok(x) = v1::Measurement::decode_bytes(&m.data) else {
                skip("undecodable measurement");
                continue;
            };
            if let Some(i) = find(&mut out, x.episode) {
                if x.spec_digest != 0 && x.spec_digest != out[i].digest {
                    skip("foreign measurement");
                    continue;
                }
                out[i].measurements.entry(x.step).or_insert(x);
            }
        } else if leaf == "truth" {
            let Ok(x) = v1::Truth::decode_bytes(&m.data) else {
                skip("undecodable truth");
                continue;
            };
            if let Some(i) = find(&mut out, x.episode) {
                out[i].truth.entry(x.step).or_insert(x);
            }
        } else if leaf == "control" {
            // Bad input is recorded too: undecodable controls are left out here.
            let Ok(x) = v1::Control::decode_bytes(&m.data) else {
                skip("undecodable control");
                continue;
            };
            if let Some(i) = find(&mut out, x.episode) {
                out[i].controls.push(x);
            }
        } else if leaf.starts_with("shadow/") {
            if let Ok(x) = v1::Control::decode_bytes(&m.data)
                && let Some(i) = find(&mut out, x.episode)
                && let Some(&lambda) = x.lambda.first()
            {
                out[i]
                    .shadow
                    .entry(x.controller)
                    .or_default()
                    .entry(x.step)
                    .or_insert(lambda);
            }
        } else if leaf == "outcome" {
            let Ok(x) = v1::Outcome::decode_bytes(&m.data) else {
                skip("undecodable outcome");
                continue;
            };
            if let Some(i) = find(&mut out, x.episode) {
                out[i].outcome = Some(x);
            }
        }
    }
    if out.is_empty() {
        bail!("the recording has no episode spec");
    }
    Ok(RecordedRun {
        episodes: out,
        ignored,
    })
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
    /// Recorded messages the protocol's rules left out, by what they were (see
    /// [`RecordedRun::ignored`]; replay adds the measurements its controller session refused,
    /// as `refused measurement: <reason>`).
    pub ignored: BTreeMap<String, u64>,
}

impl Comparison {
    /// `"; left out by the protocol's rules: 2 unserved spec, 1 undecodable control"`, or
    /// nothing when nothing was left out.
    pub fn left_out_note(&self) -> String {
        if self.ignored.is_empty() {
            return String::new();
        }
        let parts: Vec<String> = self
            .ignored
            .iter()
            .map(|(what, n)| format!("{n} {what}"))
            .collect();
        format!("; left out by the protocol's rules: {}", parts.join(", "))
    }
}

/// Replays every episode through the policy named `policy` (default: the recorded controller's
/// id parsed as a policy name), built by `build` (e.g. the policy registry), and compares
/// controls: equal bits when `tolerance` is 0, else `|diff| <= tolerance`. The measurements reach the policy through a
/// [`ControllerSession`], so it sees what a live controller would have served.
pub fn replay(
    rec: &Recording,
    policy: Option<&str>,
    build: BuildPolicy<'_>,
    tolerance: f64,
) -> Result<Comparison> {
    let mut compared = 0;
    let RecordedRun {
        episodes: eps,
        mut ignored,
    } = read_run(rec)?;
    let at = |ep: &RecordedEpisode, k: u64| {
        format!("run {} episode {} step {k}", ep.run, ep.spec.episode)
    };
    for ep in &eps {
        let Some(first) = ep.accepted_control(0) else {
            bail!(
                "episode {} of run {} has no accepted control to compare",
                ep.spec.episode,
                ep.run
            )
        };
        let cfg = policy.unwrap_or(&first.controller);
        let mut p = build(cfg).map_err(|e| {
            ReplayError::Record(format!(
                "recorded controller {cfg:?} is not a policy name; give --policy ({e})"
            ))
        })?;
        let mut session = ControllerSession::new(&first.controller, &ep.run, Role::Active);
        match session.on_spec(&ep.spec_bytes) {
            SpecEvent::Prepare(prepared) => {
                policies::check_controls(p.as_ref(), &prepared.spec)?;
                p.reset(&prepared.spec)?;
                session.prepared(prepared.digest);
            }
            SpecEvent::Refused(why, detail) => bail!(
                "run {} episode {}: the recorded spec is refused ({}): {detail}",
                ep.run,
                ep.spec.episode,
                why.name()
            ),
            other => bail!(
                "run {} episode {}: the recorded spec was not taken ({other:?})",
                ep.run,
                ep.spec.episode
            ),
        }
        for (&k, m) in &ep.measurements {
            let serve = match session.on_decoded(m) {
                MeasurementEvent::Serve(serve) => serve,
                MeasurementEvent::Refused(why) => {
                    *ignored
                        .entry(format!("refused measurement: {}", why.name()))
                        .or_default() += 1;
                    continue;
                }
                MeasurementEvent::Behind => {
                    bail!("{}: the measurements before it are not recorded", at(ep, k))
                }
                MeasurementEvent::NeedSpec => {
                    bail!("{}: the measurement names a spec not recorded", at(ep, k))
                }
            };
            let got = p.act_controls(&Observation {
                step: serve.step,
                dr: &serve.dr,
                applied: serve.applied,
            })?;
            session.acted(Some(got));
            let Some(rec_ctrl) = ep.accepted_control(k) else {
                continue;
            };
            compared += 1;
            let same = |g: f64, w: f64| {
                if tolerance == 0.0 {
                    g.to_bits() == w.to_bits()
                } else {
                    (g - w).abs() <= tolerance
                }
            };
            let want = &rec_ctrl.lambda;
            // The first control that differs (or that one side lacks).
            let first_diff =
                (0..got.len().max(want.len())).find(|&j| match (got.get(j), want.get(j)) {
                    (Some(g), Some(w)) => !same(*g, *w),
                    _ => true,
                });
            if let Some(j) = first_diff {
                let what = if want.len() > 1 || j > 0 {
                    format!("control {} of {cfg}", j + 1)
                } else {
                    format!("control of {cfg}")
                };
                return Ok(Comparison {
                    episodes: eps.len(),
                    compared,
                    divergence: Some(Divergence {
                        run: ep.run.clone(),
                        episode: ep.spec.episode,
                        step: k,
                        what,
                        recorded: want.get(j).copied().unwrap_or(f64::NAN),
                        computed: got.get(j).copied().unwrap_or(f64::NAN),
                    }),
                    ignored,
                });
            }
        }
    }
    Ok(Comparison {
        episodes: eps.len(),
        compared,
        divergence: None,
        ignored,
    })
}

/// Re-simulates every episode from its spec and seed under the recorded applied controls and
/// compares each measurement's record increments bit for bit (and the truth's fidelity).
pub fn resim(rec: &Recording) -> Result<Comparison> {
    let mut compared = 0;
    let RecordedRun {
        episodes: eps,
        ignored,
    } = read_run(rec)?;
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
            let lambda = ep.applied(k).ok_or_else(|| {
                ReplayError::Record(format!(
                    "episode {} step {k}: applied control unknown (no truth channel)",
                    ep.spec.episode
                ))
            })?;
            let Some(dr) = sim.advance_controls(&lambda)? else {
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
                        ignored,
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
                        ignored,
                    });
                }
            }
        }
    }
    Ok(Comparison {
        episodes: eps.len(),
        compared,
        divergence: None,
        ignored,
    })
}
