//! Exploration around a policy (noise injection for imitation data; Laskey et al., "DART",
//! 2017): [`Explored`] acts as the policy it wraps, except that at each of its decisions it
//! applies, with probability `p`, a random control instead (uniform over the bounds, or one
//! of the two bounds: [`Draw`]), and holds whatever it chose until its next decision. On a
//! model with several controls a departure replaces every control at once, each drawn on its
//! own bounds.
//!
//! A network that reads the controls it applied, trained on its teacher's own episodes, can
//! predict the next control by copying the last one (a bang-bang teacher seldom switches);
//! in closed loop it then copies itself. Episodes driven by the explored teacher and labelled
//! by the plain teacher (`qloop dataset --explore P`) break that shortcut: after a random
//! control the label is the teacher's answer to the state the random control made, not the
//! random control, so only a network that tracks the state from the record and its own
//! controls predicts it.
//!
//! The draws come from ChaCha8 seeded by the episode's seed and index (stream = episode), apart
//! from the simulator's noise and the random policy's streams, so an explored episode is
//! reproducible on its own.

use crate::{Observation, Policy, PolicyError, Result};
use physics::{ControlAxis, Controls, EpisodeSpec};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

/// How often and how much [`Explored`] departs from the policy it wraps.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ExploreConfig {
    /// Probability in `[0, 1]` that a decision is replaced by a uniform random control.
    pub probability: f64,
    /// Decide once per `every` intervals (at steps `k` with `every | k + 1`, the timing of
    /// `greedy=hold:<every>` and of a network of stride `every`) and hold in between; >= 1.
    pub every: usize,
    /// What a departure applies (default uniform).
    #[serde(default)]
    pub draw: Draw,
}

/// The distribution of the random controls of [`Explored`].
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Draw {
    /// Uniform over the bounds.
    #[default]
    Uniform,
    /// One of the two bounds, with equal probability: the controls of a bang-bang teacher,
    /// so that a network cannot tell a departure from a decision by its value.
    Bounds,
}

impl ExploreConfig {
    /// Checks the probability and the decision interval.
    pub fn validate(&self) -> std::result::Result<(), String> {
        if !(0.0..=1.0).contains(&self.probability) {
            return Err(format!(
                "the exploration probability must lie in [0, 1], got {}",
                self.probability
            ));
        }
        if self.every == 0 {
            return Err("exploration decides once per at least 1 interval, got 0".into());
        }
        Ok(())
    }
}

/// A policy with exploration: see the module documentation.
pub struct Explored {
    inner: Box<dyn Policy>,
    config: ExploreConfig,
    name: String,
    episode: Option<Episode>,
}

/// What one episode fixes: the draws, the bounds and the controls held.
struct Episode {
    rng: ChaCha8Rng,
    axes: Vec<ControlAxis>,
    held: Controls,
}

impl Explored {
    /// `inner` with the exploration of `config` (validated).
    pub fn new(inner: Box<dyn Policy>, config: ExploreConfig) -> Result<Self> {
        let name = format!(
            "{}+explore:{}/{}",
            inner.name(),
            config.probability,
            config.every
        );
        config
            .validate()
            .map_err(|e| PolicyError::InvalidName(name.clone(), e))?;
        Ok(Self {
            inner,
            config,
            name,
            episode: None,
        })
    }
}

/// The ChaCha8 generator of the exploration of episode `(seed, episode)`.
fn explore_rng(seed: u64, episode: u64) -> ChaCha8Rng {
    const DOMAIN: u64 = 0x6578_706c_6f72_652d; // "explore-"
    let mut rng = ChaCha8Rng::seed_from_u64(crate::random::splitmix64(seed ^ DOMAIN));
    rng.set_stream(episode);
    rng
}

impl Policy for Explored {
    fn name(&self) -> &str {
        &self.name
    }

    fn reset(&mut self, spec: &EpisodeSpec) -> Result<()> {
        self.episode = None;
        self.inner.reset(spec)?;
        self.episode = Some(Episode {
            rng: explore_rng(spec.seed, spec.episode),
            axes: spec.axes().collect(),
            held: spec.initial_controls(),
        });
        Ok(())
    }

    fn act(&mut self, obs: &Observation<'_>) -> Result<f64> {
        self.act_controls(obs).map(|c| c.first())
    }

    fn several_controls(&self) -> bool {
        self.inner.several_controls()
    }

