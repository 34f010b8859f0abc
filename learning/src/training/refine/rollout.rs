//! Rollouts in process: who picks the bins ([`Actor`]), one episode's tokens ([`Rollout`]),
//! the batched episodes ([`rollouts`]) and the random knot strings of pre-training
//! ([`random_strings`]).

use super::task::IsingEpisodes;
use crate::decision::{Decode, DtConfig, DtEpisode, DtNet, choose, decode_rng};
use crate::error::{LearningError, Result};
use physics::{LANES, Simulator, SimulatorBlock};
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

/// The simulator of a group of episodes: one alone, or up to [`LANES`] side by side on the
/// batched path (bit-identical to each alone).
enum Engine {
    Alone(Box<Simulator>),
    Block(Box<SimulatorBlock>),
}

/// A group of episodes stepped together to their next decision.
struct Group {
    engine: Engine,
    eps: Vec<DtEpisode>,
    next: usize,
    steps: usize,
}

impl Group {
    /// Integrates up to the next decision; returns whether one is due (it is due on every
    /// episode of the group at once: they share the schedule).
    fn run_to_decision(&mut self) -> Result<bool> {
        let ended = |j| LearningError::Config(format!("simulator ended at step {j}"));
        while self.next < self.steps {
            let j = self.next;
            let mut due = None;
            match &mut self.engine {
                Engine::Alone(sim) => {
                    let dr = sim
                        .advance(self.eps[0].control(j))?
                        .and_then(|d| d.first().copied())
                        .ok_or_else(|| ended(j))?;
                    due = Some(self.eps[0].observe(j, dr));
                }
                Engine::Block(block) => {
                    let mut lambda = [0.0; LANES];
                    for (l, lam) in lambda.iter_mut().enumerate() {
                        *lam = self.eps[l.min(self.eps.len() - 1)].control(j);
                    }
                    let dr = block
                        .advance(&lambda)?
                        .and_then(|d| d.first().copied())
                        .ok_or_else(|| ended(j))?;
                    for (ep, &d) in self.eps.iter_mut().zip(&dr) {
                        let now = ep.observe(j, d);
                        if due.is_some_and(|was| was != now) {
                            return Err(LearningError::Config(
                                "episodes of one block reached different decisions".into(),
                            ));
                        }
                        due = Some(now);
                    }
                }
            }
            self.next += 1;
            if due == Some(true) {
                return Ok(true);
            }
        }
        Ok(false)
    }

    /// The final energy of episode `l` of the group, with its episode index.
    fn energy(&self, l: usize) -> (u64, f64) {
        match &self.engine {
            Engine::Alone(sim) => (sim.spec().episode, sim.truth().energy),
            Engine::Block(block) => (block.spec(l).episode, block.truth(l).energy),
        }
    }
}

/// The groups of episodes `first..first + count` of `seed`: blocks of [`LANES`] where the
/// model has the batched path and `batched` is set, else one by one.
fn groups(
    eps: &IsingEpisodes,
    cfg: &DtConfig,
    seed: u64,
    first: u64,
    count: usize,
    batched: bool,
) -> Result<Vec<Group>> {
    let specs: Vec<_> = (0..count as u64)
        .map(|b| eps.spec(seed, first + b))
        .collect();
    let size = if batched { LANES } else { 1 };
    specs
        .chunks(size)
        .map(|chunk| {
            let episodes = chunk
                .iter()
                .map(|s| DtEpisode::new(s, cfg))
                .collect::<std::result::Result<Vec<_>, _>>()?;
            let block = if batched {
                SimulatorBlock::new(chunk)?
            } else {
                None
            };
            let steps = chunk[0].steps;
            match block {
                Some(b) => Ok(vec![Group {
                    engine: Engine::Block(Box::new(b)),
                    eps: episodes,
                    next: 0,
                    steps,
                }]),
                None => chunk
                    .iter()
                    .zip(episodes)
                    .map(|(s, ep)| {
                        Ok(Group {
                            engine: Engine::Alone(Box::new(Simulator::new(s.clone())?)),
                            eps: vec![ep],
                            next: 0,
                            steps,
                        })
                    })
                    .collect::<Result<Vec<_>>>(),
            }
        })
        .collect::<Result<Vec<Vec<Group>>>>()
        .map(|g| g.into_iter().flatten().collect())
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
    rollouts_with(eps, cfg, actor, seed, first, count, true)
}

/// [`rollouts`] on the current rayon pool, on the batched path (`batched`, where the model has
/// it: [`LANES`] episodes side by side) or with every episode simulated alone: the same rollouts,
/// bit for bit.
pub fn rollouts_with(
    eps: &IsingEpisodes,
    cfg: &DtConfig,
    actor: Actor<'_>,
    seed: u64,
    first: u64,
    count: usize,
    batched: bool,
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
    let mut groups = groups(eps, cfg, seed, first, count, batched)?;
    let mut rngs: Vec<ChaCha8Rng> = (0..count as u64)
        .map(|b| decode_rng(policy_seed, seed, first + b))
        .collect();
    loop {
        let due: Vec<bool> = groups
            .par_iter_mut()
            .map(Group::run_to_decision)
            .collect::<Result<_>>()?;
        if !due.iter().any(|&d| d) {
            break;
        }
        if due.iter().any(|&d| !d) {
            return Err(LearningError::Config(
                "episodes of one batch reached different decisions".into(),
            ));
        }
        let mut episodes: Vec<&mut DtEpisode> =
            groups.iter_mut().flat_map(|g| g.eps.iter_mut()).collect();
        let k = episodes[0].actions.len();
        match actor {
            Actor::Fixed(strings) => {
                for (ep, s) in episodes.iter_mut().zip(strings) {
                    ep.decide(s[k]);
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
                let rec: Vec<Vec<f32>> = episodes.iter().map(|ep| ep.records.clone()).collect();
                let prev: Vec<Vec<u32>> = episodes
                    .iter()
                    .map(|ep| {
                        std::iter::once(cfg.bins.count as u32)
                            .chain(ep.actions.iter().copied())
                            .collect()
                    })
                    .collect();
                let logits = net.last_logits(&rtg, &rec, &prev)?;
                for ((ep, l), rng) in episodes.iter_mut().zip(&logits).zip(&mut rngs) {
                    let bin = choose(l, decode, rng);
                    ep.decide(bin);
                }
            }
        }
    }
    Ok(groups
        .into_iter()
        .flat_map(|g| {
            let ends: Vec<(u64, f64)> = (0..g.eps.len()).map(|l| g.energy(l)).collect();
            g.eps
                .into_iter()
                .zip(ends)
                .map(move |(ep, (episode, energy))| Rollout {
                    seed,
                    episode,
                    energy,
                    reached: energy,
                    records: ep.records,
                    actions: ep.actions,
                })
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
