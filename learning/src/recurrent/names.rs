//! The tensor names of the recurrent networks, one table for the candle model
//! ([`super::model`]) and the fast path's loader ([`super::fast`]). They are those of the
//! checkpoints (the shipped `cavity-gru` and `cavity-rnn` included), so they are fixed.
//!
//! `g` below is the number of stacked gate blocks (1 for the RNN, 3 for the GRU) and `H` the
//! hidden width. The weight and bias of a linear layer are named by
//! [`crate::checkpoint::join`] of its prefix and [`crate::checkpoint::WEIGHT`] or
//! [`crate::checkpoint::BIAS`].

/// The initial-state layer (a linear layer `8 -> H`: `init.weight`, `init.bias`).
pub const INIT: &str = "init";
/// The cell's input weights `[gH, channels + controls]` (`[gH, 2]` for one of each).
pub const CELL_WEIGHT_IH: &str = "cell.weight_ih";
/// The cell's recurrent weights `[gH, H]`.
pub const CELL_WEIGHT_HH: &str = "cell.weight_hh";
/// The cell's input bias `[gH]`.
pub const CELL_BIAS_IH: &str = "cell.bias_ih";
/// The cell's recurrent bias `[gH]`.
pub const CELL_BIAS_HH: &str = "cell.bias_hh";
/// The head (a linear layer `H -> controls x bins`: `head.weight`, `head.bias`).
pub const HEAD: &str = "head";
