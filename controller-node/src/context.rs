//! What the controller does with each spec and measurement, through its
//! [`protocol::ControllerSession`]: reset the policy and announce readiness on a spec, act on
//! a measurement and publish the control on the key of the role the simulator gave it.

use crate::config::{ControllerConfig, NodeError, NodeReport};
use crate::outlets::Outlets;
use messages::{Wire, v1};
use physics::Controls;
use policies::{Observation, Policy};
use prost::Message;
use protocol::{ControllerSession, MeasurementEvent, Role, SpecEvent, StepToServe};
use recordings::OwnLog;
use std::sync::mpsc::Sender;
use std::time::Instant;
use zenoh::Session;

/// The node's mutable state, behind one lock shared by the callbacks and the main loop.
pub(crate) struct State {
    /// The policy served.
    pub(crate) policy: Box<dyn Policy>,
    /// The protocol session.
    pub(crate) session: ControllerSession,
    /// What the node did so far.
    pub(crate) report: NodeReport,
    /// When the last message from a simulator was used.
    pub(crate) last_activity: Instant,
    /// A measurement skipped steps: fetch the history.
    pub(crate) behind: bool,
    /// A measurement named an episode or spec this node has not seen: fetch the spec.
    pub(crate) need_spec: bool,
}

impl State {
    /// The state of a node configured by `cfg`, serving `policy`.
    pub(crate) fn new(cfg: &ControllerConfig, policy: Box<dyn Policy>) -> Self {
        let default_role = if cfg.shadow {
            Role::Standby
        } else {
            Role::Active
        };
        Self {
            policy,
            session: ControllerSession::new(&cfg.id, cfg.keys.run(), default_role),
            report: NodeReport::default(),
            last_activity: Instant::now(),
            behind: false,
            need_spec: false,
        }
    }

    /// Counts an input refused for `reason`.
    fn refused(&mut self, reason: &str) {
        *self.report.refused.entry(reason.into()).or_default() += 1;
    }
}

/// Why the node's main loop wakes up.
pub(crate) enum Wake {
    /// The episodes asked for are done.
    Done,
    /// A measurement skipped steps: fetch the history.
    Behind,
}

/// What the callbacks share besides the state: the publishers, the own log, the wake-ups.
pub(crate) struct Context {
    outlets: Outlets,
    id: String,
    log: OwnLog,
    target: Option<u64>,
    tx: Sender<Wake>,
}

impl Context {
    /// Declares the node's publishers.
    pub(crate) fn new(
        z: &Session,
        cfg: &ControllerConfig,
        log: OwnLog,
        tx: Sender<Wake>,
    ) -> Result<Self, NodeError> {
        Ok(Self {
            outlets: Outlets::declare(z, &cfg.keys, &cfg.id)?,
            id: cfg.id.clone(),
            log,
            target: cfg.episodes,
            tx,
        })
    }

    /// Handles a measurement sample: records it, decodes it, serves it.
    pub(crate) fn on_measurement_sample(&self, st: &mut State, s: &zenoh::sample::Sample) {
        let received_ns = transport::unix_ns();
        let payload = s.payload().to_bytes();
        let sent_ns = transport::read_timing(s).map_or(received_ns, |t| t.sent_unix_ns);
        self.log.write(
            s.key_expr().as_str(),
            v1::Measurement::FULL_NAME,
            &payload,
            received_ns,
            sent_ns,
        );
        self.on_measurement_bytes(st, &payload);
    }

    /// Decodes and serves a measurement's bytes.
    fn on_measurement_bytes(&self, st: &mut State, payload: &[u8]) {
        match v1::Measurement::decode_bytes(payload) {
            Ok(m) => {
                self.on_measurement(st, &m, true);
            }
            Err(e) => {
                tracing::warn!(error = %e, "malformed measurement refused");
                st.refused("malformed");
                st.report.ignored += 1;
            }
        }
    }

    /// Announces this node's status, if the session has one to announce.
    fn announce(&self, st: &State) {
        let Some(status) = st.session.status(st.policy.name()) else {
            return;
        };
        let status = status.encode_to_vec();
        if let Err(e) = self.outlets.status.put(status.clone()) {
            tracing::error!(error = %e, "cannot publish status");
        }
        self.log.now(
            self.outlets.status.key(),
            v1::ControllerStatus::FULL_NAME,
            &status,
        );
    }

