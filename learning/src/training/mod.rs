//! Training, apart from the networks: supervised training on teacher data ([`supervised`],
//! with the transformer's objective in [`transformer`] and the recurrent networks' in
//! [`recurrent`]), its hyper-parameters ([`config`]), the optimisers ([`optim`]), the fidelity
//! loss ([`fidelity_loss`]), the regret loss against the optimum ([`regret_loss`]) and the
//! rotation loss ([`rotation_loss`]), all over the filter along a stored trajectory
//! ([`filter_walk`]), seeded initialisation ([`init`]) and the iterative refinement of the
//! decision transformer ([`refine`]).

pub mod config;
#[cfg(test)]
mod decision_tests;
pub mod fidelity_loss;
pub mod filter_walk;
pub mod init;
pub mod optim;
pub mod recurrent;
pub mod refine;
pub mod regret_loss;
pub mod rotation_loss;
pub mod supervised;
pub mod transformer;

pub use config::{Loss, TrainConfig, TrainDevice};
pub use optim::{OptimizerKind, ParamsRAdam, RAdam, clip_grad_norm};
pub use recurrent::{MAX_VALIDATION_SAMPLES, windows};
pub use supervised::{TrainIo, TrainNet, Trained, TrainedNet, save_checkpoint, train, train_net};
pub use transformer::{batch, config_for, loss_on, objective};
