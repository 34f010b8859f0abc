//! Decision transformer for ground-state preparation on the Ising chain (`docs/physics.md`, "What
//! the learned policies see": tokens (return-to-go, record, action) per step; Chen et al.,
//! "Decision Transformer", NeurIPS 2021), in candle from ops with backward passes.
//!
//! # The control string
//!
//! An episode of `steps` intervals is cut into `segments` segments of `m = steps / segments`
//! intervals. The control is piecewise linear between knots `lambda(k) = s_k + o_k` at the
//! segment boundaries, where `s_k = lambda_0 + (lambda_T - lambda_0) k / segments` is the linear
//! sweep and `o_k` an offset from it. The endpoints are pinned: `o_0 = o_segments = 0`, so the
//! control starts at `lambda_0` (the spec's initial control) and ends at `lambda_T`, whose
//! Hamiltonian defines the final energy. The `segments - 1` interior offsets are the actions,
//! one of [`DtConfig::bins`] equally spaced values on `[-max, max]` (an odd count, so the
//! middle bin is offset 0 and the all-middle string is exactly the linear sweep). Interval
//! `j = k m + i` holds `lambda(k) + (lambda(k + 1) - lambda(k)) i / m` (zero-order hold per
//! interval, the timing of `docs/physics.md`), clipped to the episode's bounds.
//!
//! # Tokens and causality
//!
//! Decision `k` (`k = 0..segments - 1`) chooses knot `k + 1`. It is taken after measurement
//! `k m` (the first interval of segment `k`, whose control depends on knot `k` only) and its
//! token is the sum of four embeddings: the return-to-go (a linear layer of
//! `(R - rtg_shift) / rtg_scale`), the record since the previous decision (a linear layer of
//! `sum dr / sqrt(m dt)`, the noise part of unit variance), the previous action (a learned
//! embedding of its bin; a start token of index `bins` for `k = 0`) and the time (a learned
//! embedding of `k`). The reward is terminal, so the return-to-go is the episode's return
//! `R = -E_T / g` at every token (`E_T = <H(lambda_T)>` of the final state, `g` the chain
//! coupling). Causally masked pre-norm self-attention blocks (the [`crate::transformer`]
//! blocks), a final layer norm and a linear head give logits over the bins at every token;
//! the logits of token `k` depend on tokens `0..=k` only.
//!
//! Weights are named by the table of [`names`]: `rtg`, `rec`, `act`, `pos`,
//! `layers.{i}.{ln1,attn.{q,k,v,o},ln2,ff}`, `ln_f`, `head`.
//!
//! The configuration is [`DtConfig`] ([`config`]) and the candle network [`DtNet`] ([`net`]),
//! used for training and for inference alike (a decision is one short forward pass per segment,
//! so there is no separate fast path); [`episode`] holds the knot-string bookkeeping
//! ([`DtEpisode`]) and the decoding of bins, [`policy`] the [`DecisionTransformerPolicy`].

pub mod config;
pub mod episode;
pub mod names;
pub mod net;
pub mod policy;

pub use config::DtConfig;
pub use episode::{Decode, DtEpisode, choose, decode_rng, ising_endpoints};
pub use net::{DtBatch, DtNet};
pub use policy::DecisionTransformerPolicy;
