//! Iterative refinement of the [`crate::decision`] transformer on the Ising chain (`docs/physics.md`,
//! "What the learned policies see"): pre-train on random knot strings labelled with the final energies they reach;
//! then repeat: roll out the current policy, relabel each rollout with the energy it reached,
//! add it to the buffer, fine-tune.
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
//!   SSE at eta = 1), the same [`DtEpisode`] bookkeeping as the served
//!   [`crate::decision::DecisionTransformerPolicy`], batched network calls at each decision,
//!   the physics of the episodes on a rayon pool. Episode `e` of noise seed `s` uses the
//!   simulator's ChaCha stream `e` of `s`; sampled bins use [`decode_rng`]: deterministic.
//! - The buffer ([`Buffer`]) keeps the `capacity` rollouts of lowest label (ties: the older
//!   first), so its mean label never rises; with open-loop labels it keeps one rollout per
//!   action string (the label is a function of the string).
//! - Returns are `R = -E_T / g`; the network sees `(R - shift) / scale` with the mean and
//!   deviation of the pre-training returns. Refinement rollouts are conditioned on the best
//!   return in the buffer and sample their bins at [`RefineConfig::temperature`]; the saved
//!   config's `target_return` is the best return of the final buffer.

use crate::DTYPE;
use crate::checkpoint::Layout;
use crate::decision::{Decode, DtBatch, DtConfig, DtEpisode, DtNet, choose, decode_rng};
use crate::error::{LearningError, Result};
use crate::training::init::seeded_var_builder;
use crate::training::optim::{ParamsRAdam, RAdam, clip_grad_norm};
use candle_core::{Device, Var};
use candle_nn::{Optimizer, VarMap};
use physics::models::IsingParams;
use physics::{EpisodeSpec, ModelSpec, Scheme, Simulator, State, StateData, TargetSpec, spectrum};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::path::Path;
use std::time::Instant;

/// The episodes of the ground-state preparation task.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct IsingTask {
    /// The chain (the paper's Table II parameters by default).
    pub params: IsingParams,
    /// SSE steps per episode over the duration `T`. Default 2000.
    pub steps: usize,
    /// The control bounds are `[-L, L]` with `L = max(|lambda_0|, |lambda_T|) + margin`.
    /// Default 6.
    pub margin: f64,
}

impl Default for IsingTask {
    fn default() -> Self {
        Self {
            params: IsingParams::default(),
            steps: 2000,
            margin: 6.0,
        }
    }
}

impl IsingTask {
    /// A small task for tests: `n` spins, the paper's parameters, 80 steps.
    pub fn tiny(n: usize) -> Self {
        Self {
            params: IsingParams {
                n,
                ..IsingParams::default()
            },
            steps: 80,
            margin: 6.0,
        }
    }

    /// The spec of episode `episode` of noise seed `seed` (diagonalises twice; use
    /// [`IsingTask::episodes`] for many).
    pub fn spec(&self, seed: u64, episode: u64) -> Result<EpisodeSpec> {
        Ok(self.episodes()?.spec(seed, episode))
    }

    /// Prepares the episodes: the initial state (ground state of `H(lambda_0)`), the target
    /// (ground state of `H(lambda_T)`) and its energy.
    pub fn episodes(&self) -> Result<IsingEpisodes> {
        let model = ModelSpec::Ising(self.params.clone());
        let chain = model.build()?;
        let p = &self.params;
        let initial = spectrum::ground_state(chain.as_ref(), p.lambda_0)?;
        let ground = spectrum::ground_state(chain.as_ref(), p.lambda_t)?;
        let l = p.lambda_0.abs().max(p.lambda_t.abs()) + self.margin;
        if self.steps == 0 || !(l.is_finite() && self.margin >= 0.0) {
            return Err(LearningError::Config(
                "the task needs steps > 0 and a finite margin >= 0".into(),
            ));
        }
        let v = &ground.ground_state;
        let base = EpisodeSpec {
            model,
            scheme: Scheme::Sse,
            dt: p.duration / self.steps as f64,
            steps: self.steps,
            seed: 0,
            episode: 0,
            initial: StateData::from_state(&State::Pure(initial.ground_state)),
            target: TargetSpec::Pure {
                re: v.iter().map(|z| z.re).collect(),
                im: v.iter().map(|z| z.im).collect(),
            },
            lambda_min: -l,
            lambda_max: l,
            initial_control: p.lambda_0,
        };
        base.validate()?;
        Ok(IsingEpisodes {
            base,
            ground_energy: ground.ground_energy,
            g: p.g,
        })
    }
}

