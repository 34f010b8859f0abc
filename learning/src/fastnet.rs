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
//! it ([`Simd`]).

use crate::config::{ModelConfig, Positions, sinusoids};
use crate::error::{LearningError, Result};
use crate::kernels::{Lin, Ln, Simd, axpy, exp, gelu, madd, max8, sum8};
use candle_core::{Device, Tensor};
use candle_nn::VarMap;
use std::collections::HashMap;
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
    tok: Vec<f32>,
    dec_pos: Vec<f32>,
    dec: Vec<DecBlock>,
    dec_ln: Ln,
    head: Lin,
}

/// A key/value cache of one attention layer: keys `[d][cap]` (transposed), values `[cap][d]`.
#[derive(Clone, Debug)]
struct Cache {
    kt: Vec<f32>,
    v: Vec<f32>,
    cap: usize,
}

impl Cache {
    fn new(cap: usize, d: usize) -> Self {
        Self {
            kt: vec![0.0; cap * d],
            v: vec![0.0; cap * d],
            cap,
        }
    }

    /// Stores key `k` and value `v` at position `p`.
    #[inline(always)]
    fn put(&mut self, p: usize, k: &[f32], v: &[f32]) {
        for (c, kc) in k.iter().enumerate() {
            self.kt[c * self.cap + p] = *kc;
        }
        let d = v.len();
        self.v[p * d..(p + 1) * d].copy_from_slice(v);
    }
}

/// Keys, values and scratch of one episode of a [`FastNet`].
#[derive(Clone, Debug)]
pub struct FastState {
    enc: Vec<Cache>,
    cross: Vec<Cache>,
    dec: Vec<Cache>,
    n_enc: usize,
    n_dec: usize,
    /// The record increment and decoder token of the step being taken.
    in_dr: f32,
    in_tok: usize,
    x: Vec<f32>,
    h: Vec<f32>,
    q: Vec<f32>,
    k: Vec<f32>,
    v: Vec<f32>,
    att: Vec<f32>,
    tmp: Vec<f32>,
    hidden: Vec<f32>,
    scores: Vec<f32>,
    logits: Vec<f32>,
}

/// A scratch vector of [`FastState`], named for the linear layers that read and write it.
#[derive(Clone, Copy, Debug)]
enum Buf {
    H,
    Q,
    K,
    V,
    Att,
    Tmp,
    Hidden,
    Logits,
}

impl FastState {
    /// The scratch vector `b`.
    #[inline(always)]
    fn buf(&mut self, b: Buf) -> &mut Vec<f32> {
        match b {
            Buf::H => &mut self.h,
            Buf::Q => &mut self.q,
            Buf::K => &mut self.k,
            Buf::V => &mut self.v,
            Buf::Att => &mut self.att,
            Buf::Tmp => &mut self.tmp,
            Buf::Hidden => &mut self.hidden,
            Buf::Logits => &mut self.logits,
        }
    }
}

/// The tokens of one incremental step: one episode's ([`One`]) or several episodes' at once
/// ([`Many`], whose linear layers read each weight once for four episodes). The step is
/// written once, over this trait.
trait Tokens {
    /// `dst = lin(src)` in every state.
    fn lin<const FMA: bool>(&mut self, lin: &Lin, src: Buf, dst: Buf);
    /// Number of states.
    fn len(&self) -> usize;
    /// State `i`.
    fn state(&mut self, i: usize) -> &mut FastState;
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

/// One episode's state.
struct One<'a>(&'a mut FastState);

impl Tokens for One<'_> {
    #[inline(always)]
    fn lin<const FMA: bool>(&mut self, lin: &Lin, src: Buf, dst: Buf) {
        // Moving the source out (a pointer swap, no allocation) frees the destination's borrow.
        let x = std::mem::take(self.0.buf(src));
        lin.apply::<FMA>(&x, self.0.buf(dst));
        *self.0.buf(src) = x;
    }

    #[inline(always)]
    fn len(&self) -> usize {
        1
    }

    #[inline(always)]
    fn state(&mut self, _: usize) -> &mut FastState {
        self.0
    }
}

