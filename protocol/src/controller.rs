//! The controller's side of a run: which spec it serves, which measurements it believes, its
//! role.

use crate::digest::spec_digest;
use messages::convert::episode_from_wire;
use messages::keys::valid_chunk;
use messages::{Wire, v1};
use physics::{BadControl, Controls, EpisodeSpec, Simulator};
use std::collections::{BTreeMap, VecDeque};

/// How many specs a controller keeps for episodes it has not started (a hostile peer cannot
/// grow this).
const MAX_CANDIDATES: usize = 8;

/// Why a controller refused a spec or a measurement. Refused input changes nothing: it is
/// logged and counted in the node's report.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum InputRejection {
    /// Not a decodable `EpisodeSpec` / `Measurement` / `History`.
    Malformed,
    /// A spec that fails validation (model parameters, state, bounds, dimensions).
    InvalidSpec,
    /// Another spec for the episode in progress.
    ConflictingSpec,
    /// A measurement of the episode in progress that names another spec digest.
    WrongSpec,
    /// A measurement for a step already served.
    StaleStep,
    /// `dr` does not have one value per measured channel, or `applied` one per control.
    Arity,
    /// A NaN or infinite `dr`, `t` or `applied`.
    NonFinite,
    /// `applied` outside the spec's control bounds.
    OutOfBounds,
    /// `active` is not a valid controller id.
    InvalidActive,
}

impl InputRejection {
    /// Stable name used in logs and reports.
    pub fn name(self) -> &'static str {
        match self {
            InputRejection::Malformed => "malformed",
            InputRejection::InvalidSpec => "invalid-spec",
            InputRejection::ConflictingSpec => "conflicting-spec",
            InputRejection::WrongSpec => "wrong-spec",
            InputRejection::StaleStep => "stale-step",
            InputRejection::Arity => "arity",
            InputRejection::NonFinite => "non-finite",
            InputRejection::OutOfBounds => "out-of-bounds",
            InputRejection::InvalidActive => "invalid-active",
        }
    }
}

/// A controller's role for one step, as the simulator's measurement states it.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Role {
    /// Publishes on the run's control key.
    Active,
    /// Publishes on its shadow key.
    Standby,
}

/// A spec the policy should be reset with.
#[derive(Clone, Debug, PartialEq)]
pub struct Prepared {
    /// The spec.
    pub spec: EpisodeSpec,
    /// Its digest.
    pub digest: u64,
}

/// What a spec payload meant to the controller.
#[derive(Clone, Debug, PartialEq)]
pub enum SpecEvent {
    /// Another run's, or a copy of one already known.
    Ignored,
    /// Refused whole, with the reason and a detail for the log.
    Refused(InputRejection, String),
    /// Nothing is being served: reset the policy with it and announce readiness
    /// ([`ControllerSession::status`]).
    Prepare(Box<Prepared>),
    /// Kept for later: an episode is in progress.
    Kept,
}

/// A measurement to feed to the policy.
#[derive(Clone, Debug, PartialEq)]
pub struct StepToServe {
    /// Reset the policy with this spec first (the measurement chose it).
    pub reset: Option<Prepared>,
    /// The episode.
    pub episode: u64,
    /// The step.
    pub step: u64,
    /// The record increments.
    pub dr: Vec<f64>,
    /// The controls held over the interval, as the simulator applied them.
    pub applied: Controls,
    /// Publish on the control key (active) or the shadow key.
    pub role: Role,
    /// The role differs from the previous step's.
    pub role_changed: bool,
    /// The episode's last step.
    pub last: bool,
}

/// What a measurement meant to the controller.
#[derive(Clone, Debug, PartialEq)]
pub enum MeasurementEvent {
    /// Refused and counted.
    Refused(InputRejection),
    /// It is ahead of the next expected step: fetch the history.
    Behind,
    /// It names an episode or spec this controller has not seen: fetch the spec.
    NeedSpec,
    /// Feed it to the policy.
    Serve(Box<StepToServe>),
}

#[derive(Clone, Debug)]
struct Served {
    spec: EpisodeSpec,
    digest: u64,
    channels: usize,
    next_step: u64,
    own_last: Controls,
}

#[derive(Clone, Debug)]
struct Candidate {
    spec: EpisodeSpec,
    digest: u64,
    channels: usize,
}

/// One run as a controller keeps it. A spec is only a candidate until a measurement of the
/// simulator names it (by episode and digest); a spec that fails validation is refused whole;
/// once an episode is in progress, other specs for it are refused and specs for other episodes
/// wait. Every measurement is checked before it reaches the policy.
#[derive(Debug)]
pub struct ControllerSession {
    id: String,
    run: String,
    default_role: Role,
    role: Option<Role>,
    served: Option<Served>,
    candidates: VecDeque<Candidate>,
    prepared: Option<u64>,
    refused: BTreeMap<InputRejection, u64>,
}

