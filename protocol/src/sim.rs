//! The simulator's side of a run: spec, readiness, authority, validation, fallback, tallies.

use crate::digest::spec_digest;
use crate::rejection::Rejection;
use crate::rules::control_value;
use messages::keys::valid_chunk;
use messages::{Wire, v1};
use physics::{Controls, EpisodeSpec};
use std::collections::{BTreeMap, BTreeSet, VecDeque};

/// What a missing control becomes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum FallbackRule {
    /// Keep the last applied control.
    Hold,
    /// Apply 0, clipped to the bounds.
    Zero,
}

/// What a controller status meant to the simulator.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum StatusEvent {
    /// Not a `ControllerStatus`.
    Malformed,
    /// Another run or another episode, or no episode is being announced: nothing to do.
    Ignored,
    /// Ready for a spec of this episode other than the simulator's (a spec from another
    /// sender reached it): it is not counted as ready.
    WrongSpec {
        /// The controller.
        id: String,
    },
    /// Ready for this episode's spec.
    Ready {
        /// The controller.
        id: String,
        /// It became the active controller (none was set and it said it is active).
        became_active: bool,
    },
}

/// What a control message meant to the simulator.
#[derive(Clone, Debug, PartialEq)]
pub enum ControlEvent {
    /// The awaited control: hold `lambda` over the next interval.
    Accepted {
        /// Its step.
        step: u64,
        /// The values, one per control Hamiltonian.
        lambda: Controls,
        /// Its sender.
        controller: String,
    },
    /// Realtime: a valid control of an earlier, unanswered step, applied from now on.
    Late {
        /// Its step.
        step: u64,
        /// The values, one per control Hamiltonian.
        lambda: Controls,
    },
    /// Rejected and counted.
    Rejected(Rejection),
    /// Before the episode started or after it ended: a leftover, ignored and not counted.
    OutsideEpisode,
}

/// The episode being served.
#[derive(Debug)]
struct Episode {
    spec: EpisodeSpec,
    wire: Vec<u8>,
    digest: u64,
    /// Controllers ready for this spec, in the order they said so.
    ready: Vec<String>,
    /// Controllers that said they served this episode's last step (a status with
    /// `step = steps`).
    served_all: BTreeSet<String>,
    /// Controllers that were ready for the previous episode (they are alive and will be ready
    /// for this one in a moment).
    previous: Vec<String>,
    started: bool,
    finished: bool,
    /// Measurements published (the next step's index).
    published: u64,
    /// The step whose control is awaited, and whether it has been answered.
    awaited: Option<(u64, bool)>,
    last_answered: Option<u64>,
    /// Recently accepted controls by step: (value, sender), to tell repeats from conflicts.
    accepted: VecDeque<(u64, Controls, String)>,
    /// Who is active from which step on.
    roles: Vec<(u64, String)>,
    held: Controls,
    rejections: BTreeMap<Rejection, u32>,
    late: u32,
    missing: u32,
}

impl Episode {
    fn active_for(&self, step: u64) -> Option<&str> {
        self.roles
            .iter()
            .rev()
            .find(|(from, _)| *from <= step)
            .map(|(_, id)| id.as_str())
    }

    fn reject(&mut self, why: Rejection) -> ControlEvent {
        *self.rejections.entry(why).or_default() += 1;
        ControlEvent::Rejected(why)
    }
}

/// One run as its simulator (or a lab bridge) keeps it. The simulator is the one authority of
/// the run: it decides which episode is current (its spec, bound by digest to every
/// measurement) and which controller is active (named in every measurement; a swap is a
/// request it answers with the step where the change takes effect).
#[derive(Debug)]
pub struct SimSession {
    run: String,
    fallback: FallbackRule,
    realtime: bool,
    active: Option<String>,
    pending: Option<String>,
    /// The active controller last announced on the `active` key.
    announced: Option<String>,
    /// Every controller that was ever ready in this run (a swap to one that is not ready yet
    /// is worth asking again).
    seen: BTreeSet<String>,
    /// Every controller that put a status naming this run, for any episode (one that lags
    /// behind is never ready in time, and still has to finish).
    heard: BTreeSet<String>,
    episode: Option<Episode>,
}