/// Several episodes' states and the stacked inputs and outputs of their linear layers.
struct Many<'a, 'b> {
    states: &'a mut [&'b mut FastState],
    xs: &'a mut Vec<f32>,
    ys: &'a mut Vec<f32>,
}

impl Tokens for Many<'_, '_> {
    #[inline(always)]
    fn lin<const FMA: bool>(&mut self, lin: &Lin, src: Buf, dst: Buf) {
        self.xs.clear();
        for s in self.states.iter_mut() {
            self.xs.extend_from_slice(s.buf(src));
        }
        let n_out = lin.n_out();
        self.ys.resize(self.states.len() * n_out, 0.0);
        lin.apply_batch::<FMA>(self.xs, self.ys);
        for (s, y) in self.states.iter_mut().zip(self.ys.chunks_exact(n_out)) {
            s.buf(dst).copy_from_slice(y);
        }
    }

    #[inline(always)]
    fn len(&self) -> usize {
        self.states.len()
    }

    #[inline(always)]
    fn state(&mut self, i: usize) -> &mut FastState {
        self.states[i]
    }
}

/// Reusable stacked inputs and outputs of [`FastNet::step_batch`] (no allocation once warm).
#[derive(Clone, Debug, Default)]
pub struct BatchScratch {
    xs: Vec<f32>,
    ys: Vec<f32>,
}

fn weights(map: &HashMap<String, Tensor>, name: &str, shape: &[usize]) -> Result<Vec<f32>> {
    let t = map
        .get(name)
        .ok_or_else(|| LearningError::Config(format!("weight {name} is missing")))?;
    if t.dims() != shape {
        return Err(LearningError::Config(format!(
            "weight {name} has shape {:?}, expected {shape:?}",
            t.dims()
        )));
    }
    Ok(t.flatten_all()?
        .to_dtype(candle_core::DType::F32)?
        .to_vec1::<f32>()?)
}

/// `scores[j..j + B] = scale * sum_c q_c kt[c][j..j + B]`, the `B` sums kept in registers.
#[inline(always)]
fn score_block<const FMA: bool, const B: usize>(
    q: &[f32],
    rows: &[f32],
    cap: usize,
    j: usize,
    scale: f32,
    scores: &mut [f32],
) {
    let mut acc = [0.0f32; B];
    for (row, &qc) in rows.chunks_exact(cap).zip(q) {
        let r = &row[j..j + B];
        for k in 0..B {
            acc[k] = madd::<FMA>(r[k], qc, acc[k]);
        }
    }
    for (s, a) in scores[j..j + B].iter_mut().zip(&acc) {
        *s = a * scale;
    }
}

/// `out = sum_j p_j v_j` over rows `v_j = values[j d + off..][..DH]`, the `DH` sums kept in
/// registers.
#[inline(always)]
fn mix_values<const FMA: bool, const DH: usize>(
    p: &[f32],
    values: &[f32],
    d: usize,
    off: usize,
    out: &mut [f32],
) {
    let mut acc = [0.0f32; DH];
    for (&pj, row) in p.iter().zip(values.chunks_exact(d)) {
        let v = &row[off..off + DH];
        for k in 0..DH {
            acc[k] = madd::<FMA>(v[k], pj, acc[k]);
        }
    }
    out[..DH].copy_from_slice(&acc);
}

