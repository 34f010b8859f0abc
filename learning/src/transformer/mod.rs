//! The encoder-decoder transformer policy of the source paper (see `docs/physics.md`, "What the
//! learned policies see"): the network twice, once in candle for training ([`model`], from the
//! blocks of [`layers`]) and once as plain f32 arrays for serving ([`fast`]), both reading their
//! weights by the one table of [`names`]; the served policy ([`policy`]) and the thread that steps
//! many episodes' networks together ([`server`]).

pub mod config;
pub mod fast;
pub mod layers;
pub mod model;
pub mod names;
pub mod policy;
pub mod server;

pub use config::{ModelConfig, Positions};
pub use fast::{BatchScratch, FastNet, FastState, StepInput};
pub use model::{PolicyNet, QuantumDecoder, QuantumEncoder, shift_right};
pub use policy::TransformerPolicy;
pub use server::BatchServer;