impl ControllerSession {
    /// Controller `id` of run `run`; `default_role` applies to measurements that name no
    /// active controller (bridges that predate `Measurement.active`).
    pub fn new(id: &str, run: &str, default_role: Role) -> Self {
        Self {
            id: id.to_string(),
            run: run.to_string(),
            default_role,
            role: None,
            served: None,
            candidates: VecDeque::new(),
            prepared: None,
            refused: BTreeMap::new(),
        }
    }

    /// Counts of refused input by reason.
    pub fn refused(&self) -> &BTreeMap<InputRejection, u64> {
        &self.refused
    }

    /// Whether this controller knows no spec at all (then it should poll the spec queryable).
    pub fn knows_no_spec(&self) -> bool {
        self.served.is_none() && self.candidates.is_empty()
    }

    /// Whether an episode is in progress (started and not finished).
    pub fn in_progress(&self) -> bool {
        self.served
            .as_ref()
            .is_some_and(|s| s.next_step < s.spec.steps as u64)
    }

    /// The role of the last measurement served (before any: the default role).
    pub fn role(&self) -> Role {
        self.role.unwrap_or(self.default_role)
    }

    fn refuse(&mut self, why: InputRejection) -> InputRejection {
        *self.refused.entry(why).or_default() += 1;
        why
    }

    /// Handles an `EpisodeSpec` payload (a put or a query reply).
    pub fn on_spec(&mut self, payload: &[u8]) -> SpecEvent {
        let wire = match v1::EpisodeSpec::decode_bytes(payload) {
            Ok(w) => w,
            Err(e) => {
                let why = self.refuse(InputRejection::Malformed);
                return SpecEvent::Refused(why, e.to_string());
            }
        };
        if wire.run != self.run {
            return SpecEvent::Ignored;
        }
        let digest = spec_digest(payload);
        if self.served.as_ref().is_some_and(|s| s.digest == digest) {
            return SpecEvent::Ignored;
        }
        if let Some(c) = self.candidates.iter().find(|c| c.digest == digest) {
            // A repeat of a kept spec: prepare it now if nothing is being served and the policy
            // is prepared for another one (the simulator re-announces until it is ready).
            return if self.in_progress() || self.prepared == Some(digest) {
                SpecEvent::Ignored
            } else {
                SpecEvent::Prepare(Box::new(Prepared {
                    spec: c.spec.clone(),
                    digest,
                }))
            };
        }
        let (spec, channels) = match validate(&wire) {
            Ok(v) => v,
            Err(reason) => {
                let why = self.refuse(InputRejection::InvalidSpec);
                return SpecEvent::Refused(why, reason);
            }
        };
        if self.in_progress()
            && self
                .served
                .as_ref()
                .is_some_and(|s| s.spec.episode == spec.episode)
        {
            let why = self.refuse(InputRejection::ConflictingSpec);
            return SpecEvent::Refused(
                why,
                format!("a second spec for episode {}, in progress", spec.episode),
            );
        }
        self.candidates.push_back(Candidate {
            spec: spec.clone(),
            digest,
            channels,
        });
        while self.candidates.len() > MAX_CANDIDATES {
            self.candidates.pop_front();
        }
        if self.in_progress() {
            SpecEvent::Kept
        } else {
            SpecEvent::Prepare(Box::new(Prepared { spec, digest }))
        }
    }

    /// The policy was reset with the spec of `digest` (after [`SpecEvent::Prepare`] or a
    /// [`StepToServe::reset`]).
    pub fn prepared(&mut self, digest: u64) {
        self.prepared = Some(digest);
    }

    /// The policy cannot serve the spec of `digest`: forget it.
    pub fn unservable(&mut self, digest: u64) {
        self.candidates.retain(|c| c.digest != digest);
        if self.prepared == Some(digest) {
            self.prepared = None;
        }
    }

    /// The status to announce: ready for the prepared spec (or the episode in progress).
    pub fn status(&self, policy: &str) -> Option<v1::ControllerStatus> {
        let digest = self.prepared?;
        let (episode, step) = match &self.served {
            Some(s) if s.digest == digest => (s.spec.episode, s.next_step),
            _ => (
                self.candidates
                    .iter()
                    .find(|c| c.digest == digest)?
                    .spec
                    .episode,
                0,
            ),
        };
        Some(v1::ControllerStatus {
            id: self.id.clone(),
            policy: policy.to_string(),
            run: self.run.clone(),
            active: self.role() == Role::Active,
            episode,
            step,
            spec_digest: digest,
        })
    }

    /// Handles a `Measurement` payload.
    pub fn on_measurement(&mut self, payload: &[u8]) -> MeasurementEvent {
        match v1::Measurement::decode_bytes(payload) {
            Ok(m) => self.on_decoded(&m),
            Err(_) => MeasurementEvent::Refused(self.refuse(InputRejection::Malformed)),
        }
    }

