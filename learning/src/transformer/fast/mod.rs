//! [`FastNet`]: the trained [`crate::PolicyNet`] as plain f32 arrays, run one token at a time
//! with key/value caches, so that a step costs O(context) and allocates nothing.
//!
//! [`FastNet::start`] encodes the initial-state token; [`FastNet::step`] appends the encoder
//! token of `dr_t` (its keys and values in every encoder layer, and the cross-attention keys
//! and values of its encoder output in every decoder layer), then decodes token `t` and returns
//! the logits of control `t`. This is the computation of [`crate::PolicyNet::forward`] (the
//! tests compare the logits within 1e-5).
//!
//! Keys are cached transposed (`[channel][position]`), so that the scores of a query against
//! every cached position are a sum of scaled rows (vectorised, no horizontal sums); values are
//! cached by position. The arithmetic is in [`crate::kernels`], on AVX2 + FMA where the CPU has
//! it ([`Simd`]). The weights are read by the names of [`super::names`], the candle model's.

mod attend;
mod state;

pub use state::{BatchScratch, FastState, StepInput};

use super::config::{ModelConfig, Positions, sinusoids};
use super::names::{
    self, ATTN_K, ATTN_O, ATTN_Q, ATTN_V, BIAS, DEC_HEAD, DEC_LN_F, DEC_POS, ENC_DR, ENC_INIT,
    ENC_LN_F, ENC_POS, FC1, FC2, WEIGHT, join,
};
use crate::checkpoint::{Tensors, tensors_of_varmap};
use crate::error::{LearningError, Result};
use crate::kernels::{Lin, Ln, Simd, gelu};
use attend::{add, attend};
use candle_nn::VarMap;
use state::{Buf, Cache, Many, One, Tokens};
use std::path::Path;

#[derive(Clone, Debug)]
struct Attn {
    q: Lin,
    k: Lin,
    v: Lin,
    o: Lin,
}

#[derive(Clone, Debug)]
struct Ff {
    fc1: Lin,
    fc2: Lin,
}

#[derive(Clone, Debug)]
struct EncBlock {
    ln1: Ln,
    attn: Attn,
    ln2: Ln,
    ff: Ff,
}

#[derive(Clone, Debug)]
struct DecBlock {
    ln1: Ln,
    self_attn: Attn,
    ln2: Ln,
    cross_attn: Attn,
    ln3: Ln,
    ff: Ff,
}

/// The network of a [`ModelConfig`] as plain f32 arrays, for one-token-at-a-time inference.
#[derive(Clone, Debug)]
pub struct FastNet {
    config: ModelConfig,
    simd: Simd,
    enc_init: Lin,
    enc_dr: Lin,
    enc_pos: Vec<f32>,
    enc: Vec<EncBlock>,
    enc_ln: Ln,
    /// One token table per control, `[bins + 1][d]` each.
    tok: Vec<Vec<f32>>,
    dec_pos: Vec<f32>,
    dec: Vec<DecBlock>,
    dec_ln: Ln,
    head: Lin,
}

/// Runs the block on every state of `$t` as `$s` (a loop in the caller's body, so that it is
/// compiled with the caller's instruction set; a closure might not be inlined into it).
macro_rules! each {
    ($t:ident, $s:ident, $body:expr) => {
        for i in 0..$t.len() {
            let $s = $t.state(i);
            $body;
        }
    };
}