/// The prepared episodes of an [`IsingTask`].
#[derive(Clone, Debug)]
pub struct IsingEpisodes {
    base: EpisodeSpec,
    /// Exact ground energy of `H(lambda_T)`.
    pub ground_energy: f64,
    /// The chain coupling `g`, the energy unit of returns.
    pub g: f64,
}

impl IsingEpisodes {
    /// The spec of episode `episode` of noise seed `seed`.
    pub fn spec(&self, seed: u64, episode: u64) -> EpisodeSpec {
        EpisodeSpec {
            seed,
            episode,
            ..self.base.clone()
        }
    }
}

/// Who picks the bins of a batch of rollouts.
#[derive(Clone, Copy, Debug)]
pub enum Actor<'a> {
    /// The network, conditioned on `target_return`, decoding by `decode` (sampling from
    /// [`decode_rng`] streams of `seed`).
    Net {
        /// The network.
        net: &'a DtNet,
        /// The return-to-go of every token.
        target_return: f64,
        /// Greedy or sampled bins.
        decode: Decode,
        /// Seed of the sampling streams.
        seed: u64,
    },
    /// Fixed strings: rollout `b` plays `strings[b]` (open loop).
    Fixed(&'a [Vec<u32>]),
}

/// One episode's tokens and the energy it reached.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Rollout {
    /// Noise seed.
    pub seed: u64,
    /// Episode index (noise stream).
    pub episode: u64,
    /// Scaled segment records, one per decision.
    pub records: Vec<f32>,
    /// The bins played.
    pub actions: Vec<u32>,
    /// The label: the final energy `<H(lambda_T)>` reached, or, after [`label_open_loop`],
    /// the mean final energy of `actions` over the label episodes.
    pub energy: f64,
    /// The final energy this rollout reached on its own noise stream.
    #[serde(default)]
    pub reached: f64,
}

struct Worker {
    sim: Simulator,
    ep: DtEpisode,
    rng: ChaCha8Rng,
    next: usize,
}

impl Worker {
    /// Integrates up to the next decision; returns whether one is due.
    fn run_to_decision(&mut self) -> Result<bool> {
        let steps = self.sim.spec().steps;
        while self.next < steps {
            let j = self.next;
            let dr = self
                .sim
                .advance(self.ep.control(j))?
                .and_then(|d| d.first().copied())
                .ok_or_else(|| LearningError::Config(format!("simulator ended at step {j}")))?;
            self.next += 1;
            if self.ep.observe(j, dr) {
                return Ok(true);
            }
        }
        Ok(false)
    }
}

/// Runs episodes `first..first + count` of noise seed `seed` under `actor` on `threads`
/// threads (the result does not depend on `threads`).
pub fn rollouts(
    eps: &IsingEpisodes,
    cfg: &DtConfig,
    actor: Actor<'_>,
    seed: u64,
    first: u64,
    count: usize,
    threads: usize,
) -> Result<Vec<Rollout>> {
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads.max(1))
        .build()
        .map_err(|e| LearningError::Config(format!("cannot build a rollout pool: {e}")))?;
    pool.install(|| rollouts_in_pool(eps, cfg, actor, seed, first, count))
}

