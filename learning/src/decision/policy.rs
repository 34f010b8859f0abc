//! [`DecisionTransformerPolicy`]: the trained decision transformer as a [`policies::Policy`].

use super::episode::{Decode, DtEpisode, choose, decode_rng};
use super::net::DtNet;
use crate::error::Result;
use physics::EpisodeSpec;
use policies::{Observation, Policy, PolicyError};
use rand_chacha::ChaCha8Rng;
use std::path::Path;

/// The trained decision transformer as a feedback policy: conditioned on a target return,
/// it accumulates the record over each segment and picks the next knot at every segment
/// boundary (see the module documentation); between decisions it interpolates.
#[derive(Clone, Debug)]
pub struct DecisionTransformerPolicy {
    net: DtNet,
    target_return: f64,
    decode: Decode,
    seed: u64,
    episode: Option<(DtEpisode, ChaCha8Rng)>,
}

impl DecisionTransformerPolicy {
    /// The policy of `net`, conditioned on its config's target return, greedy.
    pub fn new(net: DtNet) -> Self {
        Self {
            target_return: net.config().target_return,
            net,
            decode: Decode::Greedy,
            seed: 0,
            episode: None,
        }
    }

    /// Loads a folder written by `qloop train --policy decision-transformer`.
    pub fn load(dir: impl AsRef<Path>) -> Result<Self> {
        Ok(Self::new(DtNet::load(dir)?))
    }

    /// Conditions on the return `target` (`-E/g`) instead of the config's.
    pub fn with_target_return(mut self, target: f64) -> Self {
        self.target_return = target;
        self
    }

    /// Picks bins by `decode`, sampling (if it does) from streams of `seed`.
    pub fn with_decode(mut self, decode: Decode, seed: u64) -> Self {
        self.decode = decode;
        self.seed = seed;
        self
    }

    /// The return the policy is conditioned on.
    pub fn target_return(&self) -> f64 {
        self.target_return
    }

    /// The network.
    pub fn net(&self) -> &DtNet {
        &self.net
    }

    /// The episode's actions so far (bins), after [`Policy::reset`].
    pub fn actions(&self) -> &[u32] {
        self.episode.as_ref().map_or(&[], |(e, _)| &e.actions)
    }
}

impl Policy for DecisionTransformerPolicy {
    fn name(&self) -> &str {
        "decision-transformer"
    }

    fn reset(&mut self, spec: &EpisodeSpec) -> policies::Result<()> {
        let ep = DtEpisode::new(spec, self.net.config())?;
        let rng = decode_rng(self.seed, spec.seed, spec.episode);
        self.episode = Some((ep, rng));
        Ok(())
    }

    fn act(&mut self, obs: &Observation<'_>) -> policies::Result<f64> {
        let Some((ep, rng)) = self.episode.as_mut() else {
            return Err(PolicyError::NotReset(self.name().into()));
        };
        let step = obs.step as usize;
        let dr = obs.dr.first().copied().unwrap_or(0.0);
        if ep.observe(step, dr) {
            let cfg = self.net.config();
            let l = ep.records.len();
            let r = ((self.target_return - cfg.rtg_shift) / cfg.rtg_scale) as f32;
            let mut prev = vec![cfg.bins.count as u32];
            prev.extend_from_slice(&ep.actions);
            let logits = self
                .net
                .last_logits(&[vec![r; l]], std::slice::from_ref(&ep.records), &[prev])
                .map_err(|e| PolicyError::Unsupported {
                    policy: "decision-transformer".into(),
                    reason: e.to_string(),
                })?;
            ep.decide(choose(&logits[0], self.decode, rng));
        }
        Ok(ep.control(step + 1))
    }
}
