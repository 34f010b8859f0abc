//! Transformer feedback policies for the continuously measured qubit (PHYSICS.md "Learning"),
//! and the paper's recurrent baselines.
//!
//! - [`dataset`]: teacher trajectories (greedy or PaQS) as safetensors shards plus JSON
//!   metadata ([`Dataset`], [`DatasetConfig`], [`dataset::generate`]).
//! - [`bins`]: the discretisation of the control into bins ([`Bins`]).
//! - [`config`] and [`transformer`]: the encoder-decoder network in candle ([`ModelConfig`],
//!   [`PolicyNet`] = [`transformer::QuantumEncoder`] + [`transformer::QuantumDecoder`]).
//! - [`train`]: cross-entropy training with AdamW or RAdam, clipping, early stopping,
//!   checkpoints ([`train::train`], [`TrainConfig`]).
//! - [`policy`]: [`TransformerPolicy`], the trained network as a `policies::Policy`,
//!   run by [`fastnet`]'s incremental O(context) step ([`FastNet`], with the f32 kernels of
//!   [`kernels`] on AVX2 + FMA where available).
//! - [`recurrent`]: the vanilla RNN and GRU baselines over a window of the last record
//!   increments ([`RecurrentConfig`], [`RecurrentNet`], trained by [`train::train_net`]);
//!   [`recurrent_policy`]: [`RecurrentPolicy`], run by [`fastrnn`]'s allocation-free window
//!   ([`FastRecurrent`]).
//! - [`decision`] and [`refine`]: the decision transformer for ground-state preparation on the
//!   Ising chain ([`DecisionTransformerPolicy`]) and its iterative refinement
//!   ([`refine::refine`]: pre-training on random control strings, then rollout, relabel,
//!   fine-tune).
//! - [`shipped`]: the weights shipped under `models/`, embedded; [`registry`]: the learned half
//!   of the policy registry ([`Learned`], [`policy_by_name`]).

pub mod batch;
pub mod bins;
pub mod config;
pub mod dataset;
pub mod decision;
mod error;
pub mod fastnet;
pub mod fastrnn;
pub mod fidelity_loss;
pub mod init;
pub mod json_file;
pub mod kernels;
pub mod policy;
pub mod recurrent;
pub mod recurrent_policy;
pub mod refine;
pub mod registry;
pub mod shipped;
pub mod train;
pub mod transformer;

pub use batch::BatchServer;
pub use bins::Bins;
pub use config::{ModelConfig, Positions};
pub use dataset::{Dataset, DatasetConfig};
pub use decision::{DecisionTransformerPolicy, DtConfig, DtNet};
pub use error::{LearningError, Result};
pub use fastnet::{BatchScratch, FastNet, FastState};
pub use fastrnn::{FastRecurrent, RecurrentState};
pub use kernels::Simd;
pub use policy::TransformerPolicy;
pub use recurrent::{RecurrentConfig, RecurrentKind, RecurrentNet};
pub use recurrent_policy::RecurrentPolicy;
pub use registry::{Learned, policy_by_name, policy_factory};
pub use train::{TrainConfig, TrainNet, TrainReport, Trained, TrainedNet};
pub use transformer::PolicyNet;