impl SimSession {
    /// A run named `run`, with `active` as its active controller at start (`None`: the first
    /// controller that says it is ready and active).
    pub fn new(run: &str, active: Option<String>, fallback: FallbackRule, realtime: bool) -> Self {
        Self {
            run: run.to_string(),
            fallback,
            realtime,
            active,
            pending: None,
            announced: None,
            seen: BTreeSet::new(),
            heard: BTreeSet::new(),
            episode: None,
        }
    }

    /// Begins announcing an episode: `wire` is the encoded `EpisodeSpec` that will be published
    /// (its digest binds the measurements and readiness), `spec` its physics form. A swap
    /// requested after the previous episode's last measurement takes effect here.
    pub fn begin(&mut self, spec: EpisodeSpec, wire: Vec<u8>) {
        if let Some(next) = self.pending.take() {
            self.active = Some(next);
        }
        let previous = self.episode.take().map(|e| e.ready).unwrap_or_default();
        self.episode = Some(Episode {
            previous,
            held: spec.initial_controls(),
            digest: spec_digest(&wire),
            spec,
            wire,
            ready: Vec::new(),
            served_all: BTreeSet::new(),
            started: false,
            finished: false,
            published: 0,
            awaited: None,
            last_answered: None,
            accepted: VecDeque::new(),
            roles: Vec::new(),
            rejections: BTreeMap::new(),
            late: 0,
            missing: 0,
        });
    }

    /// The encoded spec being served (empty before the first episode).
    pub fn spec_bytes(&self) -> &[u8] {
        self.episode.as_ref().map_or(&[], |e| &e.wire)
    }

    /// The spec being served.
    pub fn spec(&self) -> Option<&EpisodeSpec> {
        self.episode.as_ref().map(|e| &e.spec)
    }

    /// The digest of the spec being served.
    pub fn digest(&self) -> Option<u64> {
        self.episode.as_ref().map(|e| e.digest)
    }

    /// The active controller.
    pub fn active(&self) -> Option<&str> {
        self.active.as_deref()
    }

    /// Handles a `ControllerStatus` payload.
    pub fn on_status(&mut self, payload: &[u8]) -> StatusEvent {
        let Ok(st) = v1::ControllerStatus::decode_bytes(payload) else {
            return StatusEvent::Malformed;
        };
        if st.run == self.run && valid_chunk(&st.id) {
            self.heard.insert(st.id.clone());
        }
        let Some(ep) = self.episode.as_mut() else {
            return StatusEvent::Ignored;
        };
        if st.run != self.run || st.episode != ep.spec.episode || !valid_chunk(&st.id) {
            return StatusEvent::Ignored;
        }
        if st.spec_digest != ep.digest {
            return StatusEvent::WrongSpec { id: st.id };
        }
        if !ep.ready.contains(&st.id) {
            ep.ready.push(st.id.clone());
        }
        if st.step >= ep.spec.steps as u64 {
            ep.served_all.insert(st.id.clone());
        }
        self.seen.insert(st.id.clone());
        let became_active = self.active.is_none() && st.active && !ep.started;
        if became_active {
            self.active = Some(st.id.clone());
        }
        StatusEvent::Ready {
            id: st.id,
            became_active,
        }
    }

    /// The controllers that put a status for this run (standbys included) and have not yet
    /// said they served this episode's last step. After a run's last episode the node waits for
    /// this to empty before it closes its session: a standby that lags behind the active
    /// controller still has measurements in flight, and they would be lost with the links.
    pub fn yet_to_finish(&self) -> Vec<String> {
        self.episode.as_ref().map_or_else(Vec::new, |ep| {
            self.heard
                .iter()
                .filter(|id| !ep.served_all.contains(*id))
                .cloned()
                .collect()
        })
    }

    /// Whether the episode can start: the active controller is ready for its spec.
    pub fn can_start(&self) -> bool {
        match (&self.episode, &self.active) {
            (Some(ep), Some(a)) => !ep.started && ep.ready.contains(a),
            _ => false,
        }
    }

    /// When the active controller is not ready but another one is (it died, or it was never
    /// there): makes the first ready controller active and returns it. The node calls this
    /// after a grace period, so a run is never stranded on a controller that went away.
    pub fn hand_over(&mut self) -> Option<String> {
        let ep = self.episode.as_ref()?;
        if ep.started || self.can_start() {
            return None;
        }
        let first = ep.ready.first()?.clone();
        self.active = Some(first.clone());
        Some(first)
    }