    fn act_controls(&mut self, obs: &Observation<'_>) -> Result<Controls> {
        // The wrapped policy sees every interval, so its filter tracks the applied controls.
        let proposed = self.inner.act_controls(obs)?;
        let Some(ep) = self.episode.as_mut() else {
            return Err(PolicyError::NotReset(self.name.clone()));
        };
        if (obs.step + 1).is_multiple_of(self.config.every as u64) {
            // Every draw at every decision (whether to depart, then one per control), so the
            // stream's position does not depend on the outcomes.
            let explore = ep.rng.random::<f64>() < self.config.probability;
            let mut chosen = proposed;
            for (v, a) in chosen.iter_mut().zip(&ep.axes) {
                let u = ep.rng.random::<f64>();
                if explore {
                    *v = match self.config.draw {
                        Draw::Uniform => a.min + (a.max - a.min) * u,
                        Draw::Bounds if u < 0.5 => a.min,
                        Draw::Bounds => a.max,
                    };
                }
            }
            ep.held = chosen;
        }
        Ok(ep.held)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::episode::run_episode;
    use crate::{Constant, ConstantConfig};
    use physics::presets;

    fn explored(probability: f64, every: usize, draw: Draw) -> Explored {
        Explored::new(
            Box::new(Constant::new(ConstantConfig { lambda: 1.5 })),
            ExploreConfig {
                probability,
                every,
                draw,
            },
        )
        .unwrap()
    }

    fn controls(p: &mut Explored, episode: u64) -> Vec<f64> {
        let spec = EpisodeSpec {
            steps: 400,
            episode,
            ..presets::FIG2.spec()
        };
        run_episode(&spec, p).unwrap().controls
    }

    #[test]
    fn explores_at_its_rate_holds_between_decisions_and_repeats() {
        let mut p = explored(0.3, 10, Draw::Uniform);
        let a = controls(&mut p, 3);
        assert_eq!(
            a,
            controls(&mut p, 3),
            "the same episode, the same controls"
        );
        assert_ne!(a, controls(&mut p, 4), "another episode, other draws");
        // Held over each decision's ten intervals (the first decision is made at step 9).
        for block in a[9..].chunks(10) {
            assert!(block.iter().all(|&c| c == block[0]), "{block:?}");
        }
        assert!(
            a[..9].iter().all(|&c| c == 0.0),
            "the initial control until then"
        );
        let decisions: Vec<f64> = a[9..].iter().step_by(10).copied().collect();
        let random = decisions.iter().filter(|&&c| c != 1.5).count();
        assert!(decisions.iter().all(|c| (-4.0..=4.0).contains(c)));
        // 39 decisions at p = 0.3: mean 11.7, sd 2.9; [3, 22] is beyond 3 sd either side.
        assert!(
            (3..=22).contains(&random),
            "{random} of {}",
            decisions.len()
        );
    }

    #[test]
    fn probability_zero_is_the_policy_and_one_never_is() {
        let never = explored(0.0, 1, Draw::Uniform);
        assert!(controls(&mut { never }, 1).iter().all(|&c| c == 1.5));
        assert!(
            controls(&mut explored(1.0, 1, Draw::Uniform), 1)
                .iter()
                .all(|&c| c != 1.5)
        );
        let bang = controls(&mut explored(1.0, 1, Draw::Bounds), 1);
        assert!(bang.iter().all(|&c| c == 4.0 || c == -4.0));
        let high = bang.iter().filter(|&&c| c == 4.0).count();
        // 400 fair coins: mean 200, sd 10.
        assert!((150..=250).contains(&high), "{high}");
    }

    /// On two controls a departure replaces both, each on its own bounds; the wrapped
    /// policy's answers are kept otherwise; a one-control policy stays one-control.
    #[test]
    fn departures_draw_every_control_on_its_own_bounds() {
        use physics::ControlAxis;
        let spec = EpisodeSpec {
            steps: 300,
            more_controls: vec![ControlAxis {
                min: 0.0,
                max: 0.5,
                initial: 0.25,
            }],
            model: physics::ModelSpec::Custom(std::sync::Arc::new(two_drives())),
            ..presets::FIG2.spec()
        };
        let constant = || Box::new(Constant::new(ConstantConfig { lambda: 0.1 }));
        let config = |probability| ExploreConfig {
            probability,
            every: 1,
            draw: Draw::Uniform,
        };
        let run = |p: &mut Explored| run_episode(&spec, p).unwrap().controls;
        let mut kept = Explored::new(constant(), config(0.0)).unwrap();
        assert!(kept.several_controls());
        assert!(run(&mut kept).iter().all(|&c| c == 0.1));
        let all = run(&mut Explored::new(constant(), config(1.0)).unwrap());
        assert_eq!(all.len(), 2 * spec.steps);
        let (x, y): (Vec<f64>, Vec<f64>) = all.chunks(2).map(|c| (c[0], c[1])).unzip();
        assert!(x.iter().all(|v| (-4.0..=4.0).contains(v)));
        assert!(y.iter().all(|v| (0.0..=0.5).contains(v)));
        // Uniform draws: means near the bounds' midpoints (300 draws: sd 0.13 and 0.008).
        let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
        assert!(mean(&x).abs() < 0.7, "{}", mean(&x));
        assert!((mean(&y) - 0.25).abs() < 0.05, "{}", mean(&y));
        let one = Explored::new(
            Box::new(crate::Linear::new(crate::LinearConfig::default())),
            config(0.5),
        )
        .unwrap();
        assert!(!one.several_controls());
    }

    /// A qubit with drives about x and y.
    fn two_drives() -> physics::models::CustomSpec {
        let file = physics::model_file::ModelFile::parse(
            r#"
name = "two-drives"
hamiltonian = "0"
[[subsystems]]
name = "q"
kind = "qubit"
[[controls]]
hamiltonian = "sx / 2"
min = -4
max = 4
[[controls]]
hamiltonian = "sy / 2"
min = 0
max = 0.5
[[channels]]
op = "sm"
eta = 0.7
"#,
            &[],
        )
        .unwrap();
        file.spec
    }

    #[test]
    fn refuses_bad_settings() {
        for (p, every) in [(-0.1, 1), (1.5, 1), (f64::NAN, 1), (0.5, 0)] {
            assert!(
                Explored::new(
                    Box::new(Constant::new(ConstantConfig { lambda: 0.0 })),
                    ExploreConfig {
                        probability: p,
                        every,
                        draw: Draw::Uniform,
                    }
                )
                .is_err(),
                "{p} {every}"
            );
        }
    }
}