/// Multi-head attention of `q` over the first `n` positions of `cache`; result in `out`.
#[inline(always)]
fn attend<const FMA: bool>(
    q: &[f32],
    cache: &Cache,
    n: usize,
    heads: usize,
    scores: &mut [f32],
    out: &mut [f32],
) {
    let d = q.len();
    let dh = d / heads;
    let cap = cache.cap;
    let scale = 1.0 / (dh as f32).sqrt();
    let scores = &mut scores[..n];
    for h in 0..heads {
        let qh = &q[h * dh..(h + 1) * dh];
        let rows = &cache.kt[h * dh * cap..(h + 1) * dh * cap];
        let mut j = 0;
        while j + 32 <= n {
            score_block::<FMA, 32>(qh, rows, cap, j, scale, scores);
            j += 32;
        }
        while j + 8 <= n {
            score_block::<FMA, 8>(qh, rows, cap, j, scale, scores);
            j += 8;
        }
        while j < n {
            score_block::<FMA, 1>(qh, rows, cap, j, scale, scores);
            j += 1;
        }
        let max = max8(scores);
        for s in scores.iter_mut() {
            *s = exp::<FMA>(*s - max);
        }
        let inv = 1.0 / sum8(scores);
        for s in scores.iter_mut() {
            *s *= inv;
        }
        let values = &cache.v[..n * d];
        let oh = &mut out[h * dh..(h + 1) * dh];
        match dh {
            8 => mix_values::<FMA, 8>(scores, values, d, h * dh, oh),
            16 => mix_values::<FMA, 16>(scores, values, d, h * dh, oh),
            32 => mix_values::<FMA, 32>(scores, values, d, h * dh, oh),
            64 => mix_values::<FMA, 64>(scores, values, d, h * dh, oh),
            _ => {
                oh.fill(0.0);
                for (j, &p) in scores.iter().enumerate() {
                    axpy::<FMA>(p, &values[j * d + h * dh..j * d + (h + 1) * dh], oh);
                }
            }
        }
    }
}

/// `x += y`.
#[inline(always)]
fn add(x: &mut [f32], y: &[f32]) {
    for (a, b) in x.iter_mut().zip(y) {
        *a += b;
    }
}

impl FastNet {
    /// The network of `config` from named tensors (the names of [`crate::transformer`]).
    pub fn from_tensors(config: &ModelConfig, map: &HashMap<String, Tensor>) -> Result<Self> {
        config.validate()?;
        let d = config.d_model;
        let eps = config.layer_norm_eps as f32;
        let lin = |name: &str, n_in: usize, n_out: usize| -> Result<Lin> {
            Ok(Lin::from_row_major(
                &weights(map, &format!("{name}.weight"), &[n_out, n_in])?,
                weights(map, &format!("{name}.bias"), &[n_out])?,
                n_in,
            ))
        };
        let ln = |name: &str| -> Result<Ln> {
            Ok(Ln {
                w: weights(map, &format!("{name}.weight"), &[d])?,
                b: weights(map, &format!("{name}.bias"), &[d])?,
                eps,
            })
        };
        let attn = |name: &str| -> Result<Attn> {
            Ok(Attn {
                q: lin(&format!("{name}.q"), d, d)?,
                k: lin(&format!("{name}.k"), d, d)?,
                v: lin(&format!("{name}.v"), d, d)?,
                o: lin(&format!("{name}.o"), d, d)?,
            })
        };
        let ff = |name: &str| -> Result<Ff> {
            Ok(Ff {
                fc1: lin(&format!("{name}.fc1"), d, config.ff)?,
                fc2: lin(&format!("{name}.fc2"), config.ff, d)?,
            })
        };
        let pos = |name: &str, n: usize| -> Result<Vec<f32>> {
            match config.positions {
                Positions::Learned => weights(map, &format!("{name}.weight"), &[n, d]),
                Positions::Sinusoidal => Ok(sinusoids(n, d)),
            }
        };
        let enc = (0..config.encoder_layers)
            .map(|i| {
                let p = format!("enc.layers.{i}");
                Ok(EncBlock {
                    ln1: ln(&format!("{p}.ln1"))?,
                    attn: attn(&format!("{p}.attn"))?,
                    ln2: ln(&format!("{p}.ln2"))?,
                    ff: ff(&format!("{p}.ff"))?,
                })
            })
            .collect::<Result<_>>()?;
        let dec = (0..config.decoder_layers)
            .map(|i| {
                let p = format!("dec.layers.{i}");
                Ok(DecBlock {
                    ln1: ln(&format!("{p}.ln1"))?,
                    self_attn: attn(&format!("{p}.self_attn"))?,
                    ln2: ln(&format!("{p}.ln2"))?,
                    cross_attn: attn(&format!("{p}.cross_attn"))?,
                    ln3: ln(&format!("{p}.ln3"))?,
                    ff: ff(&format!("{p}.ff"))?,
                })
            })
            .collect::<Result<_>>()?;
        Ok(Self {
            config: config.clone(),
            simd: Simd::detect(),
            enc_init: lin("enc.init", 8, d)?,
            enc_dr: lin("enc.dr", 1, d)?,
            enc_pos: pos("enc.pos", config.context + 1)?,
            enc,
            enc_ln: ln("enc.ln_f")?,
            tok: weights(map, "dec.tok.weight", &[config.bins.count + 1, d])?,
            dec_pos: pos("dec.pos", config.context)?,
            dec,
            dec_ln: ln("dec.ln_f")?,
            head: lin("dec.head", d, config.bins.count)?,
        })
    }