fn rollouts_in_pool(
    eps: &IsingEpisodes,
    cfg: &DtConfig,
    actor: Actor<'_>,
    seed: u64,
    first: u64,
    count: usize,
) -> Result<Vec<Rollout>> {
    if let Actor::Fixed(s) = actor
        && (s.len() != count || s.iter().any(|a| a.len() != cfg.decisions()))
    {
        return Err(LearningError::Config(format!(
            "{count} fixed strings of {} bins needed",
            cfg.decisions()
        )));
    }
    let policy_seed = match actor {
        Actor::Net { seed, .. } => seed,
        Actor::Fixed(_) => 0,
    };
    let mut workers: Vec<Worker> = (0..count as u64)
        .map(|b| {
            let spec = eps.spec(seed, first + b);
            Ok(Worker {
                ep: DtEpisode::new(&spec, cfg)?,
                rng: decode_rng(policy_seed, seed, first + b),
                sim: Simulator::new(spec)?,
                next: 0,
            })
        })
        .collect::<Result<_>>()?;
    loop {
        let due: Vec<bool> = workers
            .par_iter_mut()
            .map(Worker::run_to_decision)
            .collect::<Result<_>>()?;
        if !due.iter().any(|&d| d) {
            break;
        }
        if due.iter().any(|&d| !d) {
            return Err(LearningError::Config(
                "episodes of one batch reached different decisions".into(),
            ));
        }
        let k = workers[0].ep.actions.len();
        match actor {
            Actor::Fixed(strings) => {
                for (w, s) in workers.iter_mut().zip(strings) {
                    w.ep.decide(s[k]);
                }
            }
            Actor::Net {
                net,
                target_return,
                decode,
                ..
            } => {
                let r = ((target_return - cfg.rtg_shift) / cfg.rtg_scale) as f32;
                let rtg = vec![vec![r; k + 1]; count];
                let rec: Vec<Vec<f32>> = workers.iter().map(|w| w.ep.records.clone()).collect();
                let prev: Vec<Vec<u32>> = workers
                    .iter()
                    .map(|w| {
                        std::iter::once(cfg.bins.count as u32)
                            .chain(w.ep.actions.iter().copied())
                            .collect()
                    })
                    .collect();
                let logits = net.last_logits(&rtg, &rec, &prev)?;
                for (w, l) in workers.iter_mut().zip(&logits) {
                    let bin = choose(l, decode, &mut w.rng);
                    w.ep.decide(bin);
                }
            }
        }
    }
    Ok(workers
        .into_iter()
        .map(|w| {
            let energy = w.sim.truth().energy;
            Rollout {
                seed,
                episode: w.sim.spec().episode,
                energy,
                reached: energy,
                records: w.ep.records,
                actions: w.ep.actions,
            }
        })
        .collect())
}

/// Salt of the label episodes' noise seed ([`label_seed`]).
const LABEL_SALT: u64 = 0x6c61_6265_6c73_2121;

/// The noise seed of the label episodes of training seed `seed`: distinct from the seed of
/// the rollouts' own noise and from any evaluation seed a user picks by hand.
pub fn label_seed(seed: u64) -> u64 {
    seed ^ LABEL_SALT
}

/// The mean final energy of each of `strings` played open loop on episodes `0..episodes` of
/// noise seed `seed` (the same episodes for every string: common random numbers), on the
/// current rayon pool.
fn open_loop_energies(
    eps: &IsingEpisodes,
    cfg: &DtConfig,
    strings: &[Vec<u32>],
    seed: u64,
    episodes: usize,
) -> Result<Vec<f64>> {
    if episodes == 0 {
        return Err(LearningError::Config(
            "open-loop energies need at least one episode".into(),
        ));
    }
    strings
        .iter()
        .map(|s| {
            let copies = vec![s.clone(); episodes];
            let runs = rollouts_in_pool(eps, cfg, Actor::Fixed(&copies), seed, 0, episodes)?;
            Ok(runs.iter().map(|r| r.energy).sum::<f64>() / episodes as f64)
        })
        .collect()
}

