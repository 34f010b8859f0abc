//! The per-episode state of [`super::FastNet`]: key/value caches, scratch vectors, and the
//! [`Tokens`] of one step (one episode's or several episodes' at once).

use crate::kernels::Lin;

/// A key/value cache of one attention layer: keys `[d][cap]` (transposed), values `[cap][d]`.
#[derive(Clone, Debug)]
pub(super) struct Cache {
    pub(super) kt: Vec<f32>,
    pub(super) v: Vec<f32>,
    pub(super) cap: usize,
}

impl Cache {
    pub(super) fn new(cap: usize, d: usize) -> Self {
        Self {
            kt: vec![0.0; cap * d],
            v: vec![0.0; cap * d],
            cap,
        }
    }

    /// Stores key `k` and value `v` at position `p`.
    #[inline(always)]
    pub(super) fn put(&mut self, p: usize, k: &[f32], v: &[f32]) {
        for (c, kc) in k.iter().enumerate() {
            self.kt[c * self.cap + p] = *kc;
        }
        let d = v.len();
        self.v[p * d..(p + 1) * d].copy_from_slice(v);
    }
}

/// Keys, values and scratch of one episode of a [`super::FastNet`].
#[derive(Clone, Debug)]
pub struct FastState {
    pub(super) enc: Vec<Cache>,
    pub(super) cross: Vec<Cache>,
    pub(super) dec: Vec<Cache>,
    pub(super) n_enc: usize,
    pub(super) n_dec: usize,
    /// The record increments (one per channel) and decoder tokens (one per control) of the
    /// step being taken.
    pub(super) in_dr: Vec<f32>,
    pub(super) in_tok: Vec<usize>,
    pub(super) x: Vec<f32>,
    pub(super) h: Vec<f32>,
    pub(super) q: Vec<f32>,
    pub(super) k: Vec<f32>,
    pub(super) v: Vec<f32>,
    pub(super) att: Vec<f32>,
    pub(super) tmp: Vec<f32>,
    pub(super) hidden: Vec<f32>,
    pub(super) scores: Vec<f32>,
    pub(super) logits: Vec<f32>,
}

/// One step's input to [`super::FastNet`]: the record increments of the interval, one per
/// channel (at most [`physics::models::MAX_CHANNELS`]), and the decoder tokens, one per control
/// (at most [`physics::MAX_CONTROLS`]: the bin of the control held over the interval, or the
/// start token `bins` at the first step). A small `Copy` value.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StepInput {
    dr: [f32; physics::models::MAX_CHANNELS],
    prev: [u32; physics::MAX_CONTROLS],
    channels: u8,
    controls: u8,
}

impl StepInput {
    /// The input of a network with one channel and one control.
    pub fn one(dr: f32, prev: u32) -> Self {
        let mut out = Self {
            dr: [0.0; physics::models::MAX_CHANNELS],
            prev: [0; physics::MAX_CONTROLS],
            channels: 1,
            controls: 1,
        };
        out.dr[0] = dr;
        out.prev[0] = prev;
        out
    }

    /// The input of `dr` and `prev`; `None` when either is empty or longer than the most a
    /// network reads.
    pub fn new(dr: &[f32], prev: &[u32]) -> Option<Self> {
        let (c, m) = (dr.len(), prev.len());
        if c == 0 || c > physics::models::MAX_CHANNELS || m == 0 || m > physics::MAX_CONTROLS {
            return None;
        }
        let mut out = Self {
            dr: [0.0; physics::models::MAX_CHANNELS],
            prev: [0; physics::MAX_CONTROLS],
            channels: c as u8,
            controls: m as u8,
        };
        out.dr[..c].copy_from_slice(dr);
        out.prev[..m].copy_from_slice(prev);
        Some(out)
    }

    /// The record increments.
    pub fn dr(&self) -> &[f32] {
        &self.dr[..self.channels as usize]
    }

    /// The decoder tokens.
    pub fn prev(&self) -> &[u32] {
        &self.prev[..self.controls as usize]
    }
}

/// A scratch vector of [`FastState`], named for the linear layers that read and write it.
#[derive(Clone, Copy, Debug)]
pub(super) enum Buf {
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
    pub(super) fn buf(&mut self, b: Buf) -> &mut Vec<f32> {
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
pub(super) trait Tokens {
    /// `dst = lin(src)` in every state.
    fn lin<const FMA: bool>(&mut self, lin: &Lin, src: Buf, dst: Buf);
    /// Number of states.
    fn len(&self) -> usize;
    /// State `i`.
    fn state(&mut self, i: usize) -> &mut FastState;
}

/// One episode's state.
pub(super) struct One<'a>(pub(super) &'a mut FastState);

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
pub(super) struct Many<'a, 'b> {
    pub(super) states: &'a mut [&'b mut FastState],
    pub(super) xs: &'a mut Vec<f32>,
    pub(super) ys: &'a mut Vec<f32>,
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

/// Reusable stacked inputs and outputs of [`super::FastNet::step_batch`] (no allocation once warm).
#[derive(Clone, Debug, Default)]
pub struct BatchScratch {
    pub(super) xs: Vec<f32>,
    pub(super) ys: Vec<f32>,
}
