//! The qloop protocol's rules, once, without Zenoh: bytes in, decisions out.
//!
//! - [`SimSession`]: one run as the simulator (or a lab bridge) keeps it: the episode's spec
//!   and its digest, readiness, which controller is active (the simulator is the one authority
//!   of a run: a swap is a request it answers, and each Measurement names the active
//!   controller), the awaited step, control validation, the fallback and the tallies of the
//!   Outcome.
//! - [`ControllerSession`]: one run as a controller keeps it: which specs it accepts (only the
//!   one the simulator's measurements name), measurement validation (episode, consecutive
//!   step, spec digest, arity, finite `dr`, `applied` finite and within bounds), catch-up from
//!   the history, and its role.
//!
//! - [`control_value`]: the acceptance rule of a control value, shared by the simulator, the
//!   in-process episode loop and replay.
//!
//! The nodes (`sim-node`, `controller-node`) are thin adapters: they move bytes between Zenoh
//! and these sessions and run the physics or the policy. Tests drive the sessions directly.

mod controller;
mod digest;
mod rejection;
mod rules;
mod sim;

pub use controller::{
    ControllerSession, InputRejection, MeasurementEvent, Prepared, Role, SpecEvent, StepToServe,
    valid_spec,
};
pub use digest::spec_digest;
pub use rejection::Rejection;
pub use rules::control_value;
pub use sim::{ACCEPTED_KEPT, ControlEvent, FallbackRule, SimSession, StatusEvent};