/// Relabels `rs`: each label ([`Rollout::energy`]) becomes the mean final energy of its action
/// string over `episodes` label episodes of noise seed `seed` (common random numbers);
/// rollouts with equal strings share one evaluation. Runs on `threads` threads (the result
/// does not depend on them).
pub fn label_open_loop(
    eps: &IsingEpisodes,
    cfg: &DtConfig,
    rs: &mut [Rollout],
    seed: u64,
    episodes: usize,
    threads: usize,
) -> Result<()> {
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads.max(1))
        .build()
        .map_err(|e| LearningError::Config(format!("cannot build a labelling pool: {e}")))?;
    pool.install(|| label_in_pool(eps, cfg, rs, seed, episodes))
}

fn label_in_pool(
    eps: &IsingEpisodes,
    cfg: &DtConfig,
    rs: &mut [Rollout],
    seed: u64,
    episodes: usize,
) -> Result<()> {
    let mut distinct: Vec<Vec<u32>> = rs.iter().map(|r| r.actions.clone()).collect();
    distinct.sort();
    distinct.dedup();
    let energies = open_loop_energies(eps, cfg, &distinct, seed, episodes)?;
    for r in rs.iter_mut() {
        if let Ok(i) = distinct.binary_search(&r.actions) {
            r.energy = energies[i];
        }
    }
    Ok(())
}

/// Sine modes of the random strings.
const STRING_MODES: usize = 3;

/// `count` random knot strings, smooth detours from the linear sweep: string `i` draws an
/// amplitude `a ~ U(0, 1)` and mode weights `w_q ~ U(-1, 1)`, and knot `k` (of `segments`)
/// gets the offset `a max sum_q w_q sin(pi q k / segments) / 3` (q = 1..=3; zero at both
/// pinned ends), mapped to its nearest bin; drawn from ChaCha8 stream `i` of `seed`. The
/// strings range from the linear sweep to detours of the full range.
pub fn random_strings(cfg: &DtConfig, seed: u64, count: usize) -> Vec<Vec<u32>> {
    (0..count as u64)
        .map(|i| {
            let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x7273_7472_696e_6773);
            rng.set_stream(i);
            let a: f64 = rng.random();
            let w: Vec<f64> = (0..STRING_MODES)
                .map(|_| 2.0 * rng.random::<f64>() - 1.0)
                .collect();
            let k_total = cfg.segments as f64;
            (1..=cfg.decisions())
                .map(|k| {
                    let shape: f64 = w
                        .iter()
                        .enumerate()
                        .map(|(q, wq)| {
                            wq * (std::f64::consts::PI * (q + 1) as f64 * k as f64 / k_total).sin()
                        })
                        .sum::<f64>()
                        / STRING_MODES as f64;
                    cfg.bins.index(a * shape * cfg.bins.max) as u32
                })
                .collect()
        })
        .collect()
}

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

/// Mean and standard error of `xs` (s.e. 0 for fewer than two).
pub fn mean_sem(xs: impl IntoIterator<Item = f64>) -> (f64, f64) {
    let v: Vec<f64> = xs.into_iter().collect();
    let n = v.len() as f64;
    if v.is_empty() {
        return (f64::NAN, f64::NAN);
    }
    let mean = v.iter().sum::<f64>() / n;
    if v.len() < 2 {
        return (mean, 0.0);
    }
    let var = v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1.0);
    (mean, (var / n).sqrt())
}

