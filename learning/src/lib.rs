//! Learned feedback policies for the continuously measured qubit (see `docs/physics.md`, "What the
//! learned policies see"), the paper's recurrent baselines, and the decision transformer of the
//! Ising chain. One folder per network, training and data apart:
//!
//! - [`transformer`]: the encoder-decoder network in candle ([`PolicyNet`]), its incremental
//!   f32 path ([`FastNet`], with the kernels of [`kernels`] on AVX2 + FMA where available), the
//!   served [`TransformerPolicy`] and the batched inference server ([`BatchServer`]).
//! - [`recurrent`]: the vanilla RNN and GRU baselines ([`RecurrentNet`], [`FastRecurrent`],
//!   [`RecurrentPolicy`]).
//! - [`decision`]: the decision transformer for ground-state preparation on the Ising chain
//!   ([`DtNet`], [`DecisionTransformerPolicy`]).
//! - [`training`]: supervised training ([`training::train`], [`training::train_net`],
//!   [`TrainConfig`]) and the refinement loop of the decision transformer ([`refine`]).
//! - [`data`]: teacher trajectories as safetensors shards plus JSON metadata ([`Dataset`],
//!   [`DatasetConfig`], [`dataset::generate`]) and the bins of the control ([`Bins`]).
//! - [`checkpoint`]: the files every network is saved as and loaded from
//!   ([`checkpoint::Checkpoint`]).
//! - [`shipped`]: the weights shipped under `models/`, embedded; [`registry`]: the learned half
//!   of the policy registry ([`Learned`], [`policy_by_name`]).
//! - [`evaluation`]: every policy on held-out noise in the paper's scenarios (`qloop eval`),
//!   with its plots.

pub mod checkpoint;
pub mod data;
pub mod decision;
mod error;
pub mod evaluation;
pub mod figures;
pub mod kernels;
pub mod recurrent;
pub mod registry;
pub mod shipped;
pub mod training;
pub mod transformer;

pub use data::{bins, dataset};
pub use training::refine;

pub use checkpoint::TrainReport;
pub use data::bins::Bins;
pub use data::dataset::{Dataset, DatasetConfig};
pub use decision::{DecisionTransformerPolicy, DtConfig, DtNet};
pub use error::{LearningError, Result};
pub use kernels::Simd;
pub use recurrent::{
    FastRecurrent, RecurrentConfig, RecurrentKind, RecurrentNet, RecurrentPolicy, RecurrentState,
};
pub use registry::{Learned, policy_by_name, policy_factory};
pub use training::{TrainConfig, TrainNet, Trained, TrainedNet};
pub use transformer::{
    BatchScratch, BatchServer, FastNet, FastState, ModelConfig, PolicyNet, Positions,
    TransformerPolicy,
};

/// The dtype of every weight and activation.
pub const DTYPE: candle_core::DType = candle_core::DType::F32;