    /// Starts the episode (after [`SimSession::can_start`]).
    pub fn start(&mut self) {
        if let Some(ep) = self.episode.as_mut() {
            ep.started = true;
            if let Some(a) = &self.active {
                ep.roles.push((0, a.clone()));
            }
        }
    }

    /// The Measurement of interval `step` (to be published next): it names the controller
    /// whose control `step` is accepted and the spec's digest. A pending swap takes effect
    /// here. Every change of the active controller (a swap, one before the episode, the first
    /// ready controller, a hand-over) is announced where it takes effect: the `Active` message
    /// is returned with the measurement.
    pub fn measurement(
        &mut self,
        step: u64,
        t: f64,
        dr: Vec<f64>,
        applied: Controls,
    ) -> (v1::Measurement, Option<v1::Active>) {
        let mut announce = None;
        if let Some(next) = self.pending.take() {
            if let Some(ep) = self.episode.as_mut() {
                ep.roles.push((step, next.clone()));
            }
            self.active = Some(next);
        }
        if let (Some(ep), Some(active)) = (&self.episode, &self.active)
            && self.announced.as_ref() != Some(active)
        {
            announce = Some(v1::Active {
                controller: active.clone(),
                episode: ep.spec.episode,
                step,
            });
            self.announced = Some(active.clone());
        }
        let (episode, digest) = match self.episode.as_mut() {
            Some(ep) => {
                ep.published = step + 1;
                ep.awaited = Some((step, false));
                (ep.spec.episode, ep.digest)
            }
            None => (0, 0),
        };
        let m = v1::Measurement {
            episode,
            step,
            t,
            dr,
            applied: Some(applied.first()),
            more_applied: applied[1..].to_vec(),
            active: self.active.clone().unwrap_or_default(),
            spec_digest: digest,
        };
        (m, announce)
    }

    /// Handles a `Control` payload against the awaited step.
    pub fn on_control(&mut self, payload: &[u8]) -> ControlEvent {
        let realtime = self.realtime;
        let Some(ep) = self.episode.as_mut() else {
            return ControlEvent::OutsideEpisode;
        };
        let Some((awaited, answered)) = ep.awaited.filter(|_| ep.started && !ep.finished) else {
            return ControlEvent::OutsideEpisode;
        };
        let Ok(c) = v1::Control::decode_bytes(payload) else {
            return ep.reject(Rejection::Malformed);
        };
        if ep.active_for(c.step.min(awaited)) != Some(c.controller.as_str()) {
            return ep.reject(Rejection::InactiveController);
        }
        if c.episode != ep.spec.episode {
            return ep.reject(Rejection::WrongEpisode);
        }
        let value = || control_value(&ep.spec, &c.lambda);
        if c.step > awaited {
            return ep.reject(Rejection::FutureStep);
        }
        let earlier = c.step < awaited || answered;
        if earlier {
            if let Some((_, first, _)) = ep
                .accepted
                .iter()
                .find(|(s, _, id)| *s == c.step && *id == c.controller)
            {
                let same = c.lambda.as_slice() == &first[..];
                return ep.reject(if same {
                    Rejection::RepeatedStep
                } else {
                    Rejection::Conflicting
                });
            }
            let unanswered = ep.last_answered.is_none_or(|a| c.step > a);
            if !(realtime && unanswered && c.step < awaited) {
                return ep.reject(Rejection::RepeatedStep);
            }
            return match value() {
                Ok(lambda) => {
                    ep.held = lambda;
                    ep.last_answered = Some(c.step);
                    ep.late += 1;
                    ep.accepted.push_back((c.step, lambda, c.controller));
                    trim(&mut ep.accepted);
                    ControlEvent::Late {
                        step: c.step,
                        lambda,
                    }
                }
                Err(why) => ep.reject(why),
            };
        }
        match value() {
            Ok(lambda) => {
                ep.held = lambda;
                ep.last_answered = Some(awaited);
                ep.awaited = Some((awaited, true));
                ep.accepted
                    .push_back((awaited, lambda, c.controller.clone()));
                trim(&mut ep.accepted);
                ControlEvent::Accepted {
                    step: awaited,
                    lambda,
                    controller: c.controller,
                }
            }
            Err(why) => ep.reject(why),
        }
    }

    /// Whether the awaited step has its control.
    pub fn answered(&self) -> bool {
        self.episode
            .as_ref()
            .and_then(|e| e.awaited)
            .is_some_and(|(_, a)| a)
    }