    /// The network of `config` from the variables of a [`VarMap`].
    pub fn from_varmap(config: &ModelConfig, varmap: &VarMap) -> Result<Self> {
        let map: HashMap<String, Tensor> = varmap
            .data()
            .lock()
            .map_err(|_| LearningError::Config("the VarMap lock is poisoned".into()))?
            .iter()
            .map(|(k, v)| (k.clone(), v.as_tensor().clone()))
            .collect();
        Self::from_tensors(config, &map)
    }

    /// The network of a safetensors weights file.
    pub fn load(config: &ModelConfig, weights: impl AsRef<Path>) -> Result<Self> {
        let map = candle_core::safetensors::load(weights.as_ref(), &Device::Cpu)?;
        Self::from_tensors(config, &map)
    }

    /// The network of safetensors bytes (e.g. weights embedded in a binary).
    pub fn load_bytes(config: &ModelConfig, bytes: &[u8]) -> Result<Self> {
        let map = candle_core::safetensors::load_buffer(bytes, &Device::Cpu)?;
        Self::from_tensors(config, &map)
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
            in_dr: 0.0,
            in_tok: 0,
            x: vec![0.0; d],
            h: vec![0.0; d],
            q: vec![0.0; d],
            k: vec![0.0; d],
            v: vec![0.0; d],
            att: vec![0.0; d],
            tmp: vec![0.0; d],
            hidden: vec![0.0; c.ff],
            scores: vec![0.0; n_enc],
            logits: vec![0.0; c.bins.count],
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
        each!(t, s, self.enc_dr.apply::<FMA>(&[s.in_dr * scale], &mut s.x));
        self.encode::<FMA, T>(t);
        each!(t, s, {
            let (p, k) = (s.in_tok, s.n_dec);
            for i in 0..d {
                s.x[i] = self.tok[p * d + i] + self.dec_pos[k * d + i];
            }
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

    /// Checks that state `s` can take a step with decoder token `prev`.
    fn check_step(&self, s: &FastState, prev: u32) -> Result<()> {
        let c = &self.config;
        let t = s.n_dec;
        if t >= c.context || s.n_enc != t + 1 {
            return Err(LearningError::Config(format!(
                "step {t} is past the context of {} (or the episode was not started)",
                c.context
            )));
        }
        if prev as usize > c.bins.count {
            return Err(LearningError::Config(format!("token {prev} out of range")));
        }
        Ok(())
    }

    /// [`FastNet::step`] for several episodes at once: state `states[i]` takes the step of
    /// `inputs[i] = (dr, prev)`. Every weight is read once per group of four episodes instead of
    /// once per episode; the logits are bit-identical to stepping each state alone. Checks every
    /// state before changing any.
    pub fn step_batch(
        &self,
        states: &mut [&mut FastState],
        inputs: &[(f32, u32)],
        scratch: &mut BatchScratch,
    ) -> Result<()> {
        if states.len() != inputs.len() {
            return Err(LearningError::Config(format!(
                "{} states for {} inputs",
                states.len(),
                inputs.len()
            )));
        }
        for (s, &(dr, prev)) in states.iter_mut().zip(inputs) {
            self.check_step(s, prev)?;
            s.in_dr = dr;
            s.in_tok = self.token(prev);
        }
        self.run_step(&mut Many {
            states,
            xs: &mut scratch.xs,
            ys: &mut scratch.ys,
        });
        Ok(())
    }

    /// Starts an episode from the initial-state features ([`crate::dataset::rho_features`]).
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

    /// Step `t = steps()`: appends `dr_t`, decodes token `prev` (the bin held over interval
    /// `t`; `bins` at `t = 0`) and returns the logits of control `t`. An error past the context.
    pub fn step<'s>(&self, s: &'s mut FastState, dr: f32, prev: u32) -> Result<&'s [f32]> {
        self.check_step(s, prev)?;
        s.in_dr = dr;
        s.in_tok = self.token(prev);
        self.run_step(&mut One(s));
        Ok(&s.logits)
    }

    /// The logits of the last step.
    pub fn logits<'s>(&self, s: &'s FastState) -> &'s [f32] {
        &s.logits
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::transformer::{DTYPE, PolicyNet};
    use candle_nn::VarBuilder;

