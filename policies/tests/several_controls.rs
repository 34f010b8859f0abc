//! Greedy feedback with several controls, on the heterodyne-detected qubit driven about x and y
//! (`systems/qubit-heterodyne.toml`), whose target lies between +x and +y on the equator: the
//! two-drive rule beats the same rule with the y drive held at 0, paired over the same noise;
//! every answer lies in its box; one-control policies refuse the model.

use physics::EpisodeSpec;
use physics::model_file::{ModelFile, overrides};
use policies::episode::{run_ensemble, run_episode};
use policies::registry::{PolicyConfig, build};
use policies::{Greedy, GreedyConfig};

/// Episode `episode` of the heterodyne file with `params` overridden.
fn spec(params: &[(&str, f64)], episode: u64) -> EpisodeSpec {
    let path =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../systems/qubit-heterodyne.toml");
    let file = ModelFile::read(&path, &overrides(params)).unwrap();
    EpisodeSpec {
        seed: 8,
        episode,
        ..file.episode().unwrap()
    }
}

#[test]
fn two_drives_beat_one_toward_a_target_off_both_axes() {
    let run = |name: &str, params: &'static [(&'static str, f64)]| {
        let cfg: PolicyConfig = name.parse().unwrap();
        run_ensemble(|e| spec(params, e), 200, || build(&cfg), 0).unwrap()
    };
    let both = run("greedy", &[]);
    let x_only = run("greedy", &[("drive_y_max", 0.0)]);
    let zero = run("zero", &[]);
    let gain = both.paired(&x_only, |r| r.average).unwrap();
    eprintln!(
        "time-averaged fidelity: two drives {:.4}, x drive only {:.4}, zero {:.4}; paired gain {:+.4} ± {:.4}",
        both.average_fidelity().mean,
        x_only.average_fidelity().mean,
        zero.average_fidelity().mean,
        gain.mean,
        gain.sem
    );
    assert!(gain.mean > 5.0 * gain.sem && gain.mean > 0.02, "{gain:?}");
    assert!(x_only.average_fidelity().mean > zero.average_fidelity().mean);
}

#[test]
fn every_answer_uses_both_drives_within_their_box() {
    for episode in 0..4 {
        let s = spec(&[], episode);
        let run = run_episode(&s, &mut Greedy::default()).unwrap();
        assert_eq!(run.controls.len(), 2 * s.steps);
        for pair in run.controls.chunks(2) {
            assert!(pair.iter().all(|l| (-4.0..=4.0).contains(l)), "{pair:?}");
        }
        assert!(run.controls.chunks(2).any(|p| p[0].abs() > 0.5));
        assert!(run.controls.chunks(2).any(|p| p[1].abs() > 0.5));
        // The numeric path (the eigendecomposition) holds the state as well.
        let numeric = run_episode(
            &s,
            &mut Greedy::new(GreedyConfig {
                force_numeric: true,
                ..GreedyConfig::default()
            }),
        )
        .unwrap();
        assert!((numeric.final_fidelity() - run.final_fidelity()).abs() < 0.05);
    }
}

#[test]
fn one_control_policies_refuse_a_two_control_model() {
    let s = spec(&[], 0);
    let cfg: PolicyConfig = "paqs".parse().unwrap();
    let mut paqs = build(&cfg);
    let err = run_episode(&s, paqs.as_mut()).unwrap_err().to_string();
    assert!(err.contains("2 control Hamiltonians"), "{err}");
    for name in ["zero", "constant=1.5", "random=3"] {
        let cfg: PolicyConfig = name.parse().unwrap();
        let mut p = build(&cfg);
        assert!(p.several_controls());
        let run = run_episode(&s, p.as_mut()).unwrap();
        assert_eq!(run.controls.len(), 2 * s.steps, "{name}");
    }
}