impl FastNet {
    /// The network of `config` from named tensors (the names of [`super::names`]).
    pub fn from_tensors(config: &ModelConfig, map: &Tensors) -> Result<Self> {
        config.validate()?;
        let d = config.d_model;
        let eps = config.layer_norm_eps as f32;
        let weights =
            |name: &str, shape: &[usize]| crate::checkpoint::f32_weights(map, name, shape);
        let lin = |name: &str, n_in: usize, n_out: usize| -> Result<Lin> {
            Ok(Lin::from_row_major(
                &weights(&join(name, WEIGHT), &[n_out, n_in])?,
                weights(&join(name, BIAS), &[n_out])?,
                n_in,
            ))
        };
        let ln = |name: &str| -> Result<Ln> {
            Ok(Ln {
                w: weights(&join(name, WEIGHT), &[d])?,
                b: weights(&join(name, BIAS), &[d])?,
                eps,
            })
        };
        let attn = |name: &str| -> Result<Attn> {
            Ok(Attn {
                q: lin(&join(name, ATTN_Q), d, d)?,
                k: lin(&join(name, ATTN_K), d, d)?,
                v: lin(&join(name, ATTN_V), d, d)?,
                o: lin(&join(name, ATTN_O), d, d)?,
            })
        };
        let ff = |name: &str| -> Result<Ff> {
            Ok(Ff {
                fc1: lin(&join(name, FC1), d, config.ff)?,
                fc2: lin(&join(name, FC2), config.ff, d)?,
            })
        };
        let pos = |name: &str, n: usize| -> Result<Vec<f32>> {
            match config.positions {
                Positions::Learned => weights(&join(name, WEIGHT), &[n, d]),
                Positions::Sinusoidal => Ok(sinusoids(n, d)),
            }
        };
        let enc = (0..config.encoder_layers)
            .map(|i| {
                let n = names::encoder_block(i);
                Ok(EncBlock {
                    ln1: ln(&n.ln1)?,
                    attn: attn(&n.attn)?,
                    ln2: ln(&n.ln2)?,
                    ff: ff(&n.ff)?,
                })
            })
            .collect::<Result<_>>()?;
        let dec = (0..config.decoder_layers)
            .map(|i| {
                let n = names::decoder_block(i);
                Ok(DecBlock {
                    ln1: ln(&n.ln1)?,
                    self_attn: attn(&n.self_attn)?,
                    ln2: ln(&n.ln2)?,
                    cross_attn: attn(&n.cross_attn)?,
                    ln3: ln(&n.ln3)?,
                    ff: ff(&n.ff)?,
                })
            })
            .collect::<Result<_>>()?;
        Ok(Self {
            config: config.clone(),
            simd: Simd::detect(),
            enc_init: lin(ENC_INIT, 8, d)?,
            enc_dr: lin(ENC_DR, config.channels, d)?,
            enc_pos: pos(ENC_POS, config.context + 1)?,
            enc,
            enc_ln: ln(ENC_LN_F)?,
            tok: (0..config.controls())
                .map(|k| {
                    weights(
                        &join(&names::decoder_tokens(k), WEIGHT),
                        &[config.bins.count + 1, d],
                    )
                })
                .collect::<Result<_>>()?,
            dec_pos: pos(DEC_POS, config.context)?,
            dec,
            dec_ln: ln(DEC_LN_F)?,
            head: lin(DEC_HEAD, d, config.controls() * config.bins.count)?,
        })
    }

    /// The network of `config` from the variables of a [`VarMap`].
    pub fn from_varmap(config: &ModelConfig, varmap: &VarMap) -> Result<Self> {
        Self::from_tensors(config, &tensors_of_varmap(varmap)?)
    }

    /// The network of a safetensors weights file.
    pub fn load(config: &ModelConfig, weights: impl AsRef<Path>) -> Result<Self> {
        Self::from_tensors(config, &crate::checkpoint::read_tensors(weights.as_ref())?)
    }

    /// The network of safetensors bytes (e.g. weights embedded in a binary).
    pub fn load_bytes(config: &ModelConfig, bytes: &[u8]) -> Result<Self> {
        Self::from_tensors(config, &crate::checkpoint::parse_tensors(bytes)?)
    }

    /// Its configuration.
    pub fn config(&self) -> &ModelConfig {
        &self.config
    }

    /// The instruction set in use ([`Simd::detect`] unless set by [`FastNet::with_simd`]).
    pub fn simd(&self) -> Simd {
        self.simd
    }

    /// The same network on instruction set `simd`; an error if this CPU lacks it.
    pub fn with_simd(mut self, simd: Simd) -> Result<Self> {
        if !simd.available() {
            return Err(LearningError::Config(format!(
                "this CPU cannot run {simd:?}"
            )));
        }
        self.simd = simd;
        Ok(self)
    }