/// Hyper-parameters of [`refine`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RefineConfig {
    /// The task.
    pub task: IsingTask,
    /// The network and its action grid.
    pub model: DtConfig,
    /// Random strings of the pre-training set. Default 256.
    pub pretrain: usize,
    /// Refinement iterations. Default 10.
    pub iterations: usize,
    /// Rollouts per iteration (M). Default 48.
    pub rollouts: usize,
    /// Buffer size (best rollouts kept). Default 256.
    pub buffer: usize,
    /// Optimiser steps of pre-training. Default 600.
    pub pretrain_steps: usize,
    /// Optimiser steps of each fine-tuning. Default 200 (at 40 the network did not reproduce
    /// its best strings, and the refined policy came out worse than the best random string).
    pub finetune_steps: usize,
    /// Episodes per optimiser step. Default 32.
    pub batch: usize,
    /// RAdam learning rate. Default 1e-3.
    pub lr: f64,
    /// Gradient clipping norm. Default 1.
    pub clip_norm: f64,
    /// Sampling temperature of the refinement rollouts. Default 0.2 (at 1 the knots, drawn one
    /// by one, jitter: the rollouts came out worse than the random strings, measured on N = 4).
    pub temperature: f64,
    /// Label episodes: each string is labelled with its mean final energy over this many fixed
    /// noise episodes (module documentation); 0 labels each rollout with the energy it
    /// reached. Default 16.
    pub label_episodes: usize,
    /// Seed of the weights, the strings, the noise and the sampling. Default 0.
    pub seed: u64,
    /// Threads of the rollouts and the training. Default 1.
    pub threads: usize,
}

impl Default for RefineConfig {
    fn default() -> Self {
        Self {
            task: IsingTask::default(),
            model: DtConfig::default(),
            pretrain: 256,
            iterations: 10,
            rollouts: 48,
            buffer: 256,
            pretrain_steps: 600,
            finetune_steps: 200,
            batch: 32,
            lr: 1e-3,
            clip_norm: 1.0,
            temperature: 0.2,
            label_episodes: 16,
            seed: 0,
            threads: 1,
        }
    }
}

/// One refinement iteration (iteration 0 is the pre-training on random strings).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct IterationReport {
    /// Iteration, 0 for pre-training.
    pub iteration: usize,
    /// Mean final energy this iteration's new rollouts reached on their own noise (the random
    /// strings at 0).
    pub mean_energy: f64,
    /// Its standard error.
    pub sem_energy: f64,
    /// Lowest label in the buffer.
    pub best_energy: f64,
    /// Mean label of the buffer after adding them.
    pub buffer_mean_energy: f64,
    /// The return the rollouts were conditioned on (`null` at 0).
    pub target_return: Option<f64>,
    /// Mean training loss of the (pre- or fine-) training that followed.
    pub loss: f64,
    /// Seconds since the start.
    pub seconds: f64,
}

/// The report of [`refine`] (the report file of its checkpoint).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RefineReport {
    /// The configuration.
    pub config: RefineConfig,
    /// Exact ground energy of `H(lambda_T)`.
    pub ground_energy: f64,
    /// The energy unit `g`.
    pub g: f64,
    /// One entry per iteration, pre-training first.
    pub iterations: Vec<IterationReport>,
    /// Wall time in seconds.
    pub seconds: f64,
}

/// A trained decision transformer with its buffer and report.
pub struct Refined {
    /// The variables (save with [`save_refined`]).
    pub varmap: VarMap,
    /// The network, its config's return normalisation and target return set.
    pub net: DtNet,
    /// The final buffer.
    pub buffer: Buffer,
    /// What happened.
    pub report: RefineReport,
    /// The prepared episodes.
    pub episodes: IsingEpisodes,
}

impl std::fmt::Debug for Refined {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Refined")
            .field("report", &self.report)
            .finish_non_exhaustive()
    }
}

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

/// Pre-trains on random strings and refines (see the module documentation); `on_iteration`
/// sees each iteration's report as it finishes.
pub fn refine(
    cfg: &RefineConfig,
    on_iteration: &(dyn Fn(&IterationReport) + Sync),
) -> Result<Refined> {
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(cfg.threads.max(1))
        .build()
        .map_err(|e| LearningError::Config(format!("cannot build a training pool: {e}")))?;
    pool.install(|| refine_in_pool(cfg, on_iteration))
}

