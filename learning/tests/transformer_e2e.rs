//! End to end: a greedy teacher's dataset, a few seconds of training, and the trained
//! `TransformerPolicy` on the paper's qubit scenario (`physics::presets::FIG2`: eta 0.7, kappa
//! 1, eps 0; target Bloch (0, 1, 0); initial Bloch (2 sqrt(35) / 12, 0, 1/6), here as a pure
//! state; dt 0.03, 100 steps, bounds [-4, 4]) against the random policy.

use learning::dataset::generate;
use learning::training::{TrainIo, train};
use learning::{DatasetConfig, FastNet, ModelConfig, TrainConfig, TransformerPolicy};
use physics::{EpisodeSpec, State, StateData, presets};
use policies::Policy;
use policies::episode::run_ensemble;
use policies::{PolicyConfig, RandomConfig, build};

fn scenario(episode: u64) -> EpisodeSpec {
    // The pure-state representation of the paper's initial state (the preset's is a density
    // matrix).
    let initial = State::pure_from_bloch(presets::paper_initial_bloch()).unwrap();
    EpisodeSpec {
        seed: 2024,
        episode,
        initial: StateData::from_state(&initial),
        ..presets::FIG2.spec()
    }
}

#[test]
fn trained_transformer_beats_random_on_the_paper_scenario() {
    let data = generate(
        &DatasetConfig {
            trajectories: 300,
            seed: 7,
            ..DatasetConfig::default()
        },
        false,
    )
    .unwrap();
    let trained = train(
        &data,
        // A small model: the default one (2 + 2 layers, d 64) costs ~0.5-1.5 s per step of 16
        // trajectories here, too slow for a test.
        &ModelConfig {
            encoder_layers: 1,
            decoder_layers: 1,
            d_model: 32,
            heads: 2,
            ff: 64,
            ..ModelConfig::default()
        },
        &TrainConfig {
            lr: 3e-3,
            batch_size: 16,
            epochs: 1000,
            patience: 1000,
            val_fraction: 0.1,
            max_steps: Some(50),
            max_seconds: Some(60.0),
            eval_every: 20,
            ..TrainConfig::default()
        },
        &TrainIo::default(),
    )
    .unwrap();
    let r = &trained.report;
    eprintln!(
        "teacher mean final fidelity {:.3}; val loss {:.3} -> {:.3} in {} steps ({:.1} ms each)",
        data.mean_final_fidelity(),
        r.initial_val_loss,
        r.best_val_loss(),
        r.steps,
        r.step_ms
    );
    let policy =
        TransformerPolicy::new(FastNet::from_varmap(&trained.config, &trained.varmap).unwrap());
    let episodes = 200;
    let ours = run_ensemble(
        scenario,
        episodes,
        || -> Box<dyn Policy> { Box::new(policy.clone()) },
        0,
    )
    .unwrap()
    .final_fidelity();
    let random = run_ensemble(
        scenario,
        episodes,
        || build(&PolicyConfig::Random(RandomConfig { seed: 1 })),
        0,
    )
    .unwrap()
    .final_fidelity();
    let greedy = run_ensemble(
        scenario,
        episodes,
        || build(&"greedy".parse::<PolicyConfig>().unwrap()),
        0,
    )
    .unwrap()
    .final_fidelity();
    eprintln!(
        "final fidelity over {episodes} episodes: transformer {:.3} +- {:.3}, greedy {:.3} +- {:.3}, random {:.3} +- {:.3}",
        ours.mean, ours.sem, greedy.mean, greedy.sem, random.mean, random.sem
    );
    let sem = (ours.sem * ours.sem + random.sem * random.sem).sqrt();
    assert!(
        ours.mean - random.mean > 5.0 * sem,
        "transformer {ours:?} vs random {random:?}"
    );
}
