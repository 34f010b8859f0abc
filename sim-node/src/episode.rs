//! One episode's step loop (lockstep or realtime): integrate an interval, publish the
//! measurement and the truth, take the control back through the session.

use crate::wiring::{History, Inbound, Shared, Wiring, lock, record_control, zerr};
use crate::{ClockMode, Result, SimConfig, SimError};
use messages::{Wire, v1};
use physics::{Controls, Simulator};
use prost::Message;
use protocol::ControlEvent;
use recordings::OwnLog;
use std::sync::mpsc::{Receiver, RecvTimeoutError};
use std::time::Instant;

/// What the loop keeps of an episode.
#[derive(Default)]
pub(crate) struct Trace {
    /// Fidelity after each interval.
    pub(crate) fidelity: Vec<f64>,
    /// Control applied over each interval (the first, of several).
    pub(crate) applied: Vec<f64>,
    /// Record increments of each interval.
    pub(crate) dr: Vec<Vec<f64>>,
    /// The active controller at each step.
    pub(crate) active: Vec<String>,
    /// Round trips of the answered steps, in microseconds.
    pub(crate) latencies_us: Vec<f64>,
}

/// What one episode's loop works with.
pub(crate) struct Episode<'a> {
    /// The node's configuration.
    pub(crate) cfg: &'a SimConfig,
    /// Controls and statuses from the subscriptions.
    pub(crate) rx: &'a Receiver<Inbound>,
    /// The protocol session.
    pub(crate) session: &'a Shared,
    /// The node's own recording.
    pub(crate) log: &'a OwnLog,
    /// The publishers.
    pub(crate) wiring: &'a Wiring,
    /// The measurements so far, for controllers that join late.
    pub(crate) history: &'a History,
}

impl Episode<'_> {
    /// Runs the episode's steps on `sim`.
    pub(crate) fn run(&self, sim: &mut Simulator) -> Result<Trace> {
        let spec = sim.spec().clone();
        let mut lambda = spec.initial_controls();
        // Under a loop delay each accepted answer waits its turn (docs/physics.md).
        let mut line = physics::DelayLine::new(&spec);
        let mut answer = lambda;
        let mut trace = Trace::default();
        let start = Instant::now();
        for k in 0..spec.steps as u64 {
            let Some(dr) = sim.advance_controls(&lambda)? else {
                break;
            };
            let dr = dr.to_vec();
            let t = (k + 1) as f64 * spec.dt;
            if let ClockMode::Realtime { period } = self.cfg.clock {
                std::thread::sleep(
                    (start + period * (k as u32 + 1)).saturating_duration_since(Instant::now()),
                );
            }
            let (sent, fidelity) = self.publish_step(sim, &mut trace, k, t, &dr, lambda)?;
            trace.fidelity.push(fidelity);
            trace.applied.push(lambda.first());
            trace.dr.push(dr);
            let deadline = match self.cfg.clock {
                ClockMode::Lockstep { timeout } => sent + timeout,
                ClockMode::Realtime { period } => start + period * (k as u32 + 2),
            };
            answer = self.await_control(k, sent, deadline, answer, &mut trace)?;
            lambda = line.push_controls(answer);
        }
        Ok(trace)
    }

    /// Publishes step `k`'s measurement (and an active-controller change) and its truth;
    /// when the measurement went out and the fidelity after the interval.
    fn publish_step(
        &self,
        sim: &Simulator,
        trace: &mut Trace,
        k: u64,
        t: f64,
        dr: &[f64],
        lambda: Controls,
    ) -> Result<(Instant, f64)> {
        let (measurement, announce) = lock(self.session)?.measurement(k, t, dr.to_vec(), lambda);
        if let Some(active) = announce {
            let bytes = active.encode_to_vec();
            self.wiring.active.put(bytes.clone()).map_err(zerr)?;
            self.log
                .now(self.wiring.active.key(), v1::Active::FULL_NAME, &bytes);
            tracing::info!(controller = %active.controller, step = k, "active controller changed");
        }
        trace.active.push(measurement.active.clone());
        let meas = measurement.encode_to_vec();
        // In the history before it goes out: a controller that sees it and asks finds it.
        if let Ok(mut h) = self.history.lock() {
            h.measurements.push(measurement);
        }
        let now = transport::unix_ns();
        let sent = Instant::now();
        let out = &self.wiring.measurement;
        out.put_timed(meas.clone(), 0).map_err(zerr)?;
        self.log
            .write(out.key(), v1::Measurement::FULL_NAME, &meas, now, now);
        let truth = sim.truth();
        let bytes = truth_message(sim.spec().episode, &truth, k, t, lambda).encode_to_vec();
        self.wiring.truth.put(bytes.clone()).map_err(zerr)?;
        self.log.write(
            self.wiring.truth.key(),
            v1::Truth::FULL_NAME,
            &bytes,
            now,
            now,
        );
        Ok((sent, truth.fidelity))
    }

    /// Takes controls until step `k`'s is accepted or `deadline` passes; the control to apply
    /// next (the fallback when none was accepted).
    fn await_control(
        &self,
        k: u64,
        sent: Instant,
        deadline: Instant,
        mut lambda: Controls,
        trace: &mut Trace,
    ) -> Result<Controls> {
        loop {
            let wait = deadline.saturating_duration_since(Instant::now());
            let (payload, sent_ns, received, received_ns) = match self.rx.recv_timeout(wait) {
                Ok(Inbound::Control {
                    payload,
                    sent_ns,
                    received,
                    received_ns,
                }) => (payload, sent_ns, received, received_ns),
                Ok(Inbound::StatusSeen) => continue,
                Err(RecvTimeoutError::Timeout) => break,
                Err(RecvTimeoutError::Disconnected) => {
                    return Err(SimError::Zenoh("control subscriber closed".into()));
                }
            };
            record_control(self.log, &self.cfg.keys, &payload, received_ns, sent_ns);
            match lock(self.session)?.on_control(&payload) {
                ControlEvent::Accepted { lambda: value, .. } => {
                    lambda = value;
                    trace
                        .latencies_us
                        .push(received.duration_since(sent).as_secs_f64() * 1e6);
                    break;
                }
                ControlEvent::Late {
                    step,
                    lambda: value,
                } => {
                    lambda = value;
                    tracing::debug!(step, now = k, "late control applied");
                }
                ControlEvent::Rejected(why) => {
                    tracing::warn!(reason = why.name(), step = k, "control rejected");
                }
                ControlEvent::OutsideEpisode => {}
            }
        }
        let mut s = lock(self.session)?;
        if !s.answered() {
            lambda = s.missing();
            tracing::warn!(step = k, "no control in time; fallback applied");
        }
        Ok(lambda)
    }
}

/// The truth of step `k`, after its interval.
fn truth_message(
    episode: u64,
    truth: &physics::Truth,
    k: u64,
    t: f64,
    lambda: Controls,
) -> v1::Truth {
    v1::Truth {
        episode,
        step: k,
        t,
        fidelity: truth.fidelity,
        energy: truth.energy,
        bloch: Some(v1::BlochVector {
            x: truth.bloch[0],
            y: truth.bloch[1],
            z: truth.bloch[2],
        }),
        purity: truth.purity,
        lambda: lambda.first(),
        more_lambda: lambda[1..].to_vec(),
    }
}