    /// No control came in time for the awaited step: counts it missing and returns the
    /// fallback now held (every control 0, clipped to its bounds, under the zero rule).
    pub fn missing(&mut self) -> Controls {
        let fallback = self.fallback;
        let Some(ep) = self.episode.as_mut() else {
            return Controls::one(0.0);
        };
        ep.missing += 1;
        if fallback == FallbackRule::Zero {
            ep.held = ep
                .spec
                .clip_controls(Controls::splat(0.0, ep.spec.controls()));
        }
        ep.held
    }

    /// The controls held over the next interval.
    pub fn held(&self) -> Controls {
        self.episode.as_ref().map_or(Controls::one(0.0), |e| e.held)
    }

    /// Handles a `SwapRequest` payload and returns the reply. A swap is accepted only to a
    /// controller ready for the current episode's spec (or, before the episode starts, one that
    /// was ready for the previous episode); it takes effect at the next measurement (or at step
    /// 0 when the episode has not started).
    pub fn on_swap(&mut self, payload: &[u8]) -> v1::SwapReply {
        let refuse = |reason: String, active: Option<&String>| v1::SwapReply {
            accepted: false,
            reason,
            active: active.cloned().unwrap_or_default(),
            ..Default::default()
        };
        let Ok(req) = v1::SwapRequest::decode_bytes(payload) else {
            return refuse("malformed swap request".into(), self.active.as_ref());
        };
        if !valid_chunk(&req.controller) {
            return refuse(
                format!("invalid controller id {:?}", req.controller),
                self.active.as_ref(),
            );
        }
        let Some(ep) = self.episode.as_ref() else {
            return refuse(
                "no episode is being served yet".into(),
                self.active.as_ref(),
            );
        };
        let ready = ep.ready.contains(&req.controller);
        // Between the announcement of a spec and its start, a controller that served the
        // previous episode is taken at its word: the episode starts when it is ready (or, if it
        // never is, the run is handed to a ready one).
        let about_to_be = !ep.started && ep.previous.contains(&req.controller);
        if !ready && !about_to_be {
            return v1::SwapReply {
                not_ready: self.seen.contains(&req.controller),
                ..refuse(
                    format!(
                        "controller {:?} is not ready for episode {} of run {} (it must be running and have announced itself ready for this spec)",
                        req.controller, ep.spec.episode, self.run
                    ),
                    self.active.as_ref(),
                )
            };
        }
        let (episode, step) = if !ep.started {
            self.active = Some(req.controller.clone());
            self.pending = None;
            (ep.spec.episode, 0)
        } else if ep.published >= ep.spec.steps as u64 {
            self.pending = Some(req.controller.clone());
            (ep.spec.episode + 1, 0)
        } else {
            let already = self.pending.is_none() && self.active.as_ref() == Some(&req.controller);
            self.pending = (!already).then(|| req.controller.clone());
            (ep.spec.episode, ep.published)
        };
        v1::SwapReply {
            accepted: true,
            reason: String::new(),
            not_ready: false,
            active: req.controller,
            episode,
            step,
        }
    }

    /// Ends the episode: its Outcome, given the final numbers of the true state.
    pub fn finish(&mut self, final_fidelity: f64, final_energy: f64) -> v1::Outcome {
        let Some(ep) = self.episode.as_mut() else {
            return v1::Outcome::default();
        };
        ep.finished = true;
        v1::Outcome {
            episode: ep.spec.episode,
            steps: ep.spec.steps as u32,
            final_fidelity,
            final_energy,
            late: ep.late,
            missing: ep.missing,
            rejected: ep.rejections.values().sum(),
            rejections: ep
                .rejections
                .iter()
                .map(|(r, n)| v1::Rejection {
                    reason: r.name().into(),
                    count: *n,
                })
                .collect(),
        }
    }
}

/// Keeps the last few accepted controls (enough to tell a repeat from a conflict).
/// How many accepted controls a session remembers to tell a repeat from a conflict: a second
/// sender under one id that lags further behind is counted as `repeated-step`.
pub const ACCEPTED_KEPT: usize = 1024;

fn trim(accepted: &mut VecDeque<(u64, Controls, String)>) {
    while accepted.len() > ACCEPTED_KEPT {
        accepted.pop_front();
    }
}
