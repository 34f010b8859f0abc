//! The replay buffer of the lowest-label rollouts ([`Buffer`]) and the optimiser that
//! trains the network on it ([`Trainer`]).

use super::rollout::Rollout;
use crate::decision::{DtBatch, DtConfig, DtNet};
use crate::error::{LearningError, Result};
use crate::training::optim::{ParamsRAdam, RAdam, clip_grad_norm};
use candle_core::{Device, Var};
use candle_nn::{Optimizer, VarMap};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

/// The rollouts of lowest label, at most `capacity` of them.
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
pub struct Buffer {
    /// Most rollouts kept.
    pub capacity: usize,
    /// Keep one rollout per action string (for open-loop labels, which depend on the string
    /// only).
    #[serde(default)]
    pub distinct: bool,
    /// Kept rollouts, lowest label first.
    pub items: Vec<Rollout>,
}

impl Buffer {
    /// An empty buffer.
    pub fn new(capacity: usize) -> Self {
        Self {
            capacity,
            distinct: false,
            items: Vec::new(),
        }
    }

    /// An empty buffer that keeps one rollout per action string (the oldest).
    pub fn distinct(capacity: usize) -> Self {
        Self {
            distinct: true,
            ..Self::new(capacity)
        }
    }

    /// Adds `new` and keeps the `capacity` lowest labels (a stable sort: among equal labels
    /// the older rollout stays; a distinct buffer drops the newer copies of a string).
    pub fn add(&mut self, new: Vec<Rollout>) {
        if self.distinct {
            let mut seen: std::collections::HashSet<Vec<u32>> =
                self.items.iter().map(|r| r.actions.clone()).collect();
            self.items
                .extend(new.into_iter().filter(|r| seen.insert(r.actions.clone())));
        } else {
            self.items.extend(new);
        }
        self.items.sort_by(|a, b| a.energy.total_cmp(&b.energy));
        self.items.truncate(self.capacity);
    }

    /// Mean label of the kept rollouts.
    pub fn mean_energy(&self) -> f64 {
        mean_sem(self.items.iter().map(|r| r.energy)).0
    }
}

pub use physics::stats::mean_sem;

/// The batch of buffer rows `idx`: every token carries its episode's normalised return.
pub fn batch_of(buf: &[Rollout], idx: &[usize], cfg: &DtConfig, g: f64) -> DtBatch {
    let l = cfg.decisions();
    let mut b = DtBatch {
        rows: idx.len(),
        len: l,
        ..DtBatch::default()
    };
    for &i in idx {
        let r = &buf[i];
        let ret = ((-r.energy / g - cfg.rtg_shift) / cfg.rtg_scale) as f32;
        b.rtg.extend(std::iter::repeat_n(ret, l));
        b.rec.extend_from_slice(&r.records);
        b.prev.push(cfg.bins.count as u32);
        b.prev.extend_from_slice(&r.actions[..l - 1]);
        b.target.extend_from_slice(&r.actions);
    }
    b
}

/// The optimiser state of a training run over a buffer.
pub struct Trainer {
    opt: RAdam,
    vars: Vec<Var>,
    rng: ChaCha8Rng,
    clip_norm: f64,
    batch: usize,
}

impl Trainer {
    /// RAdam at `lr` over the variables of `varmap` (in name order), batches drawn from
    /// ChaCha8 of `seed`.
    pub fn new(varmap: &VarMap, lr: f64, clip_norm: f64, batch: usize, seed: u64) -> Result<Self> {
        let mut named: Vec<(String, Var)> = varmap
            .data()
            .lock()
            .map_err(|_| LearningError::Config("the VarMap lock is poisoned".into()))?
            .iter()
            .map(|(k, v)| (k.clone(), v.clone()))
            .collect();
        named.sort_by(|a, b| a.0.cmp(&b.0));
        let vars: Vec<Var> = named.into_iter().map(|(_, v)| v).collect();
        if !(lr > 0.0 && clip_norm > 0.0 && batch > 0) {
            return Err(LearningError::Config(
                "lr, clip_norm and batch must be positive".into(),
            ));
        }
        Ok(Self {
            opt: RAdam::new(
                vars.clone(),
                ParamsRAdam {
                    lr,
                    ..ParamsRAdam::default()
                },
            )?,
            vars,
            rng: ChaCha8Rng::seed_from_u64(seed ^ 0x6474_7472_6169_6e21),
            clip_norm,
            batch,
        })
    }

    /// `steps` optimiser steps on batches drawn with replacement from `buf`; the mean loss.
    pub fn train(&mut self, net: &DtNet, buf: &[Rollout], g: f64, steps: usize) -> Result<f64> {
        if buf.is_empty() {
            return Err(LearningError::Dataset("an empty buffer".into()));
        }
        let mut total = 0.0;
        for _ in 0..steps {
            let idx: Vec<usize> = (0..self.batch)
                .map(|_| self.rng.random_range(0..buf.len()))
                .collect();
            let b = batch_of(buf, &idx, net.config(), g);
            let loss = net.loss(&b, &Device::Cpu)?;
            let mut grads = loss.backward()?;
            clip_grad_norm(&mut grads, &self.vars, self.clip_norm)?;
            self.opt.step(&grads)?;
            total += loss.to_scalar::<f32>()? as f64;
        }
        Ok(total / steps.max(1) as f64)
    }
}
