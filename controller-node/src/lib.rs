//! Feedback policies and the node that hosts one.
//!
//! - [`Policy`]: `reset(&EpisodeSpec)`, `act(&Observation) -> lambda`.
//! - [`policies`]: zero, constant, random, linear feedback, greedy (locally optimal) and PaQS.
//! - [`episode`]: the in-process loop of a simulator and a policy, with DESIGN.md's timing.
//! - [`node`]: the Zenoh adapter that serves one policy.

pub mod episode;
pub mod node;
pub mod policies;
mod policy;

pub use policy::{Observation, Policy, PolicyError, Result};
