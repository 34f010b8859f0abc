//! Open-loop labels: each action string is labelled with its mean final energy on fixed
//! label episodes (common random numbers; see the module documentation of [`super`]).

use super::rollout::{Actor, Rollout, rollouts_in_pool};
use super::task::IsingEpisodes;
use crate::decision::DtConfig;
use crate::error::{LearningError, Result};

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

pub(super) fn label_in_pool(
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
