//! The tensor names of the transformer, one table for the candle model ([`super::model`], whose
//! [`candle_nn::VarBuilder`] paths they are) and the fast path's loader ([`super::fast`]).
//!
//! The names are those of the checkpoints (the shipped ones under `models/` included), so they
//! are fixed: renaming one here makes every saved checkpoint unreadable. A linear layer or a
//! layer norm under prefix `p` holds `p.weight` and `p.bias` (candle-nn's [`candle_nn::Linear`]
//! names), an embedding or a learned position table `p.weight`. The full list:
//! `enc.init`, `enc.dr`, `enc.pos`, `enc.layers.{i}.{ln1,attn.{q,k,v,o},ln2,ff.{fc1,fc2}}`,
//! `enc.ln_f`, `dec.tok` (and `dec.tok{k}` per extra control), `dec.pos`, `dec.layers.{i}.{ln1,self_attn,ln2,cross_attn,ln3,ff}`,
//! `dec.ln_f`, `dec.head`.

pub use crate::checkpoint::{BIAS, WEIGHT, join};

/// The query projection of an attention layer.
pub const ATTN_Q: &str = "q";
/// The key projection of an attention layer.
pub const ATTN_K: &str = "k";
/// The value projection of an attention layer.
pub const ATTN_V: &str = "v";
/// The output projection of an attention layer.
pub const ATTN_O: &str = "o";
/// The first (widening) layer of a feed-forward layer.
pub const FC1: &str = "fc1";
/// The second (narrowing) layer of a feed-forward layer.
pub const FC2: &str = "fc2";

/// The encoder's embedding of the initial-state token (a linear layer `8 -> d`).
pub const ENC_INIT: &str = "enc.init";
/// The encoder's embedding of a step's record increments (a linear layer `channels -> d`).
pub const ENC_DR: &str = "enc.dr";
/// The encoder's learned position table.
pub const ENC_POS: &str = "enc.pos";
/// The encoder's final layer norm.
pub const ENC_LN_F: &str = "enc.ln_f";
/// The decoder's token embedding (the bins and the start token).
pub const DEC_TOK: &str = "dec.tok";
/// The decoder's token embedding of control `k`: [`DEC_TOK`] for the first, `dec.tok{k}` for
/// the extra controls of a model with several.
pub fn decoder_tokens(k: usize) -> String {
    if k == 0 {
        DEC_TOK.to_string()
    } else {
        format!("{DEC_TOK}{k}")
    }
}

/// The decoder's learned position table.
pub const DEC_POS: &str = "dec.pos";
/// The decoder's final layer norm.
pub const DEC_LN_F: &str = "dec.ln_f";
/// The decoder's head (a linear layer `d -> controls x bins`).
pub const DEC_HEAD: &str = "dec.head";

/// The prefixes of a pre-norm self-attention block: `{ln1, attn, ln2, ff}` under one prefix
/// (an encoder block here, a block of the decision transformer there).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct BlockNames {
    /// The layer norm before the attention.
    pub ln1: String,
    /// The self-attention.
    pub attn: String,
    /// The layer norm before the feed-forward layer.
    pub ln2: String,
    /// The feed-forward layer.
    pub ff: String,
}

impl BlockNames {
    /// The names under `prefix`.
    pub fn under(prefix: &str) -> Self {
        Self {
            ln1: join(prefix, "ln1"),
            attn: join(prefix, "attn"),
            ln2: join(prefix, "ln2"),
            ff: join(prefix, "ff"),
        }
    }
}

/// The prefixes of encoder block `i`: `enc.layers.{i}.{ln1,attn,ln2,ff}`.
pub fn encoder_block(i: usize) -> BlockNames {
    BlockNames::under(&format!("enc.layers.{i}"))
}

/// The prefixes of a decoder block.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct DecoderBlockNames {
    /// The layer norm before the self-attention.
    pub ln1: String,
    /// The masked self-attention.
    pub self_attn: String,
    /// The layer norm before the cross-attention.
    pub ln2: String,
    /// The cross-attention to the encoder.
    pub cross_attn: String,
    /// The layer norm before the feed-forward layer.
    pub ln3: String,
    /// The feed-forward layer.
    pub ff: String,
}

/// The prefixes of decoder block `i`: `dec.layers.{i}.{ln1,self_attn,ln2,cross_attn,ln3,ff}`.
pub fn decoder_block(i: usize) -> DecoderBlockNames {
    let p = format!("dec.layers.{i}");
    DecoderBlockNames {
        ln1: join(&p, "ln1"),
        self_attn: join(&p, "self_attn"),
        ln2: join(&p, "ln2"),
        cross_attn: join(&p, "cross_attn"),
        ln3: join(&p, "ln3"),
        ff: join(&p, "ff"),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_are_those_of_the_checkpoints() {
        let e = encoder_block(1);
        assert_eq!(
            join(&join(&e.attn, ATTN_Q), WEIGHT),
            "enc.layers.1.attn.q.weight"
        );
        assert_eq!(join(&join(&e.ff, FC2), BIAS), "enc.layers.1.ff.fc2.bias");
        let d = decoder_block(0);
        assert_eq!(join(&d.cross_attn, ATTN_O), "dec.layers.0.cross_attn.o");
        assert_eq!(join(&d.ln3, WEIGHT), "dec.layers.0.ln3.weight");
    }
}
