//! Iterative refinement of the [`crate::decision`] transformer on the Ising chain
//! (`docs/physics.md`, "What the learned policies see"): pre-train on random knot strings
//! labelled with the final energies they reach; then repeat: roll out the current policy,
//! relabel each rollout with the energy it reached, add it to the buffer, fine-tune.
//!
//! - Labels. The energy one noise realisation reaches varies between realisations by far more
//!   than the actions change it (about 3 g at the collective normalisation, 1 g at 1/N, against
//!   differences of a few tenths between strings): single-trajectory labels rank lucky noise,
//!   not good actions, and the refined policy fell back to the sweep. So by default a rollout's
//!   label is the *mean* final energy of its action string played open loop on
//!   [`RefineConfig::label_episodes`] fixed label episodes ([`label_open_loop`]): common random
//!   numbers, so every string meets the same noise and the ranking reflects the actions.
//!   `label_episodes = 0` restores the single-trajectory labels. The energy each rollout
//!   reached itself is kept in [`Rollout::reached`].
//!
//! - Rollouts run in process ([`rollouts`]): one `physics::Simulator` per episode (pure-state
//!   SSE at eta = 1), the same [`DtEpisode`](crate::decision::DtEpisode) bookkeeping as the
//!   served [`crate::decision::DecisionTransformerPolicy`], batched network calls at each
//!   decision, the physics of the episodes on a rayon pool. Episode `e` of noise seed `s` uses
//!   the simulator's ChaCha stream `e` of `s`; sampled bins use
//!   [`decode_rng`](crate::decision::decode_rng): deterministic.
//! - The buffer ([`Buffer`]) keeps the `capacity` rollouts of lowest label (ties: the older
//!   first), so its mean label never rises; with open-loop labels it keeps one rollout per
//!   action string (the label is a function of the string).
//! - Returns are `R = -E_T / g`; the network sees `(R - shift) / scale` with the mean and
//!   deviation of the pre-training returns. Refinement rollouts are conditioned on the best
//!   return in the buffer and sample their bins at [`RefineConfig::temperature`]; the saved
//!   config's `target_return` is the best return of the final buffer.
//!
//! The parts: the task (`task.rs`: [`IsingTask`], [`IsingEpisodes`]), the rollouts
//! (`rollout.rs`: [`rollouts`], [`random_strings`]), the open-loop labels (`labels.rs`), the
//! buffer and its trainer (`buffer.rs`: [`Buffer`], [`Trainer`]) and the loop itself
//! (`run.rs`: [`refine`], [`RefineConfig`]).

mod buffer;
mod labels;
mod rollout;
mod run;
mod search;
mod task;
#[cfg(test)]
mod tests;

pub use buffer::{Buffer, Trainer, batch_of, mean_sem};
pub use labels::{label_open_loop, label_seed};
pub use rollout::{Actor, Rollout, random_strings, rollouts, rollouts_with};
pub use run::{IterationReport, RefineConfig, RefineReport, Refined, refine, save_refined};
pub use search::{Mutation, mutants};
pub use task::{IsingEpisodes, IsingTask};
