//! `greedy=lookahead`: on a Rabi-driven qubit (`systems/qubit-dispersive.toml`), where the drive
//! competes with the control, deciding on the fidelity at the end of the acting interval under
//! the whole dynamics beats the instantaneous rule, paired over the same noise.

use physics::model_file::ModelFile;
use physics::{EpisodeSpec, TargetSpec};
use policies::episode::run_ensemble;
use policies::registry::{PolicyConfig, build};

fn spec(episode: u64) -> EpisodeSpec {
    let path =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../systems/qubit-dispersive.toml");
    let file = ModelFile::read(&path, &[]).unwrap();
    // The file's episode (from |0>), with the fixed target +y.
    EpisodeSpec {
        steps: 200,
        seed: 3,
        episode,
        target: TargetSpec::Bloch([0.0, 1.0, 0.0]),
        target_follows_drift: false,
        ..file.episode().unwrap()
    }
}

#[test]
fn lookahead_beats_the_instantaneous_rule_against_a_drive() {
    let run = |name: &str| {
        let cfg: PolicyConfig = name.parse().unwrap();
        run_ensemble(spec, 96, || build(&cfg), 0).unwrap()
    };
    let (greedy, ahead, zero) = (run("greedy"), run("greedy=lookahead"), run("zero"));
    let gain = ahead.paired(&greedy, |r| r.average).unwrap();
    eprintln!(
        "time-averaged fidelity: lookahead {:.4}, greedy {:.4}, zero {:.4}; paired gain {:+.4} ± {:.4}",
        ahead.average_fidelity().mean,
        greedy.average_fidelity().mean,
        zero.average_fidelity().mean,
        gain.mean,
        gain.sem
    );
    assert!(gain.mean > 3.0 * gain.sem, "no gain: {gain:?}");
    assert!(greedy.average_fidelity().mean > zero.average_fidelity().mean + 0.2);
}

/// The shipped file's own target, the reference oscillation that follows the Rabi drive: the
/// lookahead rule keeps the qubit in phase with it (Vijay et al.'s stabilised Rabi
/// oscillations), the drive alone lets the phase diffuse; the rules that hold a fixed target
/// refuse it.
#[test]
fn lookahead_holds_the_rabi_oscillation_in_phase_with_its_reference() {
    let moving = |episode: u64| EpisodeSpec {
        target: TargetSpec::Bloch([0.0, 0.0, 1.0]),
        target_follows_drift: true,
        steps: 600,
        ..spec(episode)
    };
    let run = |name: &str| {
        let cfg: PolicyConfig = name.parse().unwrap();
        run_ensemble(moving, 96, || build(&cfg), 0).unwrap()
    };
    let (ahead, zero) = (run("greedy=lookahead"), run("zero"));
    let gain = ahead.paired(&zero, |r| r.last).unwrap();
    eprintln!(
        "final fidelity to the reference: lookahead {:.4}, drive alone {:.4}; paired {:+.4} ± {:.4}",
        ahead.final_fidelity().mean,
        zero.final_fidelity().mean,
        gain.mean,
        gain.sem
    );
    assert!(gain.mean > 5.0 * gain.sem && gain.mean > 0.15, "{gain:?}");
    assert!(ahead.final_fidelity().mean > 0.75);
    for name in ["greedy", "paqs"] {
        let cfg: PolicyConfig = name.parse().unwrap();
        let err = build(&cfg).reset(&moving(0)).unwrap_err().to_string();
        assert!(err.contains("follows the drift"), "{name}: {err}");
    }
}