    /// Empty caches for one episode of up to `context` steps.
    pub fn new_state(&self) -> FastState {
        let c = &self.config;
        let d = c.d_model;
        let n_enc = c.context + 1;
        let caches = |layers: usize, cap: usize| vec![Cache::new(cap, d); layers];
        FastState {
            enc: caches(c.encoder_layers, n_enc),
            cross: caches(c.decoder_layers, n_enc),
            dec: caches(c.decoder_layers, c.context),
            n_enc: 0,
            n_dec: 0,
            in_dr: vec![0.0; c.channels],
            in_tok: vec![0; c.controls()],
            x: vec![0.0; d],
            h: vec![0.0; d],
            q: vec![0.0; d],
            k: vec![0.0; d],
            v: vec![0.0; d],
            att: vec![0.0; d],
            tmp: vec![0.0; d],
            hidden: vec![0.0; c.ff],
            scores: vec![0.0; n_enc],
            logits: vec![0.0; c.controls() * c.bins.count],
        }
    }

    /// `x += FF(LN(x))`.
    #[inline(always)]
    fn feed_forward<const FMA: bool, T: Tokens>(ln: &Ln, ff: &Ff, t: &mut T) {
        each!(t, s, ln.apply::<FMA>(&s.x, &mut s.tmp, &mut s.h));
        t.lin::<FMA>(&ff.fc1, Buf::H, Buf::Hidden);
        each!(t, s, {
            for v in s.hidden.iter_mut() {
                *v = gelu::<FMA>(*v);
            }
        });
        t.lin::<FMA>(&ff.fc2, Buf::Hidden, Buf::Tmp);
        each!(t, s, add(&mut s.x, &s.tmp));
    }

    /// Runs the embedded encoder token in `s.x` (position `s.n_enc`) of every state through
    /// the encoder and appends its cross-attention keys and values.
    #[inline(always)]
    fn encode<const FMA: bool, T: Tokens>(&self, t: &mut T) {
        let d = self.config.d_model;
        let heads = self.config.heads;
        each!(t, s, {
            let p = s.n_enc;
            add(&mut s.x, &self.enc_pos[p * d..(p + 1) * d]);
        });
        for (l, blk) in self.enc.iter().enumerate() {
            each!(t, s, blk.ln1.apply::<FMA>(&s.x, &mut s.tmp, &mut s.h));
            t.lin::<FMA>(&blk.attn.q, Buf::H, Buf::Q);
            t.lin::<FMA>(&blk.attn.k, Buf::H, Buf::K);
            t.lin::<FMA>(&blk.attn.v, Buf::H, Buf::V);
            each!(t, s, {
                let p = s.n_enc;
                s.enc[l].put(p, &s.k, &s.v);
                attend::<FMA>(&s.q, &s.enc[l], p + 1, heads, &mut s.scores, &mut s.att);
            });
            t.lin::<FMA>(&blk.attn.o, Buf::Att, Buf::Tmp);
            each!(t, s, add(&mut s.x, &s.tmp));
            Self::feed_forward::<FMA, T>(&blk.ln2, &blk.ff, t);
        }
        each!(t, s, self.enc_ln.apply::<FMA>(&s.x, &mut s.tmp, &mut s.h));
        for (l, blk) in self.dec.iter().enumerate() {
            t.lin::<FMA>(&blk.cross_attn.k, Buf::H, Buf::K);
            t.lin::<FMA>(&blk.cross_attn.v, Buf::H, Buf::V);
            each!(t, s, {
                let p = s.n_enc;
                s.cross[l].put(p, &s.k, &s.v);
            });
        }
        each!(t, s, s.n_enc += 1);
    }

    /// The body of [`FastNet::start`].
    #[inline(always)]
    fn start_body<const FMA: bool>(&self, s: &mut FastState, rho0: &[f32; 8]) {
        self.enc_init.apply::<FMA>(rho0, &mut s.x);
        self.encode::<FMA, _>(&mut One(s));
    }

