//! Tests of the refinement: return conditioning, open-loop labels, the relabelling loop.

use super::*;
use crate::DTYPE;
use crate::decision::{DecisionTransformerPolicy, Decode, DtConfig, DtEpisode, DtNet};
use crate::training::init::seeded_var_builder;
use candle_core::Device;
use candle_nn::VarMap;
use physics::EpisodeSpec;
use policies::episode::run_episode;
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

#[test]
fn conditioning_on_the_return_selects_the_actions_of_that_return() {
    // Synthetic data on a tiny chain's token layout: episodes labelled with a high
    // return played bin 4 everywhere, those with a low return bin 0; records are noise on
    // [-4, 4] (the scaled records of the chain lie mostly within).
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
fn replayed(eps: &IsingEpisodes, cfg: &DtConfig, actions: &[u32], seed: u64, episode: u64) -> f64 {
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

#[test]
fn batched_rollouts_are_the_rollouts_simulated_alone() {
    // 21 episodes: one full block of sixteen and a partial one; random strings and a sampling
    // network (its decode streams are per episode, whatever the grouping).
    let cfg = DtConfig::tiny();
    let eps = IsingTask::tiny(3).episodes().unwrap();
    let strings = random_strings(&cfg, 4, 21);
    let vm = VarMap::new();
    let net = DtNet::new(&cfg, seeded_var_builder(&vm, 3, DTYPE, &Device::Cpu)).unwrap();
    let sampled = Actor::Net {
        net: &net,
        target_return: 0.5,
        decode: Decode::Sample { temperature: 1.0 },
        seed: 11,
    };
    for actor in [Actor::Fixed(&strings), sampled] {
        let batched = rollout::rollouts_with(&eps, &cfg, actor, 6, 2, 21, true).unwrap();
        let alone = rollout::rollouts_with(&eps, &cfg, actor, 6, 2, 21, false).unwrap();
        assert_eq!(batched.len(), 21);
        assert_eq!(batched, alone);
        let episodes: Vec<u64> = batched.iter().map(|r| r.episode).collect();
        assert_eq!(episodes, (2..23).collect::<Vec<u64>>());
    }
}
