//! [`TransformerPolicy`]: the trained [`PolicyNet`] as a [`controller_node::Policy`], run by a
//! lean incremental f32 path ([`FastNet`]) with key/value caches, so that a step costs
//! O(context) instead of a full forward pass.
//!
//! On `reset` the initial-state token is encoded; `act(step t, dr_t, applied)` appends the
//! encoder token of `dr_t` (its keys and values in every encoder layer, and the cross-attention
//! keys and values of its encoder output in every decoder layer), then decodes token `t` (the
//! bin of the control `applied` held over interval `t`, or the start token at `t = 0`) and
//! returns the centre of the argmax bin, clipped to the episode's bounds. This is the same
//! computation as [`PolicyNet::forward`] (the tests compare the logits).

use crate::config::{ModelConfig, Positions, sinusoids};
use crate::dataset::rho_features;
use crate::error::{LearningError, Result};
use crate::train::{CONFIG_FILE, WEIGHTS_FILE};
use candle_core::{Device, Tensor};
use candle_nn::VarMap;
use controller_node::{Observation, Policy, PolicyError};
use physics::{EpisodeSpec, ModelSpec};
use std::collections::HashMap;
use std::path::Path;

/// `sum a_i b_i` with eight independent accumulators (vectorises without `unsafe`).
#[inline(always)]
fn dot(a: &[f32], b: &[f32]) -> f32 {
    let ca = a.chunks_exact(8);
    let cb = b.chunks_exact(8);
    let (ra, rb) = (ca.remainder(), cb.remainder());
    let mut acc = [0.0f32; 8];
    for (x, y) in ca.zip(cb) {
        for i in 0..8 {
            acc[i] += x[i] * y[i];
        }
    }
    let mut s = (acc[0] + acc[4]) + (acc[1] + acc[5]) + ((acc[2] + acc[6]) + (acc[3] + acc[7]));
    for (x, y) in ra.iter().zip(rb) {
        s += x * y;
    }
    s
}

/// `y += a x`.
#[inline(always)]
fn axpy(a: f32, x: &[f32], y: &mut [f32]) {
    for (yi, xi) in y.iter_mut().zip(x) {
        *yi += a * xi;
    }
}

/// candle's tanh-form GELU, `0.5 v (1 + tanh(u))` with `u = sqrt(2/pi) v (1 + 0.044715 v^2)`,
/// evaluated as the equal `v / (1 + exp(-2u))` (one `exp` instead of a `tanh`).
#[inline(always)]
fn gelu(v: f32) -> f32 {
    const SQRT_TWO_OVER_PI: f32 = 0.797_884_6;
    let u = SQRT_TWO_OVER_PI * v * (1.0 + 0.044715 * v * v);
    v / (1.0 + (-2.0 * u).exp())
}

/// A linear layer, weight row-major `[n_out, n_in]` as in candle.
#[derive(Clone, Debug)]
struct Lin {
    w: Vec<f32>,
    b: Vec<f32>,
    n_in: usize,
}

impl Lin {
    fn new(w: Vec<f32>, b: Vec<f32>, n_in: usize) -> Self {
        Self { w, b, n_in }
    }

    /// `y = W x + b`.
    #[inline(always)]
    fn apply(&self, x: &[f32], y: &mut [f32]) {
        for ((yo, row), bo) in y
            .iter_mut()
            .zip(self.w.chunks_exact(self.n_in))
            .zip(&self.b)
        {
            *yo = bo + dot(row, x);
        }
    }
}

#[derive(Clone, Debug)]
struct Ln {
    w: Vec<f32>,
    b: Vec<f32>,
    eps: f32,
}

impl Ln {
    #[inline(always)]
    fn apply(&self, x: &[f32], y: &mut [f32]) {
        let n = x.len() as f32;
        let mean = x.iter().sum::<f32>() / n;
        let var = x.iter().map(|v| (v - mean) * (v - mean)).sum::<f32>() / n;
        let inv = 1.0 / (var + self.eps).sqrt();
        for i in 0..x.len() {
            y[i] = (x[i] - mean) * inv * self.w[i] + self.b[i];
        }
    }
}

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

