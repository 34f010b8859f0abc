//! Teacher trajectories for supervised training (`docs/physics.md`, "What the learned policies
//! see"), on the qubit or on the qubit coupled to a damped cavity mode
//! ([`DatasetConfig::cavity`]; the mode starts in vacuum, the record is the cavity output's,
//! and the initial-state token is still the qubit's).
//!
//! Trajectory `i` of a [`DatasetConfig`] with seed `s`:
//! - its initial state is drawn from ChaCha8 stream `i` of `splitmix64(s ^ DOMAIN)`: with
//!   probability `mixed_fraction` a mixed state (Bloch vector uniform in the unit ball), else a
//!   pure state (uniform on the Bloch sphere);
//! - its noise is the simulator's, episode `i` of seed `s` ([`physics::EpisodeSpec`]);
//! - the teacher (greedy, PaQS, optimal or any analytic policy, [`policies::build`]) drives the episode with the timing of
//!   one step (`docs/physics.md`): control `k` is computed from `dr_0..dr_k` and held over
//!   interval `k + 1`; interval 0 uses control 0.
//!
//! Every trajectory has its own seeds, so the data do not depend on the number of threads.
//! On the bare qubit under the greedy teacher the trajectories run in blocks of
//! [`physics::LANES`] side by side (`batched.rs`), giving the same data bit for bit.
//!
//! # Driven datasets (DAgger)
//!
//! With a driver ([`generate_driven`], [`DatasetConfig::driver`]) another policy (a trained
//! network) drives the episode while the teacher, fed the same record and the controls
//! actually applied, labels every step: the data then cover the states the driver visits,
//! not only the teacher's, which is what a network needs to correct its own drift in closed
//! loop (DAgger; Ross, Gordon and Bagnell 2011). Such a dataset has an extra tensor `applied`
//! (the driver's controls); `control` and `bin` stay the teacher's labels and
//! `final_fidelity` is the driver's.
//!
//! With exploration ([`DatasetConfig::explore`], [`policies::explored`]) the driver, or the
//! teacher where there is none, is replaced at each decision by a uniform random control with
//! the given probability; the teacher still labels every step. Such data are driven in the
//! same sense (they have `applied`).
//!
//! # Files
//!
//! A dataset folder holds `metadata.json` and shards `shard-00000.safetensors`, ... . The
//! metadata is a [`Metadata`]: `format` (= [`FORMAT`]), the generating [`DatasetConfig`]
//! (teacher, eta, eps, kappa, dt, steps, bounds, target, bins, seed), the number of
//! trajectories and steps, and the shards in order with their trajectory counts. Shard `j`
//! holds trajectories `offset_j .. offset_j + n_j` as little-endian tensors:
//!
//! | name | dtype | shape | content |
//! |---|---|---|---|
//! | `rho0` | F32 | `[n, 8]` | `Re rho0` row-major (4), then `Im rho0` row-major (4) |
//! | `dr` | F32 | `[n, steps]` | record increment `dr_k` of interval `k` |
//! | `control` | F32 | `[n, steps]` | the teacher's control `k` (from `dr_0..dr_k`) |
//! | `bin` | U32 | `[n, steps]` | the bin of control `k` ([`Bins::index`](crate::Bins::index)) |
//! | `final_fidelity` | F32 | `[n]` | fidelity of the true state after the last interval |
//! | `applied` | F32 | `[n, steps]` | driven datasets only: the driver's control `k` |
//!
//! On a model file's system with several record channels `c` (and several controls `m`,
//! [`DatasetConfig::more_bins`]) `dr` is `[n, steps, c]` (and `control`, `bin` and `applied`
//! are `[n, steps, m]`, each control binned by its own bins); with one, the shapes above.
//!
//! The parts: the configuration (`config.rs`), the initial-state features (`features.rs`),
//! the dataset in memory and its files (`storage.rs`), the generation (`generate.rs`) and its
//! batched path (`batched.rs`).

mod batched;
mod config;
mod features;
mod generate;
mod storage;
#[cfg(test)]
pub(crate) mod tests;

pub use config::{CavityMode, DatasetConfig, Driver, DriverFactory};
pub use features::{arity_mismatch, episode_features, rho_features};
pub use generate::{generate, generate_driven, generate_one_by_one};
pub(crate) use storage::per_step_shape;
pub use storage::{Dataset, FORMAT, METADATA_FILE, Metadata, ShardInfo};
