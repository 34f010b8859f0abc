//! The tensor names of the decision transformer's checkpoints (fixed, as for every network:
//! renaming one makes saved checkpoints unreadable). Its blocks are the transformer's
//! pre-norm self-attention blocks ([`crate::transformer::names::BlockNames`]).

use crate::transformer::names::BlockNames;

/// The return-to-go embedding (a linear layer `1 -> d`).
pub const RTG: &str = "rtg";
/// The segment-record embedding (a linear layer `1 -> d`).
pub const REC: &str = "rec";
/// The previous-action embedding (the bins and the start token).
pub const ACT: &str = "act";
/// The learned time (decision index) embedding.
pub const POS: &str = "pos";
/// The final layer norm.
pub const LN_F: &str = "ln_f";
/// The head (a linear layer `d -> bins`).
pub const HEAD: &str = "head";

/// The prefixes of block `i`: `layers.{i}.{ln1,attn,ln2,ff}`.
pub fn block(i: usize) -> BlockNames {
    BlockNames::under(&format!("layers.{i}"))
}
