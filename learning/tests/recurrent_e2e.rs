//! End to end: a greedy teacher's dataset, a few seconds of training of a small GRU, and the
//! trained `RecurrentPolicy` on the paper's qubit scenario (as `transformer_e2e.rs`:
//! `physics::presets::FIG2`, target +y, dt 0.03, 100 steps, bounds [-4, 4]) against the random
//! policy.

use learning::dataset::generate;
use learning::training::{TrainIo, train_net};
use learning::{
    DatasetConfig, FastRecurrent, RecurrentConfig, RecurrentKind, RecurrentNet, RecurrentPolicy,
    TrainConfig,
};
use physics::{EpisodeSpec, State, StateData, TargetSpec, presets};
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

/// A GRU of hidden 32 over a window of 10 steps: the loss stays near the teacher's marginal
/// distribution of bins (always -4) for the first ~600 steps, then falls; 1500 steps (~5 s
/// here) give a final fidelity of ~0.67 against random's ~0.48.
#[test]
fn trained_gru_beats_random_on_the_paper_scenario() {
    let data = generate(
        &DatasetConfig {
            trajectories: 200,
            seed: 7,
            ..DatasetConfig::default()
        },
        false,
    )
    .unwrap();
    let trained = train_net::<RecurrentNet>(
        &data,
        &RecurrentConfig {
            kind: RecurrentKind::Gru,
            hidden: 32,
            window: 10,
            ..RecurrentConfig::default()
        },
        &TrainConfig {
            lr: 1e-2,
            batch_size: 32,
            epochs: 1000,
            patience: 1000,
            val_fraction: 0.1,
            max_steps: Some(1500),
            max_seconds: Some(60.0),
            eval_every: 250,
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
    assert!(r.best_val_loss() < r.initial_val_loss - 0.5, "{r:?}");
    let policy =
        RecurrentPolicy::new(FastRecurrent::from_varmap(&trained.config, &trained.varmap).unwrap())
            .with_training_data(r.data.clone());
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
    eprintln!(
        "final fidelity over {episodes} episodes: gru {:.3} +- {:.3}, random {:.3} +- {:.3}",
        ours.mean, ours.sem, random.mean, random.sem
    );
    let sem = (ours.sem * ours.sem + random.sem * random.sem).sqrt();
    assert!(
        ours.mean - random.mean > 5.0 * sem,
        "gru {ours:?} vs random {random:?}"
    );
    // The policy refuses an episode of another target than its data's.
    let mut p = policy.clone();
    let other = EpisodeSpec {
        target: TargetSpec::Bloch([0.0, 0.0, 1.0]),
        ..scenario(0)
    };
    assert!(p.reset(&other).is_err());
}