    /// Handles a spec payload (a put or a query reply).
    pub(crate) fn on_spec(&self, st: &mut State, payload: &[u8], topic: &str) {
        self.log.now(topic, v1::EpisodeSpec::FULL_NAME, payload);
        match st.session.on_spec(payload) {
            SpecEvent::Prepare(p) => {
                st.last_activity = Instant::now();
                match policies::check_controls(st.policy.as_ref(), &p.spec)
                    .and_then(|()| st.policy.reset(&p.spec))
                {
                    Ok(()) => {
                        st.session.prepared(p.digest);
                        st.report.prepared += 1;
                        tracing::debug!(
                            episode = p.spec.episode,
                            policy = st.policy.name(),
                            "ready for episode"
                        );
                        self.announce(st);
                    }
                    Err(e) => {
                        tracing::error!(error = %e, episode = p.spec.episode, "policy cannot serve this episode");
                        st.session.unservable(p.digest);
                        st.report.policy_errors += 1;
                    }
                }
            }
            SpecEvent::Refused(why, detail) => {
                tracing::warn!(reason = why.name(), %detail, "spec refused");
                st.refused(why.name());
            }
            SpecEvent::Kept => st.last_activity = Instant::now(),
            SpecEvent::Ignored => {}
        }
    }

    /// Handles a measurement; `publish` is false for the history's older steps. Whether it
    /// was served.
    pub(crate) fn on_measurement(
        &self,
        st: &mut State,
        m: &v1::Measurement,
        publish: bool,
    ) -> bool {
        match st.session.on_decoded(m) {
            MeasurementEvent::Serve(s) => {
                st.last_activity = Instant::now();
                self.serve(st, *s, publish);
                return true;
            }
            MeasurementEvent::Refused(why) => {
                tracing::warn!(
                    reason = why.name(),
                    episode = m.episode,
                    step = m.step,
                    "measurement refused"
                );
                st.refused(why.name());
            }
            MeasurementEvent::Behind => {
                tracing::debug!(step = m.step, "behind; fetching history");
                st.behind = true;
                let _ = self.tx.send(Wake::Behind);
            }
            MeasurementEvent::NeedSpec => {
                tracing::debug!(
                    episode = m.episode,
                    "measurement of an unknown spec; fetching the spec"
                );
                st.need_spec = true;
            }
        }
        st.report.ignored += 1;
        false
    }

    /// Serves one step: resets the policy if the step says so, acts, publishes.
    fn serve(&self, st: &mut State, s: StepToServe, publish: bool) {
        if let Some(p) = &s.reset
            && !self.reset(st, p)
        {
            return;
        }
        if s.role_changed {
            st.report.role_changes += 1;
            tracing::info!(id = %self.id, active = s.role == Role::Active, step = s.step, "role changed");
        }
        self.act(st, &s, publish);
        // After the last step the status says so (`step = steps`): the simulator waits for
        // it from every controller before it ends the run.
        if s.role_changed || s.last {
            self.announce(st);
        }
        if s.last {
            st.report.episodes += 1;
            if self.target.is_some_and(|t| st.report.episodes >= t) {
                let _ = self.tx.send(Wake::Done);
            }
        }
    }

    /// Resets the policy for the simulator's spec of a step; whether it can serve it.
    fn reset(&self, st: &mut State, p: &protocol::Prepared) -> bool {
        match policies::check_controls(st.policy.as_ref(), &p.spec)
            .and_then(|()| st.policy.reset(&p.spec))
        {
            Ok(()) => {
                st.session.prepared(p.digest);
                st.report.prepared += 1;
                true
            }
            Err(e) => {
                tracing::error!(error = %e, "policy cannot serve the simulator's spec");
                st.report.policy_errors += 1;
                st.session.acted(None);
                false
            }
        }
    }

    /// Asks the policy for the step's control and publishes it when `publish`.
    fn act(&self, st: &mut State, s: &StepToServe, publish: bool) {
        let started = Instant::now();
        let result = st.policy.act_controls(&Observation {
            step: s.step,
            dr: &s.dr,
            applied: s.applied,
        });
        let compute_ns = started.elapsed().as_nanos() as u64;
        match result {
            Ok(lambda) => {
                st.session.acted(Some(lambda));
                if publish {
                    self.publish(st, s, lambda, compute_ns);
                } else {
                    st.report.caught_up += 1;
                }
            }
            Err(e) => {
                st.session.acted(None);
                tracing::error!(error = %e, step = s.step, "policy failed; the simulator will apply its fallback");
                st.report.policy_errors += 1;
            }
        }
    }

    /// Publishes a control on the key of the step's role.
    fn publish(&self, st: &mut State, s: &StepToServe, lambda: Controls, compute_ns: u64) {
        let control = v1::Control {
            episode: s.episode,
            step: s.step,
            lambda: lambda.to_vec(),
            controller: self.id.clone(),
        }
        .encode_to_vec();
        let active = s.role == Role::Active;
        let out = if active {
            &self.outlets.control
        } else {
            &self.outlets.shadow
        };
        let sent = transport::unix_ns();
        if let Err(e) = out.put_timed(control.clone(), compute_ns) {
            tracing::error!(error = %e, "cannot publish control");
        }
        self.log
            .write(out.key(), v1::Control::FULL_NAME, &control, sent, sent);
        if active {
            st.report.controls += 1;
        } else {
            st.report.shadow_controls += 1;
        }
        st.report.compute_ns.push(compute_ns);
    }
}