fn refine_in_pool(
    cfg: &RefineConfig,
    on_iteration: &(dyn Fn(&IterationReport) + Sync),
) -> Result<Refined> {
    let start = Instant::now();
    cfg.model.validate()?;
    if cfg.pretrain == 0 || cfg.buffer == 0 {
        return Err(LearningError::Config(
            "pretrain and buffer must be positive".into(),
        ));
    }
    let eps = cfg.task.episodes()?;
    let g = eps.g;
    let label = |rs: &mut [Rollout], dcfg: &DtConfig| -> Result<()> {
        if cfg.label_episodes > 0 {
            label_in_pool(&eps, dcfg, rs, label_seed(cfg.seed), cfg.label_episodes)?;
        }
        Ok(())
    };
    let strings = random_strings(&cfg.model, cfg.seed, cfg.pretrain);
    let mut first = rollouts_in_pool(
        &eps,
        &cfg.model,
        Actor::Fixed(&strings),
        cfg.seed,
        0,
        cfg.pretrain,
    )?;
    let (e_mean, e_sem) = mean_sem(first.iter().map(|r| r.reached));
    label(&mut first, &cfg.model)?;
    let (r_mean, _) = mean_sem(first.iter().map(|r| -r.energy / g));
    let r_sd = (first
        .iter()
        .map(|r| (-r.energy / g - r_mean).powi(2))
        .sum::<f64>()
        / first.len() as f64)
        .sqrt();
    let mut model = cfg.model.clone();
    model.rtg_shift = r_mean;
    model.rtg_scale = r_sd.max(1e-3);
    let mut buffer = if cfg.label_episodes > 0 {
        Buffer::distinct(cfg.buffer)
    } else {
        Buffer::new(cfg.buffer)
    };
    buffer.add(first);
    let varmap = VarMap::new();
    let mut net = DtNet::new(
        &model,
        seeded_var_builder(&varmap, cfg.seed, DTYPE, &Device::Cpu),
    )?;
    let mut trainer = Trainer::new(&varmap, cfg.lr, cfg.clip_norm, cfg.batch, cfg.seed)?;
    let loss = trainer.train(&net, &buffer.items, g, cfg.pretrain_steps)?;
    let mut iterations = vec![IterationReport {
        iteration: 0,
        mean_energy: e_mean,
        sem_energy: e_sem,
        best_energy: buffer.items[0].energy,
        buffer_mean_energy: buffer.mean_energy(),
        target_return: None,
        loss,
        seconds: start.elapsed().as_secs_f64(),
    }];
    on_iteration(&iterations[0]);
    let mut next_episode = cfg.pretrain as u64;
    for it in 1..=cfg.iterations {
        let target = -buffer.items[0].energy / g;
        let mut new = rollouts_in_pool(
            &eps,
            net.config(),
            Actor::Net {
                net: &net,
                target_return: target,
                decode: Decode::Sample {
                    temperature: cfg.temperature,
                },
                seed: cfg.seed.wrapping_add(it as u64),
            },
            cfg.seed,
            next_episode,
            cfg.rollouts,
        )?;
        next_episode += cfg.rollouts as u64;
        let (mean, sem) = mean_sem(new.iter().map(|r| r.reached));
        label(&mut new, net.config())?;
        buffer.add(new);
        let loss = trainer.train(&net, &buffer.items, g, cfg.finetune_steps)?;
        let rep = IterationReport {
            iteration: it,
            mean_energy: mean,
            sem_energy: sem,
            best_energy: buffer.items[0].energy,
            buffer_mean_energy: buffer.mean_energy(),
            target_return: Some(target),
            loss,
            seconds: start.elapsed().as_secs_f64(),
        };
        on_iteration(&rep);
        iterations.push(rep);
    }
    model.target_return = -buffer.items[0].energy / g;
    net = DtNet::new(
        &model,
        candle_nn::VarBuilder::from_varmap(&varmap, DTYPE, &Device::Cpu),
    )?;
    Ok(Refined {
        varmap,
        net,
        buffer,
        report: RefineReport {
            config: cfg.clone(),
            ground_energy: eps.ground_energy,
            g,
            iterations,
            seconds: start.elapsed().as_secs_f64(),
        },
        episodes: eps,
    })
}