    #[test]
    fn incremental_path_equals_the_full_forward_pass() {
        let mut sets = vec![Simd::Portable];
        if Simd::detect() == Simd::Avx2Fma {
            sets.push(Simd::Avx2Fma);
        } else {
            eprintln!("this CPU has no AVX2 + FMA: only the portable path is checked");
        }
        for (positions, control_input) in [
            (Positions::Learned, true),
            (Positions::Sinusoidal, true),
            (Positions::Learned, false),
        ] {
            let cfg = ModelConfig {
                context: 40,
                positions,
                control_input,
                ..ModelConfig::default()
            };
            let vm = VarMap::new();
            let net =
                PolicyNet::new(&cfg, VarBuilder::from_varmap(&vm, DTYPE, &Device::Cpu)).unwrap();
            let t = 40;
            let f = |k: usize| (((k as f64) * 0.754_877_7).fract() - 0.5) as f32;
            let rho0: [f32; 8] = std::array::from_fn(|k| f(k + 3));
            let dr: Vec<f32> = (0..t).map(|k| 0.4 * f(k + 50)).collect();
            let prev: Vec<u32> = std::iter::once(51)
                .chain((1..t).map(|k| ((k * 13) % 51) as u32))
                .collect();
            let dev = Device::Cpu;
            let full = net
                .forward(
                    &Tensor::from_vec(rho0.to_vec(), (1, 8), &dev).unwrap(),
                    &Tensor::from_vec(dr.clone(), (1, t), &dev).unwrap(),
                    &Tensor::from_vec(prev.clone(), (1, t), &dev).unwrap(),
                )
                .unwrap();
            let full: Vec<Vec<f32>> = full.squeeze(0).unwrap().to_vec2().unwrap();
            // Other decoder tokens change the logits only with the control input.
            let other: Vec<u32> = prev.iter().map(|&p| (p + 7) % 51).collect();
            let full_other: Vec<Vec<f32>> = net
                .forward(
                    &Tensor::from_vec(rho0.to_vec(), (1, 8), &dev).unwrap(),
                    &Tensor::from_vec(dr.clone(), (1, t), &dev).unwrap(),
                    &Tensor::from_vec(other, (1, t), &dev).unwrap(),
                )
                .unwrap()
                .squeeze(0)
                .unwrap()
                .to_vec2()
                .unwrap();
            assert_eq!(full == full_other, !control_input);
            for &simd in &sets {
                let fast = FastNet::from_varmap(&cfg, &vm)
                    .unwrap()
                    .with_simd(simd)
                    .unwrap();
                let mut s = fast.new_state();
                fast.start(&mut s, &rho0);
                let mut worst = 0.0f32;
                for k in 0..t {
                    let logits = fast.step(&mut s, dr[k], prev[k]).unwrap();
                    for (a, b) in logits.iter().zip(&full[k]) {
                        worst = worst.max((a - b).abs());
                    }
                }
                assert!(
                    worst <= 1e-5,
                    "{positions:?} {simd:?} control input {control_input}: max |logit difference| = {worst}"
                );
                // Past the context is an error, not a panic.
                assert!(fast.step(&mut s, 0.0, 0).is_err());
            }
        }
    }

