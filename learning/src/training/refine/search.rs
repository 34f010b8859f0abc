//! The search inside the refinement ([`mutants`]): besides the network's own rollouts, each
//! iteration proposes smooth local variations of the best strings in the buffer (an
//! evolution strategy over knot strings), so that the buffer's best label keeps falling even
//! where sampling from the network alone stalls. The network then learns the improved strings
//! as the actions of the highest returns.

use super::rollout::Rollout;
use crate::decision::DtConfig;
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::collections::HashSet;

/// Sine modes of a mutation's detour (one more than the random strings' three: mutants refine
/// finer shapes).
const MUTATION_MODES: usize = 4;

/// Draws per mutant before a copy of a string already known is accepted.
const MUTATION_TRIES: usize = 8;

/// How [`mutants`] varies the elite.
#[derive(Clone, Copy, Debug)]
pub struct Mutation {
    /// Mutants to propose.
    pub count: usize,
    /// The best `elite` strings of the buffer are varied (mutant `j` varies elite `j % elite`).
    pub elite: usize,
    /// Largest amplitude of a detour as a fraction of the largest offset.
    pub scale: f64,
}

/// `m.count` variations of the `m.elite` lowest-label strings of `buffer` (sorted, lowest
/// first): mutant `j` adds to the offsets of elite `j % elite` a detour `a s max sum_q w_q
/// sin(pi q k / segments) / 4` (q = 1..=4, `a ~ U(0, 1)`, `w_q ~ U(-1, 1)`, `s = m.scale`;
/// zero at both pinned ends) and maps each knot to its nearest bin. A draw that reproduces a
/// string of the buffer or an earlier mutant is redrawn (up to 8 times). Mutant `j` of
/// iteration `iteration` draws from ChaCha8 stream `j` of a seed mixed from `seed` and
/// `iteration`: deterministic, independent of threads.
pub fn mutants(
    buffer: &[Rollout],
    cfg: &DtConfig,
    m: Mutation,
    seed: u64,
    iteration: usize,
) -> Vec<Vec<u32>> {
    let elite = m.elite.min(buffer.len());
    if elite == 0 || m.count == 0 {
        return Vec::new();
    }
    let mut known: HashSet<Vec<u32>> = buffer.iter().map(|r| r.actions.clone()).collect();
    let k_total = cfg.segments as f64;
    let base =
        seed ^ 0x6d75_7461_6e74_7321 ^ (iteration as u64).wrapping_mul(0x9e37_79b9_7f4a_7c15);
    (0..m.count)
        .map(|j| {
            let parent = &buffer[j % elite].actions;
            let mut rng = ChaCha8Rng::seed_from_u64(base);
            rng.set_stream(j as u64);
            let mut child = parent.clone();
            for _ in 0..MUTATION_TRIES {
                let a: f64 = rng.random();
                let w: Vec<f64> = (0..MUTATION_MODES)
                    .map(|_| 2.0 * rng.random::<f64>() - 1.0)
                    .collect();
                child = parent
                    .iter()
                    .enumerate()
                    .map(|(i, &b)| {
                        let k = (i + 1) as f64;
                        let shape: f64 = w
                            .iter()
                            .enumerate()
                            .map(|(q, wq)| {
                                wq * (std::f64::consts::PI * (q + 1) as f64 * k / k_total).sin()
                            })
                            .sum::<f64>()
                            / MUTATION_MODES as f64;
                        let offset =
                            cfg.bins.centre(b as usize) + a * m.scale * cfg.bins.max * shape;
                        cfg.bins.index(offset) as u32
                    })
                    .collect();
                if !known.contains(&child) {
                    break;
                }
            }
            known.insert(child.clone());
            child
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rollout(actions: Vec<u32>, energy: f64) -> Rollout {
        Rollout {
            seed: 0,
            episode: 0,
            records: vec![0.0; actions.len()],
            actions,
            energy,
            reached: energy,
        }
    }

    #[test]
    fn mutants_are_new_bounded_strings_near_their_elite_and_repeatable() {
        let cfg = DtConfig::default();
        let l = cfg.decisions();
        let sweep = cfg.sweep_bin();
        let buffer = vec![
            rollout(vec![sweep; l], -2.0),
            rollout(vec![sweep + 2; l], -1.0),
            rollout(vec![0; l], 3.0),
        ];
        let m = Mutation {
            count: 40,
            elite: 2,
            scale: 0.5,
        };
        let out = mutants(&buffer, &cfg, m, 7, 3);
        assert_eq!(out.len(), 40);
        assert_eq!(out, mutants(&buffer, &cfg, m, 7, 3));
        assert_ne!(out, mutants(&buffer, &cfg, m, 7, 4));
        let distinct: HashSet<&Vec<u32>> = out.iter().collect();
        assert_eq!(distinct.len(), out.len(), "no mutant repeats another");
        // A detour of at most 0.5 x 4 = 2 in offset is at most 4 bins (width 0.5) away.
        for (j, s) in out.iter().enumerate() {
            assert_eq!(s.len(), l);
            assert!(
                buffer.iter().all(|r| &r.actions != s),
                "mutant {j} is known"
            );
            let parent = &buffer[j % 2].actions;
            for (a, b) in s.iter().zip(parent) {
                assert!(a.abs_diff(*b) <= 4, "mutant {j}: bin {a} from {b}");
                assert!((*a as usize) < cfg.bins.count);
            }
        }
        // The third string (not elite) is never a parent: no mutant sits near bin 0.
        assert!(out.iter().all(|s| s.iter().all(|&b| b >= sweep - 4)));
    }
}