    /// Handles a decoded measurement (from a put or from the history).
    pub fn on_decoded(&mut self, m: &v1::Measurement) -> MeasurementEvent {
        let current = self
            .served
            .as_ref()
            .is_some_and(|s| s.spec.episode == m.episode);
        let (spec, channels) = if current {
            let s = self.served.as_ref().expect("checked above");
            if m.spec_digest != 0 && m.spec_digest != s.digest {
                return MeasurementEvent::Refused(self.refuse(InputRejection::WrongSpec));
            }
            if m.step < s.next_step {
                return MeasurementEvent::Refused(self.refuse(InputRejection::StaleStep));
            }
            if m.step > s.next_step {
                return MeasurementEvent::Behind;
            }
            (&s.spec, s.channels)
        } else {
            let Some(c) = self.candidate_for(m) else {
                return MeasurementEvent::NeedSpec;
            };
            if m.step > 0 {
                return MeasurementEvent::Behind;
            }
            (&c.spec, c.channels)
        };
        let applied = match check_values(m, spec, channels) {
            Ok(applied) => applied,
            Err(why) => return MeasurementEvent::Refused(self.refuse(why)),
        };
        if !m.active.is_empty() && !valid_chunk(&m.active) {
            return MeasurementEvent::Refused(self.refuse(InputRejection::InvalidActive));
        }
        let mut reset = None;
        if !current {
            let c = self.candidate_for(m).cloned().expect("found above");
            self.candidates.retain(|k| k.digest != c.digest);
            if self.prepared != Some(c.digest) {
                reset = Some(Prepared {
                    spec: c.spec.clone(),
                    digest: c.digest,
                });
            }
            self.served = Some(Served {
                own_last: c.spec.initial_controls(),
                spec: c.spec,
                digest: c.digest,
                channels: c.channels,
                next_step: 0,
            });
        }
        let role = if m.active.is_empty() {
            self.default_role
        } else if m.active == self.id {
            Role::Active
        } else {
            Role::Standby
        };
        let role_changed = self.role.is_some_and(|r| r != role);
        self.role = Some(role);
        let s = self.served.as_mut().expect("set above");
        s.next_step += 1;
        StepToServe {
            reset,
            episode: m.episode,
            step: m.step,
            dr: m.dr.clone(),
            applied: applied.unwrap_or(s.own_last),
            role,
            role_changed,
            last: s.next_step >= s.spec.steps as u64,
        }
        .into()
    }

    /// The policy answered the step just served with `lambda` (`None`: it failed).
    pub fn acted(&mut self, lambda: Option<Controls>) {
        if let (Some(s), Some(l)) = (self.served.as_mut(), lambda) {
            s.own_last = l;
        }
    }

    /// The episode in progress and its next step, if any.
    pub fn position(&self) -> Option<(u64, u64)> {
        self.served.as_ref().map(|s| (s.spec.episode, s.next_step))
    }

    fn candidate_for(&self, m: &v1::Measurement) -> Option<&Candidate> {
        self.candidates.iter().rev().find(|c| {
            c.spec.episode == m.episode && (m.spec_digest == 0 || c.digest == m.spec_digest)
        })
    }
}

impl From<StepToServe> for MeasurementEvent {
    fn from(s: StepToServe) -> Self {
        MeasurementEvent::Serve(Box::new(s))
    }
}

/// The spec `payload` carries, if it is a well-formed, valid spec of run `run`: the checks
/// [`ControllerSession::on_spec`] makes before it keeps a spec, without any session state.
pub fn valid_spec(payload: &[u8], run: &str) -> Option<EpisodeSpec> {
    let wire = v1::EpisodeSpec::decode_bytes(payload).ok()?;
    if wire.run != run {
        return None;
    }
    validate(&wire).ok().map(|(spec, _)| spec)
}

/// Validates a wire spec whole: conversion, physics checks, model build, state dimensions.
fn validate(wire: &v1::EpisodeSpec) -> Result<(EpisodeSpec, usize), String> {
    let spec = episode_from_wire(wire).map_err(|e| e.to_string())?;
    if spec.steps as u64 != u64::from(wire.steps) {
        return Err("steps does not fit".into());
    }
    let sim = Simulator::new(spec.clone()).map_err(|e| e.to_string())?;
    Ok((spec, sim.model().channels().len()))
}

/// Checks a measurement's values against `spec` (`channels` record increments, finite, the
/// applied controls in their bounds) and returns the applied controls it states, if any.
fn check_values(
    m: &v1::Measurement,
    spec: &EpisodeSpec,
    channels: usize,
) -> Result<Option<Controls>, InputRejection> {
    if m.dr.len() != channels {
        return Err(InputRejection::Arity);
    }
    if !m.t.is_finite() || m.dr.iter().any(|x| !x.is_finite()) {
        return Err(InputRejection::NonFinite);
    }
    match m.applied {
        Some(a) => {
            let all = Controls::from_parts(a, &m.more_applied).ok_or(InputRejection::Arity)?;
            spec.check_controls(&all)
                .map(Some)
                .map_err(|why| match why {
                    BadControl::Arity => InputRejection::Arity,
                    BadControl::NonFinite => InputRejection::NonFinite,
                    BadControl::OutOfBounds => InputRejection::OutOfBounds,
                })
        }
        None if !m.more_applied.is_empty() => Err(InputRejection::Arity),
        None => Ok(None),
    }
}
