//! Random control, the uninformed baseline: `lambda ~ U[lambda_min, lambda_max]` independently
//! each step, from ChaCha8 seeded by the policy seed mixed with the episode's seed and index, so
//! every episode's controls are reproducible on their own and independent of its noise.

use crate::{Observation, Policy, PolicyError, Result};
use physics::episode::ControlAxis;
use physics::{Controls, EpisodeSpec};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

/// Configuration of the random policy.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, Default)]
#[serde(default, deny_unknown_fields)]
pub struct RandomConfig {
    /// Policy seed, mixed with the episode's seed and index. Default 0.
    pub seed: u64,
}

/// Uniform random controls in the bounds.
#[derive(Clone, Debug)]
pub struct Random {
    config: RandomConfig,
    name: String,
    episode: Option<(ChaCha8Rng, Vec<ControlAxis>)>,
}

/// SplitMix64's finaliser: a bijective mixing of 64 bits.
pub(crate) fn splitmix64(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// The ChaCha8 generator of episode `(spec_seed, episode)` for policy seed `seed`: seeded with
/// `splitmix64(spec_seed ^ splitmix64(seed ^ DOMAIN))` on stream `episode`. The domain constant
/// keeps it apart from the simulator's noise (ChaCha8 of `spec_seed` on the same stream) even for
/// policy seed 0.
pub(crate) fn episode_rng(seed: u64, spec_seed: u64, episode: u64) -> ChaCha8Rng {
    const DOMAIN: u64 = 0x7261_6e64_6f6d_2d71; // "random-q"
    let mut rng = ChaCha8Rng::seed_from_u64(splitmix64(spec_seed ^ splitmix64(seed ^ DOMAIN)));
    rng.set_stream(episode);
    rng
}

impl Random {
    /// The random policy of `config`.
    pub fn new(config: RandomConfig) -> Self {
        let name = if config.seed == 0 {
            "random".to_string()
        } else {
            format!("random={}", config.seed)
        };
        Self {
            config,
            name,
            episode: None,
        }
    }
}

impl Policy for Random {
    fn name(&self) -> &str {
        &self.name
    }

    fn reset(&mut self, spec: &EpisodeSpec) -> Result<()> {
        self.episode = None;
        spec.validate()?;
        self.episode = Some((
            episode_rng(self.config.seed, spec.seed, spec.episode),
            spec.axes().collect(),
        ));
        Ok(())
    }

    fn act(&mut self, obs: &Observation<'_>) -> Result<f64> {
        self.act_controls(obs).map(|c| c.first())
    }

    fn acts_cheaply(&self) -> bool {
        true
    }

    /// One uniform draw per control, in order, from the episode's one stream.
    fn act_controls(&mut self, _obs: &Observation<'_>) -> Result<Controls> {
        let (rng, axes) = self
            .episode
            .as_mut()
            .ok_or_else(|| PolicyError::NotReset(self.name.clone()))?;
        let mut c = Controls::splat(0.0, axes.len());
        for (v, a) in c.iter_mut().zip(axes.iter()) {
            let u: f64 = rng.random();
            *v = (a.min + u * (a.max - a.min)).clamp(a.min, a.max);
        }
        Ok(c)
    }

    fn several_controls(&self) -> bool {
        true
    }
}

/// `random[=<seed>]`.
impl crate::registry::Analytic for Random {
    type Config = RandomConfig;
    const NAME: &'static str = "random";
    fn parse(value: Option<&str>) -> std::result::Result<RandomConfig, String> {
        Ok(RandomConfig {
            seed: match value {
                None => RandomConfig::default().seed,
                Some(v) => v
                    .parse()
                    .map_err(|_| format!("the seed must be an unsigned integer, got {v:?}"))?,
            },
        })
    }
    fn value(config: &RandomConfig) -> Option<String> {
        (config.seed != RandomConfig::default().seed).then(|| config.seed.to_string())
    }
    fn from_config(config: RandomConfig) -> Self {
        Random::new(config)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn streams_differ_from_the_simulator_noise_and_between_episodes() {
        // The simulator's noise of (seed, episode) is ChaCha8(seed) on stream episode.
        let mut plain = ChaCha8Rng::seed_from_u64(5);
        plain.set_stream(3);
        let a: u64 = plain.random();
        let mut ours = episode_rng(0, 5, 3);
        let b: u64 = ours.random();
        assert_ne!(a, b);
        let mut other = episode_rng(0, 5, 4);
        assert_ne!(b, other.random::<u64>());
        let mut again = episode_rng(0, 5, 3);
        assert_eq!(b, again.random::<u64>());
        let mut seeded = episode_rng(1, 5, 3);
        assert_ne!(b, seeded.random::<u64>());
    }
}
