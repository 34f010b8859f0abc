//! The controller's quantum filter: the state estimate updated from the record `dr` alone.
//!
//! It runs the same SME as the simulator with `dW` replaced by the innovation
//! `sqrt(eta) (dr - Tr[(c + c^dag) rho_f] dt)`, starting from the announced initial state. With
//! a correct model and initial state it reproduces the true conditional state.

use crate::detector::Detector;
use crate::error::{PhysicsError, Result};
use crate::models::Model;
use crate::state::State;
use crate::stepper::{Scheme, Stepper};

/// A state estimate driven by the measurement record.
#[derive(Clone, Debug)]
pub struct Filter {
    stepper: Stepper,
    state: State,
    /// The detector whose output the filter reads (its inverse recovers the record), and the
    /// recovered record.
    detector: Option<(Detector, Vec<f64>)>,
}

impl Filter {
    /// A filter for `model` starting from `initial` (a density matrix for the Euler and Rouchon
    /// schemes, a state vector for SSE).
    pub fn new(model: &dyn Model, scheme: Scheme, dt: f64, initial: State) -> Result<Self> {
        if initial.dim() != model.dim() {
            return Err(PhysicsError::DimensionMismatch {
                expected: model.dim(),
                got: initial.dim(),
            });
        }
        let state = if scheme.pure_states() {
            initial
        } else {
            initial.into_density()
        };
        if let (true, State::Density(_)) = (scheme.pure_states(), &state) {
            return Err(PhysicsError::StateKind {
                scheme: scheme.name(),
                kind: state.kind(),
            });
        }
        Ok(Self {
            stepper: Stepper::new(model, scheme, dt)?,
            state,
            detector: None,
        })
    }

    /// The filter reading the record through the detector of `spec` (its bandwidth), which
    /// it undoes before each update; an ideal detector changes nothing.
    pub fn reading_through(mut self, spec: &crate::EpisodeSpec) -> Self {
        let n = self.stepper.channels();
        self.detector = Detector::of(spec, n).map(|d| (d, vec![0.0; n]));
        self
    }

    /// Incorporates the record increments `dr` of one interval under the held control `lambda`
    /// (one value per control Hamiltonian).
    pub fn update(&mut self, lambda: &[f64], dr: &[f64]) -> Result<()> {
        match &mut self.detector {
            Some((d, record)) => {
                if dr.len() != record.len() {
                    return Err(PhysicsError::RecordLength {
                        expected: record.len(),
                        got: dr.len(),
                    });
                }
                d.recover(dr, record);
                self.stepper.step_controls(&mut self.state, lambda, record)
            }
            None => self.stepper.step_controls(&mut self.state, lambda, dr),
        }
    }

    /// The current estimate.
    pub fn state(&self) -> &State {
        &self.state
    }

    /// Restarts from a new initial state of the same dimension.
    pub fn reset(&mut self, initial: State) -> Result<()> {
        if initial.dim() != self.state.dim() {
            return Err(PhysicsError::DimensionMismatch {
                expected: self.state.dim(),
                got: initial.dim(),
            });
        }
        self.state = if self.stepper.scheme().pure_states() {
            initial
        } else {
            initial.into_density()
        };
        if let Some((d, _)) = &mut self.detector {
            d.reset();
        }
        Ok(())
    }

    /// The stepper the filter integrates with.
    pub fn stepper(&self) -> &Stepper {
        &self.stepper
    }
}