/// Keys, values and scratch of one episode of a [`FastNet`].
#[derive(Clone, Debug)]
pub struct FastState {
    enc_k: Vec<Vec<f32>>,
    enc_v: Vec<Vec<f32>>,
    cross_k: Vec<Vec<f32>>,
    cross_v: Vec<Vec<f32>>,
    dec_k: Vec<Vec<f32>>,
    dec_v: Vec<Vec<f32>>,
    n_enc: usize,
    n_dec: usize,
    x: Vec<f32>,
    h: Vec<f32>,
    q: Vec<f32>,
    att: Vec<f32>,
    tmp: Vec<f32>,
    hidden: Vec<f32>,
    scores: Vec<f32>,
    logits: Vec<f32>,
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

impl FastNet {
    /// The network of `config` from named tensors (the names of [`crate::transformer`]).
    pub fn from_tensors(config: &ModelConfig, map: &HashMap<String, Tensor>) -> Result<Self> {
        config.validate()?;
        let d = config.d_model;
        let eps = config.layer_norm_eps as f32;
        let lin = |name: &str, n_in: usize, n_out: usize| -> Result<Lin> {
            Ok(Lin::new(
                weights(map, &format!("{name}.weight"), &[n_out, n_in])?,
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

    /// Its configuration.
    pub fn config(&self) -> &ModelConfig {
        &self.config
    }

    /// Empty caches for one episode of up to `context` steps.
    pub fn new_state(&self) -> FastState {
        let c = &self.config;
        let d = c.d_model;
        let n_enc = c.context + 1;
        let v = |layers: usize, n: usize| vec![vec![0.0f32; n * d]; layers];
        FastState {
            enc_k: v(c.encoder_layers, n_enc),
            enc_v: v(c.encoder_layers, n_enc),
            cross_k: v(c.decoder_layers, n_enc),
            cross_v: v(c.decoder_layers, n_enc),
            dec_k: v(c.decoder_layers, c.context),
            dec_v: v(c.decoder_layers, c.context),
            n_enc: 0,
            n_dec: 0,
            x: vec![0.0; d],
            h: vec![0.0; d],
            q: vec![0.0; d],
            att: vec![0.0; d],
            tmp: vec![0.0; d],
            hidden: vec![0.0; c.ff],
            scores: vec![0.0; n_enc],
            logits: vec![0.0; c.bins.count],
        }
    }

    /// Multi-head attention of the query `q` over the first `n` cached keys and values;
    /// result in `out`.
    #[inline(always)]
    fn attend(
        &self,
        q: &[f32],
        k: &[f32],
        v: &[f32],
        n: usize,
        scores: &mut [f32],
        out: &mut [f32],
    ) {
        let d = self.config.d_model;
        let dh = self.config.head_dim();
        let scale = 1.0 / (dh as f32).sqrt();
        out.fill(0.0);
        for h in 0..self.config.heads {
            let qh = &q[h * dh..(h + 1) * dh];
            let mut max = f32::NEG_INFINITY;
            for j in 0..n {
                let s = dot(qh, &k[j * d + h * dh..j * d + (h + 1) * dh]) * scale;
                scores[j] = s;
                max = max.max(s);
            }
            let mut sum = 0.0f32;
            for s in scores[..n].iter_mut() {
                *s = (*s - max).exp();
                sum += *s;
            }
            let inv = 1.0 / sum;
            let oh = &mut out[h * dh..(h + 1) * dh];
            for j in 0..n {
                axpy(
                    scores[j] * inv,
                    &v[j * d + h * dh..j * d + (h + 1) * dh],
                    oh,
                );
            }
        }
    }

    /// `x += FF(LN(x))`.
    #[inline(always)]
    fn feed_forward(ln: &Ln, ff: &Ff, s: &mut FastState) {
        ln.apply(&s.x, &mut s.h);
        ff.fc1.apply(&s.h, &mut s.hidden);
        for v in s.hidden.iter_mut() {
            *v = gelu(*v);
        }
        ff.fc2.apply(&s.hidden, &mut s.tmp);
        for (x, t) in s.x.iter_mut().zip(&s.tmp) {
            *x += t;
        }
    }

    /// Runs the embedded encoder token in `s.x` (position `s.n_enc`) through the encoder and
    /// appends its cross-attention keys and values.
    #[inline(always)]
    fn encode(&self, s: &mut FastState) {
        let d = self.config.d_model;
        let p = s.n_enc;
        for (x, pe) in s.x.iter_mut().zip(&self.enc_pos[p * d..(p + 1) * d]) {
            *x += pe;
        }
        for (l, blk) in self.enc.iter().enumerate() {
            blk.ln1.apply(&s.x, &mut s.h);
            blk.attn.q.apply(&s.h, &mut s.q);
            blk.attn.k.apply(&s.h, &mut s.enc_k[l][p * d..(p + 1) * d]);
            blk.attn.v.apply(&s.h, &mut s.enc_v[l][p * d..(p + 1) * d]);
            self.attend(
                &s.q,
                &s.enc_k[l],
                &s.enc_v[l],
                p + 1,
                &mut s.scores,
                &mut s.att,
            );
            blk.attn.o.apply(&s.att, &mut s.tmp);
            for (x, t) in s.x.iter_mut().zip(&s.tmp) {
                *x += t;
            }
            Self::feed_forward(&blk.ln2, &blk.ff, s);
        }
        self.enc_ln.apply(&s.x, &mut s.h);
        for (l, blk) in self.dec.iter().enumerate() {
            blk.cross_attn
                .k
                .apply(&s.h, &mut s.cross_k[l][p * d..(p + 1) * d]);
            blk.cross_attn
                .v
                .apply(&s.h, &mut s.cross_v[l][p * d..(p + 1) * d]);
        }
        s.n_enc += 1;
    }

    /// Starts an episode from the initial-state features ([`rho_features`]).
    pub fn start(&self, s: &mut FastState, rho0: &[f32; 8]) {
        s.n_enc = 0;
        s.n_dec = 0;
        self.enc_init.apply(rho0, &mut s.x);
        self.encode(s);
    }

    /// Steps taken since [`FastNet::start`].
    pub fn steps(&self, s: &FastState) -> usize {
        s.n_dec
    }

    /// Step `t = steps()`: appends `dr_t`, decodes token `prev` (the bin held over interval
    /// `t`; `bins` at `t = 0`) and returns the logits of control `t`. An error past the context.
    pub fn step<'s>(&self, s: &'s mut FastState, dr: f32, prev: u32) -> Result<&'s [f32]> {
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
        self.step_inner(s, dr, prev as usize);
        Ok(&s.logits)
    }

    /// The body of [`FastNet::step`] after its checks.
    #[inline(always)]
    fn step_inner(&self, s: &mut FastState, dr: f32, p: usize) {
        let c = &self.config;
        let d = c.d_model;
        let t = s.n_dec;
        self.enc_dr.apply(&[dr * c.dr_scale as f32], &mut s.x);
        self.encode(s);
        for i in 0..d {
            s.x[i] = self.tok[p * d + i] + self.dec_pos[t * d + i];
        }
        for (l, blk) in self.dec.iter().enumerate() {
            blk.ln1.apply(&s.x, &mut s.h);
            blk.self_attn.q.apply(&s.h, &mut s.q);
            blk.self_attn
                .k
                .apply(&s.h, &mut s.dec_k[l][t * d..(t + 1) * d]);
            blk.self_attn
                .v
                .apply(&s.h, &mut s.dec_v[l][t * d..(t + 1) * d]);
            self.attend(
                &s.q,
                &s.dec_k[l],
                &s.dec_v[l],
                t + 1,
                &mut s.scores,
                &mut s.att,
            );
            blk.self_attn.o.apply(&s.att, &mut s.tmp);
            for (x, v) in s.x.iter_mut().zip(&s.tmp) {
                *x += v;
            }
            blk.ln2.apply(&s.x, &mut s.h);
            blk.cross_attn.q.apply(&s.h, &mut s.q);
            self.attend(
                &s.q,
                &s.cross_k[l],
                &s.cross_v[l],
                t + 2,
                &mut s.scores,
                &mut s.att,
            );
            blk.cross_attn.o.apply(&s.att, &mut s.tmp);
            for (x, v) in s.x.iter_mut().zip(&s.tmp) {
                *x += v;
            }
            Self::feed_forward(&blk.ln3, &blk.ff, s);
        }
        self.dec_ln.apply(&s.x, &mut s.h);
        self.head.apply(&s.h, &mut s.logits);
        s.n_dec += 1;
    }
}

/// The transformer feedback policy (name `transformer`): see the module documentation.
#[derive(Clone, Debug)]
pub struct TransformerPolicy {
    net: FastNet,
    state: FastState,
    bounds: Option<(f64, f64)>,
}

impl TransformerPolicy {
    /// The policy of a network.
    pub fn new(net: FastNet) -> Self {
        let state = net.new_state();
        Self {
            net,
            state,
            bounds: None,
        }
    }

    /// Loads a checkpoint folder ([`CONFIG_FILE`] and [`WEIGHTS_FILE`], as written by
    /// [`crate::train::save_checkpoint`]).
    pub fn load(dir: impl AsRef<Path>) -> Result<Self> {
        let dir = dir.as_ref();
        let cfg = ModelConfig::load(dir.join(CONFIG_FILE))?;
        Ok(Self::new(FastNet::load(&cfg, dir.join(WEIGHTS_FILE))?))
    }

    /// The network.
    pub fn net(&self) -> &FastNet {
        &self.net
    }

    /// The logits of the last step.
    pub fn last_logits(&self) -> &[f32] {
        &self.state.logits
    }
}

fn unsupported(reason: String) -> PolicyError {
    PolicyError::Unsupported {
        policy: "transformer".into(),
        reason,
    }
}

impl Policy for TransformerPolicy {
    fn name(&self) -> &str {
        "transformer"
    }

    fn reset(&mut self, spec: &EpisodeSpec) -> controller_node::Result<()> {
        self.bounds = None;
        spec.validate()?;
        if !matches!(spec.model, ModelSpec::Qubit(_)) {
            return Err(unsupported(format!(
                "trained for the qubit, not {}",
                spec.model.name()
            )));
        }
        if spec.steps > self.net.config.context {
            return Err(unsupported(format!(
                "{} steps exceed the context of {}",
                spec.steps, self.net.config.context
            )));
        }
        let rho0 =
            rho_features(&spec.initial.to_state()?).map_err(|e| unsupported(e.to_string()))?;
        self.net.start(&mut self.state, &rho0);
        self.bounds = Some((spec.lambda_min, spec.lambda_max));
        Ok(())
    }

    fn act(&mut self, obs: &Observation<'_>) -> controller_node::Result<f64> {
        let (lo, hi) = self
            .bounds
            .ok_or_else(|| PolicyError::NotReset("transformer".into()))?;
        let bins = self.net.config.bins;
        let t = self.net.steps(&self.state);
        if obs.step != t as u64 || obs.dr.len() != 1 {
            return Err(unsupported(format!(
                "expected step {t} with one record increment, got step {} with {}",
                obs.step,
                obs.dr.len()
            )));
        }
        let prev = if t == 0 {
            bins.count as u32
        } else {
            bins.index(obs.applied) as u32
        };
        let logits = self
            .net
            .step(&mut self.state, obs.dr[0] as f32, prev)
            .map_err(|e| unsupported(e.to_string()))?;
        let mut best = 0;
        for (k, &v) in logits.iter().enumerate() {
            if v > logits[best] {
                best = k;
            }
        }
        Ok(bins.centre(best).clamp(lo, hi))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::transformer::{DTYPE, PolicyNet};
    use candle_nn::VarBuilder;

    #[test]
    fn incremental_path_equals_the_full_forward_pass() {
        for positions in [Positions::Learned, Positions::Sinusoidal] {
            let cfg = ModelConfig {
                context: 40,
                positions,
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
            let fast = FastNet::from_varmap(&cfg, &vm).unwrap();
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
                "{positions:?}: max |logit difference| = {worst}"
            );
            // Past the context is an error, not a panic.
            assert!(fast.step(&mut s, 0.0, 0).is_err());
        }
    }
}
