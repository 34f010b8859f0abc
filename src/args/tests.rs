//! Tests of [`super`]: the args module's unit tests, apart so that the module reads at once.

use super::*;
use physics::models::{IsingParams, QubitParams};

#[test]
fn defaults_are_the_paper_scenarios_and_foreign_flags_are_rejected() {
    let a = ModelArgs::default();
    assert_eq!(a.spec(4).unwrap(), ModelSpec::Qubit(QubitParams::default()));
    let a = ModelArgs {
        model: Some(ModelKind::Qubit),
        cavity: CavityArgs {
            omega: Some(1.0),
            ..Default::default()
        },
        ..Default::default()
    };
    assert!(a.spec(4).unwrap_err().to_string().contains("--omega"));
    let a = ModelArgs {
        model: Some(ModelKind::Ising),
        ising: IsingArgs {
            n: vec![4, 6],
            ..Default::default()
        },
        ..Default::default()
    };
    assert!(a.single_n().is_err());
    assert!(matches!(
        a.spec(6).unwrap(),
        ModelSpec::Ising(IsingParams { n: 6, .. })
    ));
    assert!(parse_bloch("0, 1,0").unwrap() == [0.0, 1.0, 0.0]);
    assert!(parse_bloch("0,1").is_err());
    assert!(
        parse_bloch("0,inf,0")
            .unwrap_err()
            .to_string()
            .contains("finite")
    );
}

#[test]
fn episodes_are_checked_counted_and_expanded() {
    let args = EpisodeArgs {
        trajectory: TrajectoryArgs {
            steps: Some(10),
            ..Default::default()
        },
        episodes: Some(3),
        ..Default::default()
    };
    let e = args.episodes(1).unwrap();
    assert_eq!((e.count, e.first.steps, e.channels), (3, 10, 1));
    let indices: Vec<u64> = e.specs().iter().map(|s| s.episode).collect();
    assert_eq!(indices, [0, 1, 2]);
    assert!(e.memory(2) > e.memory(1));
    assert!(e.check_memory(1, "test").is_ok());
    let huge = Episodes {
        count: u64::from(u32::MAX),
        ..e
    };
    let err = huge.check_memory(1000, "test").unwrap_err().to_string();
    assert!(
        err.contains("1000 runs") && err.contains("--episodes or --steps"),
        "{err}"
    );
    let bad = EpisodeArgs {
        trajectory: TrajectoryArgs {
            model: ModelArgs {
                channel: ChannelArgs {
                    eta: Some(1.5),
                    ..Default::default()
                },
                ..Default::default()
            },
            ..Default::default()
        },
        ..Default::default()
    };
    let err = bad.episodes(1).unwrap_err().to_string();
    assert!(
        err.contains("1.5 for --eta") && err.contains("(0, 1]"),
        "{err}"
    );
    let bad = EpisodeArgs {
        trajectory: TrajectoryArgs {
            steps: Some(0),
            ..Default::default()
        },
        ..Default::default()
    };
    assert!(bad.episodes(1).unwrap_err().to_string().contains("--steps"));
}

#[test]
fn each_model_group_has_its_heading_and_the_other_flags_keep_none() {
    let cmd = <TrajectoryArgs as clap::Args>::augment_args(clap::Command::new("t"));
    let heading = |id: &str| {
        cmd.get_arguments()
            .find(|a| a.get_id() == id)
            .unwrap_or_else(|| panic!("no argument {id}"))
            .get_help_heading()
    };
    assert_eq!(heading("eta"), Some("Measured channel (every model)"));
    assert_eq!(heading("eps"), Some("Qubit (qubit, qubit-cavity)"));
    assert_eq!(heading("omega"), Some("Cavity mode (qubit-cavity)"));
    assert_eq!(heading("lambda_t"), Some("Ising chain (ising)"));
    for id in ["model", "steps", "dt", "seed", "scheme", "init", "target"] {
        assert_eq!(heading(id), None, "--{id}");
    }
    // Every group's flag is refused, by name, on a model it does not apply to.
    let on_qubit = |a: ModelArgs| a.spec(4).unwrap_err().to_string();
    let g = ModelArgs {
        coupling: CouplingArgs { g: Some(1.0) },
        ..Default::default()
    };
    assert!(on_qubit(g).contains("--g applies to --model qubit-cavity, ising only"));
    let h = ModelArgs {
        model: Some(ModelKind::QubitCavity),
        ising: IsingArgs {
            h: Some(1.0),
            ..Default::default()
        },
        ..Default::default()
    };
    assert!(
        h.spec(4)
            .unwrap_err()
            .to_string()
            .contains("--h applies to --model ising only, not to --model qubit-cavity")
    );
    let eps = ModelArgs {
        qubit: QubitArgs { eps: Some(0.5) },
        ..ModelArgs::ising(4, None)
    };
    assert!(eps.spec(4).unwrap_err().to_string().contains("--eps"));
}