/// Writes the weights, the config and the report into `dir`, laid out as
/// [`Layout::DECISION`].
pub fn save_refined(dir: &Path, refined: &Refined) -> Result<()> {
    crate::checkpoint::save(
        dir,
        Layout::DECISION,
        &refined.varmap,
        refined.net.config(),
        &refined.report,
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::decision::DecisionTransformerPolicy;
    use policies::episode::run_episode;

    #[test]
    fn conditioning_on_the_return_selects_the_actions_of_that_return() {
        // Synthetic data on a tiny chain's token layout: episodes labelled with a high
        // return played bin 4 everywhere, those with a low return bin 0; records are noise on [-4, 4] (the scaled records of the chain lie mostly within).
        let cfg = DtConfig {
            rtg_shift: 0.0,
            rtg_scale: 1.0,
            ..DtConfig::tiny()
        };
        let l = cfg.decisions();
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let buf: Vec<Rollout> = (0..64)
            .map(|i| {
                let high = i % 2 == 0;
                Rollout {
                    seed: 0,
                    episode: i,
                    records: (0..l).map(|_| 8.0 * rng.random::<f32>() - 4.0).collect(),
                    actions: vec![if high { 4 } else { 0 }; l],
                    energy: if high { -1.0 } else { 1.0 },
                    reached: 0.0,
                }
            })
            .collect();
        let vm = VarMap::new();
        let net = DtNet::new(&cfg, seeded_var_builder(&vm, 2, DTYPE, &Device::Cpu)).unwrap();
        let mut tr = Trainer::new(&vm, 3e-3, 1.0, 16, 0).unwrap();
        tr.train(&net, &buf, 1.0, 400).unwrap();
        let loss = tr.train(&net, &buf, 1.0, 10).unwrap();
        assert!(loss < 0.1, "loss {loss}");
        let eps = IsingTask::tiny(2).episodes().unwrap();
        for (ret, want) in [(1.0, 4u32), (-1.0, 0u32)] {
            let out = rollouts(
                &eps,
                &cfg,
                Actor::Net {
                    net: &net,
                    target_return: ret,
                    decode: Decode::Greedy,
                    seed: 0,
                },
                9,
                0,
                3,
                1,
            )
            .unwrap();
            for r in &out {
                assert_eq!(r.actions, vec![want; l], "return {ret}");
            }
        }
    }

    /// The energy `actions` reach on episode `episode` of noise seed `seed`, replayed through
    /// the served policy's code path (an independent loop: controller-node's `run_episode`).
    fn replayed(
        eps: &IsingEpisodes,
        cfg: &DtConfig,
        actions: &[u32],
        seed: u64,
        episode: u64,
    ) -> f64 {
        let mut replay = Replay {
            ep: None,
            actions: actions.to_vec(),
            cfg: cfg.clone(),
        };
        run_episode(&eps.spec(seed, episode), &mut replay)
            .unwrap()
            .final_energy()
    }

    #[test]
    fn open_loop_labels_are_the_mean_energy_of_the_string_on_the_label_episodes() {
        let cfg = RefineConfig {
            task: IsingTask::tiny(2),
            model: DtConfig::tiny(),
            pretrain: 32,
            iterations: 2,
            rollouts: 16,
            buffer: 24,
            pretrain_steps: 60,
            finetune_steps: 30,
            batch: 16,
            label_episodes: 4,
            ..RefineConfig::default()
        };
        let out = refine(&cfg, &|_| {}).unwrap();
        let eps = &out.episodes;
        let items = &out.buffer.items;
        assert!(items.windows(2).all(|w| w[0].energy <= w[1].energy));
        let mut strings: Vec<&Vec<u32>> = items.iter().map(|r| &r.actions).collect();
        strings.sort();
        strings.dedup();
        assert_eq!(strings.len(), items.len(), "one rollout per action string");
        let ls = label_seed(cfg.seed);
        for r in items.iter().step_by(5) {
            let mean = (0..4)
                .map(|e| replayed(eps, out.net.config(), &r.actions, ls, e))
                .sum::<f64>()
                / 4.0;
            assert!((mean - r.energy).abs() < 1e-9, "{mean} vs {}", r.energy);
            let own = replayed(eps, out.net.config(), &r.actions, r.seed, r.episode);
            assert!((own - r.reached).abs() < 1e-9, "{own} vs {}", r.reached);
        }
        // Distinct strings get distinct labels: the noise does not wash out the actions.
        assert!(items[0].energy < items[items.len() - 1].energy);
    }

    #[test]
    fn the_relabelling_loop_labels_with_the_reached_energy_and_improves_on_random_strings() {
        let cfg = RefineConfig {
            label_episodes: 0,
            task: IsingTask::tiny(2),
            model: DtConfig::tiny(),
            pretrain: 64,
            iterations: 3,
            rollouts: 16,
            buffer: 48,
            pretrain_steps: 150,
            finetune_steps: 60,
            batch: 16,
            ..RefineConfig::default()
        };
        let seen = std::sync::Mutex::new(Vec::new());
        let out = refine(&cfg, &|r| seen.lock().unwrap().push(r.iteration)).unwrap();
        assert_eq!(*seen.lock().unwrap(), vec![0, 1, 2, 3]);
        let its = &out.report.iterations;
        assert_eq!(its.len(), 4);
        assert!(out.buffer.items.len() <= cfg.buffer);
        assert!(
            out.buffer
                .items
                .windows(2)
                .all(|w| w[0].energy <= w[1].energy)
        );
        for w in its.windows(2) {
            assert!(w[1].buffer_mean_energy <= w[0].buffer_mean_energy + 1e-12);
        }
        // Every label is the energy its actions reach on its noise stream.
        let eps = &out.episodes;
        for r in out.buffer.items.iter().step_by(7) {
            let e = replayed(eps, out.net.config(), &r.actions, r.seed, r.episode);
            assert!((e - r.energy).abs() < 1e-9, "{e} vs {}", r.energy);
            assert_eq!(r.energy, r.reached);
        }
        // Conditioned greedy rollouts on fresh noise beat the random strings' mean.
        let greedy = rollouts(
            eps,
            out.net.config(),
            Actor::Net {
                net: &out.net,
                target_return: out.net.config().target_return,
                decode: Decode::Greedy,
                seed: 0,
            },
            77,
            0,
            32,
            1,
        )
        .unwrap();
        let (m, _) = mean_sem(greedy.iter().map(|r| r.energy));
        assert!(
            m < its[0].mean_energy,
            "{m} vs random {}",
            its[0].mean_energy
        );
        // The served policy acts as the in-process rollout.
        let mut p = DecisionTransformerPolicy::new(out.net.clone());
        let run = run_episode(&eps.spec(77, 3), &mut p).unwrap();
        assert_eq!(p.actions(), greedy[3].actions.as_slice());
        assert!((run.final_energy() - greedy[3].energy).abs() < 1e-9);
    }

    /// Plays fixed bins through the `Policy` interface.
    struct Replay {
        ep: Option<DtEpisode>,
        actions: Vec<u32>,
        cfg: DtConfig,
    }

    impl policies::Policy for Replay {
        fn name(&self) -> &str {
            "replay"
        }
        fn reset(&mut self, spec: &EpisodeSpec) -> policies::Result<()> {
            self.ep = Some(DtEpisode::new(spec, &self.cfg)?);
            Ok(())
        }
        fn act(&mut self, obs: &policies::Observation<'_>) -> policies::Result<f64> {
            let ep = self.ep.as_mut().expect("reset");
            let step = obs.step as usize;
            if ep.observe(step, obs.dr[0]) {
                let k = ep.actions.len();
                ep.decide(self.actions[k]);
            }
            Ok(ep.control(step + 1))
        }
    }
}
