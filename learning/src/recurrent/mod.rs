//! The recurrent baselines of the source paper (a vanilla RNN and a GRU over a window of the last
//! record increments; see `docs/physics.md`, "What the learned policies see"): the configuration
//! ([`config`]), the network in candle for training ([`model`]) and as plain f32 arrays for serving
//! ([`fast`]), both reading their weights by the one table of [`names`], and the served policy
//! ([`policy`]).

pub mod config;
pub mod fast;
pub mod model;
pub mod names;
pub mod policy;

pub use config::{RecurrentConfig, RecurrentKind};
pub use fast::{FastRecurrent, RecurrentState};
pub use model::RecurrentNet;
pub use policy::RecurrentPolicy;
