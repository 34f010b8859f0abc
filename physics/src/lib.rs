//! Pure numerics for continuously measured quantum systems (no I/O, no async).
//!
//! - [`State`]: density matrices and state vectors, with validated builders.
//! - [`models`]: the qubit, the qubit + cavity mode and the Ising chain, each a [`Model`] with
//!   `H(lambda) = H_drift + lambda H_control` and homodyne [`models::Channel`]s.
//! - [`Stepper`]: Euler-Maruyama and Rouchon-Ralph for density matrices, the stochastic
//!   Schroedinger equation for pure states; every stepper is driven by the record `dr`, so the
//!   same code integrates the true state and a controller's [`Filter`].
//! - [`Lindblad`]: the deterministic ensemble-mean reference; [`spectrum`]: exact
//!   diagonalisation; [`WienerNoise`]: seeded ChaCha noise; [`ensemble`]: per-step observables
//!   and their ensemble statistics.
//!
//! Conventions (docs/physics.md): hbar = 1; basis |0>, |1> with `sz = |0><0| - |1><1|` and
//! `sigma_- = |0><1|`; Bloch vector `(<sx>, <sy>, <sz>)`; Ito form with `Var dW = dt`.

mod controls;
pub mod detector;
pub mod drift_frame;
pub mod ensemble;
pub mod episode;
mod error;
pub mod figures;
mod filter;
pub mod hash;
mod lindblad;
pub mod model_file;
pub mod models;
mod noise;
pub mod normal;
pub mod operators;
pub mod presets;
pub mod qubit_batch;
mod qubit_kernel;
pub mod sparse;
pub mod sparse_batch;
pub mod spectrum;
mod state;
pub mod stats;
mod stepper;

pub use controls::{Controls, MAX_CONTROLS};
pub use detector::Detector;
pub use drift_frame::{DriftFrame, MovingTarget};
pub use episode::{
    BadControl, ControlAxis, DelayLine, EpisodeSpec, MAX_DELAY_STEPS, MAX_STEPS, Simulator,
    SimulatorBlock, StateData, TargetSpec, Truth,
};
pub use error::{PhysicsError, Result};
pub use filter::Filter;
pub use lindblad::{Lindblad, MAX_SUPEROPERATOR_DIM, Propagator};
pub use models::{Model, ModelSpec};
pub use noise::WienerNoise;
pub use qubit_batch::{LANES, QubitBatch, QubitLanes};
pub use qubit_kernel::{Mat2, QubitKernel};
pub use sparse::SparseOp;
pub use sparse_batch::{SparseBatch, StateLanes};
pub use state::{Keep, STATE_TOLERANCE, State, partial_trace};
pub use stepper::{Scheme, Stepper};