    /// Seven episodes at different positions stepped together give the logits of stepping
    /// each alone, bit for bit, on every instruction set this CPU has; a bad input is refused
    /// before any state changes.
    #[test]
    fn batched_steps_equal_single_steps_bit_for_bit() {
        let cfg = ModelConfig {
            context: 30,
            ..ModelConfig::default()
        };
        let vm = VarMap::new();
        PolicyNet::new(&cfg, VarBuilder::from_varmap(&vm, DTYPE, &Device::Cpu)).unwrap();
        let mut sets = vec![Simd::Portable];
        if Simd::detect() == Simd::Avx2Fma {
            sets.push(Simd::Avx2Fma);
        }
        let f = |k: usize| (((k as f64) * 0.618_034).fract() - 0.5) as f32;
        for simd in sets {
            let net = FastNet::from_varmap(&cfg, &vm)
                .unwrap()
                .with_simd(simd)
                .unwrap();
            let n = 7;
            let mut alone: Vec<FastState> = (0..n).map(|_| net.new_state()).collect();
            let mut together: Vec<FastState> = (0..n).map(|_| net.new_state()).collect();
            for e in 0..n {
                let rho0: [f32; 8] = std::array::from_fn(|k| f(k + 10 * e));
                net.start(&mut alone[e], &rho0);
                net.start(&mut together[e], &rho0);
                // Episode e is e steps ahead.
                for k in 0..e {
                    let tok = if k == 0 { 51 } else { (k * 7 % 51) as u32 };
                    net.step(&mut alone[e], f(k + 100 * e), tok).unwrap();
                    net.step(&mut together[e], f(k + 100 * e), tok).unwrap();
                }
            }
            let mut scratch = BatchScratch::default();
            for round in 0..5 {
                let inputs: Vec<(f32, u32)> = (0..n)
                    .map(|e| {
                        let k = e + round;
                        (
                            f(k + 100 * e),
                            if k == 0 { 51 } else { (k * 7 % 51) as u32 },
                        )
                    })
                    .collect();
                for e in 0..n {
                    net.step(&mut alone[e], inputs[e].0, inputs[e].1).unwrap();
                }
                let mut refs: Vec<&mut FastState> = together.iter_mut().collect();
                net.step_batch(&mut refs, &inputs, &mut scratch).unwrap();
                for e in 0..n {
                    assert_eq!(
                        net.logits(&alone[e]),
                        net.logits(&together[e]),
                        "{simd:?} episode {e} round {round}"
                    );
                }
            }
            let mut refs: Vec<&mut FastState> = together.iter_mut().collect();
            let before: Vec<usize> = refs.iter().map(|s| net.steps(s)).collect();
            let bad: Vec<(f32, u32)> = (0..n)
                .map(|e| (0.0, if e == 3 { 999 } else { 0 }))
                .collect();
            assert!(net.step_batch(&mut refs, &bad, &mut scratch).is_err());
            let after: Vec<usize> = refs.iter().map(|s| net.steps(s)).collect();
            assert_eq!(before, after);
        }
    }
}
