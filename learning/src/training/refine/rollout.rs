//! Rollouts in process: who picks the bins ([`Actor`]), one episode's tokens ([`Rollout`]),
//! the batched episodes ([`rollouts`]) and the random knot strings of pre-training
//! ([`random_strings`]).

use super::task::IsingEpisodes;
use crate::decision::{Decode, DtConfig, DtEpisode, DtNet, choose, decode_rng};
use crate::error::{LearningError, Result};
use physics::Simulator;
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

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
    /// The label: the final energy `<H(lambda_T)>` reached, or, after
    /// [`label_open_loop`](super::label_open_loop), the mean final energy of `actions` over the
    /// label episodes.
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

pub(super) fn rollouts_in_pool(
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