    /// One step of every state (its `in_dr` and `in_tok` set, its checks passed).
    #[inline(always)]
    fn step_body<const FMA: bool, T: Tokens>(&self, t: &mut T) {
        let c = &self.config;
        let d = c.d_model;
        let scale = c.dr_scale as f32;
        each!(t, s, {
            for v in s.in_dr.iter_mut() {
                *v *= scale;
            }
            self.enc_dr.apply::<FMA>(&s.in_dr, &mut s.x);
        });
        self.encode::<FMA, T>(t);
        each!(t, s, {
            // The sum of every control's token embedding, then the position (candle's order).
            let p = s.in_tok[0];
            s.x.copy_from_slice(&self.tok[0][p * d..(p + 1) * d]);
            for (table, &p) in self.tok.iter().zip(&s.in_tok).skip(1) {
                add(&mut s.x, &table[p * d..(p + 1) * d]);
            }
            let k = s.n_dec;
            add(&mut s.x, &self.dec_pos[k * d..(k + 1) * d]);
        });
        for (l, blk) in self.dec.iter().enumerate() {
            each!(t, s, blk.ln1.apply::<FMA>(&s.x, &mut s.tmp, &mut s.h));
            t.lin::<FMA>(&blk.self_attn.q, Buf::H, Buf::Q);
            t.lin::<FMA>(&blk.self_attn.k, Buf::H, Buf::K);
            t.lin::<FMA>(&blk.self_attn.v, Buf::H, Buf::V);
            each!(t, s, {
                let k = s.n_dec;
                s.dec[l].put(k, &s.k, &s.v);
                attend::<FMA>(&s.q, &s.dec[l], k + 1, c.heads, &mut s.scores, &mut s.att);
            });
            t.lin::<FMA>(&blk.self_attn.o, Buf::Att, Buf::Tmp);
            each!(t, s, {
                add(&mut s.x, &s.tmp);
                blk.ln2.apply::<FMA>(&s.x, &mut s.tmp, &mut s.h);
            });
            t.lin::<FMA>(&blk.cross_attn.q, Buf::H, Buf::Q);
            each!(t, s, {
                let k = s.n_dec;
                attend::<FMA>(&s.q, &s.cross[l], k + 2, c.heads, &mut s.scores, &mut s.att);
            });
            t.lin::<FMA>(&blk.cross_attn.o, Buf::Att, Buf::Tmp);
            each!(t, s, add(&mut s.x, &s.tmp));
            Self::feed_forward::<FMA, T>(&blk.ln3, &blk.ff, t);
        }
        each!(t, s, self.dec_ln.apply::<FMA>(&s.x, &mut s.tmp, &mut s.h));
        t.lin::<FMA>(&self.head, Buf::H, Buf::Logits);
        each!(t, s, s.n_dec += 1);
    }

