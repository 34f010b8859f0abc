//! Feedback policies, with no networking below or in them.
//!
//! - [`Policy`]: `reset(&EpisodeSpec)`, `act(&Observation) -> lambda`.
//! - The analytic policies, one module each: [`zero`], [`constant`], [`random`], [`linear`]
//!   feedback, [`greedy`] (locally optimal), [`paqs`], [`optimal`] (the dynamic-programming
//!   optimum of the qubit), the open-loop [`park`] schedule and the Ising chain's [`sweep`].
//! - [`explored`]: exploration around any policy, for imitation data.
//! - [`registry`]: every policy by name ([`PolicyConfig`], [`build`]).
//! - [`episode`]: the in-process loop of a simulator and a policy ([`episode::run_episode`]) and
//!   ensembles of such episodes.

mod common;
pub mod constant;
pub mod episode;
pub mod explored;
pub mod figures;
pub mod greedy;
mod lanes;
pub mod linear;
pub mod optimal;
pub mod paqs;
pub mod park;
mod policy;
pub mod random;
pub mod registry;
pub mod sweep;
pub mod zero;

pub use common::assumed;
pub use constant::{Constant, ConstantConfig};
pub use explored::{Draw, ExploreConfig, Explored};
pub use greedy::{Greedy, GreedyConfig, GreedyLanes};
pub use lanes::LaneRule;
pub use linear::{Linear, LinearConfig};
pub use optimal::{Optimal, OptimalConfig};
pub use paqs::{Paqs, PaqsConfig, PaqsLanes, PaqsTerms};
pub use park::Park;
pub use policy::{Observation, Policy, PolicyError, Result, check_controls};
pub use random::{Random, RandomConfig};
pub use registry::{NAMES, PolicyConfig, build};
pub use sweep::Sweep;
pub use zero::Zero;