    /// [`FastNet::start_body`] compiled for AVX2 + FMA.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    fn start_avx2(&self, s: &mut FastState, rho0: &[f32; 8]) {
        self.start_body::<true>(s, rho0)
    }

    /// [`FastNet::step_body`] compiled for AVX2 + FMA.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    fn step_avx2<T: Tokens>(&self, t: &mut T) {
        self.step_body::<true, T>(t)
    }

    /// Runs [`FastNet::step_body`] on this network's instruction set.
    fn run_step<T: Tokens>(&self, t: &mut T) {
        #[cfg(target_arch = "x86_64")]
        if self.simd == Simd::Avx2Fma {
            // SAFETY: `simd` is `Avx2Fma` only when the CPU reported avx2 and fma
            // (`Simd::detect`, checked again by `with_simd`).
            unsafe { self.step_avx2(t) };
            return;
        }
        self.step_body::<false, T>(t);
    }

    /// The decoder token of input `prev`: itself, or the start token without the control
    /// input ([`ModelConfig::control_input`]).
    fn token(&self, prev: u32) -> usize {
        if self.config.control_input {
            prev as usize
        } else {
            self.config.bins.count
        }
    }

    /// Checks that state `s` can take a step of `input`, and sets the step's input.
    fn set_input(&self, s: &mut FastState, input: &StepInput) -> Result<()> {
        let c = &self.config;
        let t = s.n_dec;
        if t >= c.context || s.n_enc != t + 1 {
            return Err(LearningError::Config(format!(
                "step {t} is past the context of {} (or the episode was not started)",
                c.context
            )));
        }
        let (dr, prev) = (input.dr(), input.prev());
        if dr.len() != c.channels || prev.len() != c.controls() {
            return Err(LearningError::Config(format!(
                "the network reads {} record increments and {} control tokens per step, got {} and {}",
                c.channels,
                c.controls(),
                dr.len(),
                prev.len()
            )));
        }
        if let Some(p) = prev.iter().find(|&&p| p as usize > c.bins.count) {
            return Err(LearningError::Config(format!("token {p} out of range")));
        }
        s.in_dr.copy_from_slice(dr);
        for (slot, &p) in s.in_tok.iter_mut().zip(prev) {
            *slot = self.token(p);
        }
        Ok(())
    }

    /// [`FastNet::step_input`] for several episodes at once: state `states[i]` takes the step
    /// of `inputs[i]`. Every weight is read once per group of four episodes instead of once per
    /// episode; the logits are bit-identical to stepping each state alone. Checks every state
    /// before stepping any (a refused batch leaves the caches as they were).
    pub fn step_batch(
        &self,
        states: &mut [&mut FastState],
        inputs: &[StepInput],
        scratch: &mut BatchScratch,
    ) -> Result<()> {
        if states.len() != inputs.len() {
            return Err(LearningError::Config(format!(
                "{} states for {} inputs",
                states.len(),
                inputs.len()
            )));
        }
        for (s, input) in states.iter_mut().zip(inputs) {
            self.set_input(s, input)?;
        }
        self.run_step(&mut Many {
            states,
            xs: &mut scratch.xs,
            ys: &mut scratch.ys,
        });
        Ok(())
    }

    /// Starts an episode from the initial-state features ([`crate::data::dataset::rho_features`]).
    pub fn start(&self, s: &mut FastState, rho0: &[f32; 8]) {
        s.n_enc = 0;
        s.n_dec = 0;
        #[cfg(target_arch = "x86_64")]
        if self.simd == Simd::Avx2Fma {
            // SAFETY: `simd` is `Avx2Fma` only when the CPU reported avx2 and fma
            // (`Simd::detect`, checked again by `with_simd`).
            unsafe { self.start_avx2(s, rho0) };
            return;
        }
        self.start_body::<false>(s, rho0);
    }

    /// Steps taken since [`FastNet::start`].
    pub fn steps(&self, s: &FastState) -> usize {
        s.n_dec
    }

    /// Step `t = steps()` of a network with one channel and one control: appends `dr_t`,
    /// decodes token `prev` (the bin held over interval `t`; `bins` at `t = 0`) and returns the
    /// logits of control `t`. An error past the context.
    pub fn step<'s>(&self, s: &'s mut FastState, dr: f32, prev: u32) -> Result<&'s [f32]> {
        self.step_input(s, &StepInput::one(dr, prev))
    }

    /// Step `t = steps()`: appends the step's record increments (one per channel), decodes its
    /// tokens (one per control: the bin held over interval `t`; `bins` at `t = 0`) and
    /// returns the logits of control `t`, one block of `bins` per control. An error past the
    /// context, or for another number of increments or tokens than the network's.
    pub fn step_input<'s>(&self, s: &'s mut FastState, input: &StepInput) -> Result<&'s [f32]> {
        self.set_input(s, input)?;
        self.run_step(&mut One(s));
        Ok(&s.logits)
    }

    /// The logits of the last step.
    pub fn logits<'s>(&self, s: &'s FastState) -> &'s [f32] {
        &s.logits
    }
}

#[cfg(test)]
mod tests;
