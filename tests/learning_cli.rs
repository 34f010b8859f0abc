//! The learning chain from the command line: `qloop dataset` writes teacher trajectories,
//! `qloop train` trains a tiny transformer on them, and the checkpoint loads as the
//! `transformer` policy that `qloop control` serves.

use physics::episode::EpisodeSpec;
mod common;
use common::{fails_with, json};

#[test]
fn dataset_then_train_then_serve_the_transformer() {
    let dir = std::env::temp_dir().join(format!("qloop-learn-{}", std::process::id()));
    let (data, model) = (dir.join("data"), dir.join("model"));
    let d = json(&[
        "dataset",
        "--out",
        data.to_str().unwrap(),
        "--trajectories",
        "48",
        "--steps",
        "20",
        "--seed",
        "3",
        "--json",
    ]);
    assert_eq!(d["trajectories"], 48);
    assert!(d["mean_final_fidelity"].as_f64().unwrap() > 0.5);
    assert!(data.join("metadata.json").exists());
    let t = json(&[
        "train",
        "--data",
        data.to_str().unwrap(),
        "--out",
        model.to_str().unwrap(),
        "--preset",
        "tiny",
        "--max-steps",
        "30",
        "--batch",
        "8",
        "--lr",
        "3e-3",
        "--json",
    ]);
    assert_eq!(t["steps"], 30);
    let (first, best) = (
        t["initial_val_loss"].as_f64().unwrap(),
        t["best_val_loss"].as_f64().unwrap(),
    );
    assert!(
        best < first,
        "validation loss did not fall: {first} -> {best}"
    );
    for f in ["model.safetensors", "model.json"] {
        assert!(model.join(f).exists(), "checkpoint lacks {f}");
    }
    // The checkpoint is a policy: it acts within the bounds of the paper's episode.
    let spec: EpisodeSpec = qloop::args::EpisodeArgs {
        trajectory: qloop::args::TrajectoryArgs {
            steps: Some(20),
            ..Default::default()
        },
        ..Default::default()
    }
    .specs(1)
    .unwrap()
    .remove(0);
    let mut p = learning::policy_by_name("transformer", Some(model.to_str().unwrap())).unwrap();
    let run = policies::episode::run_episode(&spec, p.as_mut()).unwrap();
    assert_eq!(run.controls.len(), 20);
    assert!(run.controls.iter().all(|&l| spec.in_bounds(l)));
    // Without weights the shipped default model serves the paper's episode.
    let mut shipped = learning::policy_by_name("transformer", None).unwrap();
    let run = policies::episode::run_episode(&spec, shipped.as_mut()).unwrap();
    assert_eq!(run.controls.len(), 20);
    let missing = dir.join("missing");
    assert!(learning::policy_by_name("transformer", Some(missing.to_str().unwrap())).is_err());
    assert!(learning::policy_by_name("greedy", Some("qubit-fig2")).is_err());
    std::fs::remove_dir_all(&dir).ok();
}

/// `qloop train --policy gru` on a tiny dataset writes a checkpoint that loads as the `gru`
/// policy (the loader `qloop control`, `demo` and `eval` use) and serves the paper's episode;
/// the loader refuses it as an `rnn`, and `rnn`/`gru` without weights is a clear error.
#[test]
fn dataset_then_train_then_serve_a_gru() {
    let dir = std::env::temp_dir().join(format!("qloop-learn-gru-{}", std::process::id()));
    let (data, model) = (dir.join("data"), dir.join("model"));
    json(&[
        "dataset",
        "--out",
        data.to_str().unwrap(),
        "--trajectories",
        "40",
        "--steps",
        "20",
        "--seed",
        "4",
        "--json",
    ]);
    let t = json(&[
        "train",
        "--policy",
        "gru",
        "--data",
        data.to_str().unwrap(),
        "--out",
        model.to_str().unwrap(),
        "--hidden",
        "16",
        "--window",
        "8",
        "--max-steps",
        "40",
        "--batch",
        "16",
        "--lr",
        "1e-2",
        "--json",
    ]);
    assert_eq!(t["steps"], 40);
    let (first, best) = (
        t["initial_val_loss"].as_f64().unwrap(),
        t["best_val_loss"].as_f64().unwrap(),
    );
    assert!(
        best < first,
        "validation loss did not fall: {first} -> {best}"
    );
    let cfg: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(model.join("model.json")).unwrap()).unwrap();
    assert_eq!(cfg["kind"], "gru");
    assert_eq!(cfg["hidden"], 16);
    assert_eq!(cfg["window"], 8);
    assert!(model.join("model.safetensors").exists() && model.join("train.json").exists());
    // Fine-tuning from the checkpoint starts at its best validation loss.
    let again = json(&[
        "train",
        "--policy",
        "gru",
        "--data",
        data.to_str().unwrap(),
        "--out",
        dir.join("again").to_str().unwrap(),
        "--hidden",
        "16",
        "--window",
        "8",
        "--max-steps",
        "1",
        "--init-from",
        model.to_str().unwrap(),
        "--json",
    ]);
    let start = again["initial_val_loss"].as_f64().unwrap();
    assert!((start - best).abs() < 1e-5, "{start} vs {best}");
    // DAgger: the GRU drives, the teacher labels; the network trains on both datasets joined.
    let driven = dir.join("driven");
    let d = json(&[
        "dataset",
        "--out",
        driven.to_str().unwrap(),
        "--trajectories",
        "16",
        "--steps",
        "20",
        "--seed",
        "5",
        "--driver",
        "gru",
        "--driver-weights",
        model.to_str().unwrap(),
        "--json",
    ]);
    assert_eq!(d["driver"], "gru");
    let loaded = learning::Dataset::load(&driven).unwrap();
    assert_eq!(loaded.config.driver.as_ref().unwrap().policy, "gru");
    assert_ne!(
        loaded.applied, loaded.control,
        "the driver's controls are not the labels"
    );
    let joined = json(&[
        "train",
        "--policy",
        "gru",
        "--data",
        data.to_str().unwrap(),
        "--data",
        driven.to_str().unwrap(),
        "--out",
        dir.join("dagger").to_str().unwrap(),
        "--hidden",
        "16",
        "--window",
        "8",
        "--max-steps",
        "2",
        "--init-from",
        model.to_str().unwrap(),
        "--readout",
        "mean",
        "--json",
    ]);
    assert_eq!(joined["steps"], 2);
    let cfg: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(dir.join("dagger").join("model.json")).unwrap(),
    )
    .unwrap();
    assert_eq!(cfg["readout"], "mean");
    // A transformer that reads its controls trains on the driven data too: its decoder
    // reads the controls the GRU applied.
    let transformer = json(&[
        "train",
        "--preset",
        "tiny",
        "--max-steps",
        "1",
        "--data",
        driven.to_str().unwrap(),
        "--out",
        dir.join("transformer").to_str().unwrap(),
        "--json",
    ]);
    assert_eq!(transformer["steps"], 1);
    // Size flags of the other kind of network are refused, not ignored.
    for (policy, flag, value, message) in [
        (
            "gru",
            "--preset",
            "tiny",
            "--preset applies to --policy transformer only",
        ),
        (
            "transformer",
            "--hidden",
            "16",
            "--hidden applies to --policy rnn and gru only",
        ),
        (
            "rnn",
            "--stride",
            "10",
            "--stride applies to --policy transformer only",
        ),
    ] {
        let data_dir = data.to_str().unwrap();
        let refused_dir = dir.join("refused");
        let refused_dir = refused_dir.to_str().unwrap();
        fails_with(
            &[
                "train",
                "--policy",
                policy,
                flag,
                value,
                "--data",
                data_dir,
                "--out",
                refused_dir,
            ],
            message,
        );
    }
    let spec: EpisodeSpec = qloop::args::EpisodeArgs {
        trajectory: qloop::args::TrajectoryArgs {
            steps: Some(20),
            ..Default::default()
        },
        ..Default::default()
    }
    .specs(1)
    .unwrap()
    .remove(0);
    let mut p = learning::policy_by_name("gru", Some(model.to_str().unwrap())).unwrap();
    assert_eq!(p.name(), "gru");
    let run = policies::episode::run_episode(&spec, p.as_mut()).unwrap();
    assert_eq!(run.controls.len(), 20);
    assert!(run.controls.iter().all(|&l| spec.in_bounds(l)));
    let wrong = learning::policy_by_name("rnn", Some(model.to_str().unwrap()))
        .err()
        .unwrap()
        .to_string();
    assert!(wrong.contains("not rnn"), "{wrong}");
    // Without weights rnn and gru are the shipped cavity models, which refuse the bare qubit.
    for kind in ["rnn", "gru"] {
        let mut p = learning::policy_by_name(kind, None).unwrap();
        let e = p.reset(&spec).err().unwrap().to_string();
        assert!(e.contains("qubit-cavity"), "{e}");
    }
    let e = learning::policy_by_name("gru", Some("cavity-rnn"))
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("no shipped gru model"), "{e}");
    // The transformer loader does not take a recurrent checkpoint.
    assert!(learning::policy_by_name("transformer", Some(model.to_str().unwrap())).is_err());
    std::fs::remove_dir_all(&dir).ok();
}

/// `qloop eval` on the paper's Fig. 2 scenario with the shipped weights: the JSON report has
/// every policy with a curve from t = 0 to T, the teacher and the transformer are far above
/// the random and zero policies (beyond 5 combined standard errors), the plot and the report
/// are written, and the inference-time table lists every policy.
#[test]
fn eval_reports_the_shipped_transformer_against_teacher_and_baselines() {
    let dir = std::env::temp_dir().join(format!("qloop-eval-{}", std::process::id()));
    let r = json(&[
        "eval",
        "--scenario",
        "fig2",
        "--trajectories",
        "200",
        "--timing-episodes",
        "2",
        "--out",
        dir.to_str().unwrap(),
        "--json",
    ]);
    let sc = &r["scenarios"][0];
    assert_eq!(sc["name"], "fig2");
    assert_eq!(sc["transformer_weights"], "qubit-fig2");
    let t = sc["t"].as_array().unwrap();
    assert_eq!(t.len(), 101);
    let get = |name: &str| -> (f64, f64) {
        let p = sc["policies"]
            .as_array()
            .unwrap()
            .iter()
            .find(|p| p["policy"] == name)
            .unwrap_or_else(|| panic!("no {name} in {sc}"));
        assert_eq!(p["mean"].as_array().unwrap().len(), 101);
        let f = &p["final_fidelity"];
        (f["mean"].as_f64().unwrap(), f["sem"].as_f64().unwrap())
    };
    let (random, zero) = (get("random"), get("zero"));
    for better in ["greedy", "paqs", "transformer"] {
        let b = get(better);
        for (base, base_name) in [(random, "random"), (zero, "zero")] {
            let gap = b.0 - base.0;
            let se = (b.1 * b.1 + base.1 * base.1).sqrt();
            assert!(gap > 5.0 * se, "{better} {b:?} vs {base_name} {base:?}");
        }
    }
    // The reference rows: each objective's optimum beats greedy on its own objective, paired
    // over the same noise, and the final fidelity's optimum is the open-loop park schedule's
    // or better, far above greedy's.
    let policy = |name: &str| {
        sc["policies"]
            .as_array()
            .unwrap()
            .iter()
            .find(|p| p["policy"] == name)
            .unwrap_or_else(|| panic!("no {name} in {sc}"))
            .clone()
    };
    let paired = |name: &str, objective: &str| {
        let q = &policy(name)["paired"];
        assert_eq!(q["against"], "greedy", "{name}: {q}");
        (
            q[objective]["mean"].as_f64().unwrap(),
            q[objective]["sem"].as_f64().unwrap(),
        )
    };
    assert!(policy("greedy")["paired"].is_null());
    let (gain, se) = paired("optimal", "average_fidelity");
    assert!(
        gain > 0.02 && gain > 5.0 * se,
        "optimal - greedy: {gain} +- {se}"
    );
    // The greedy-imitating transformer (softmax-mean readout) is within 0.005 of its teacher on
    // both objectives, paired over the same noise (measured on 1000 held-out episodes:
    // +0.003 time-averaged, +0.009 final).
    for objective in ["average_fidelity", "final_fidelity"] {
        let (gain, se) = paired("transformer", objective);
        assert!(
            gain > -0.005 + 3.0 * se,
            "transformer - greedy, {objective}: {gain} +- {se}"
        );
    }
    // The transformer taught by the optimum passes greedy, its old teacher.
    let (gain, se) = paired("transformer@qubit-fig2-optimal", "average_fidelity");
    assert!(
        gain > 0.01 && gain > 5.0 * se,
        "optimal-taught transformer - greedy: {gain} +- {se}"
    );
    // ... and comes within 0.005 of the optimum on the time-averaged fidelity (measured on 1000
    // held-out episodes: -0.0039 +- 0.0004, paired to optimal). Both are paired to greedy over
    // the same noise, so their difference is the paired difference; its s.e. is at most the
    // sum of the two.
    let (opt_gain, opt_se) = paired("optimal", "average_fidelity");
    assert!(
        opt_gain - gain < 0.005 + 3.0 * (se + opt_se),
        "optimal - optimal-taught transformer: {} (+- {})",
        opt_gain - gain,
        se + opt_se
    );
    let (gain, se) = paired("optimal=final", "final_fidelity");
    assert!(
        gain > 0.1 && gain > 5.0 * se,
        "optimal=final - greedy: {gain} +- {se}"
    );
    let (park, _) = get("park");
    let (best_final, best_se) = get("optimal=final");
    assert!(
        best_final > park - 3.0 * best_se,
        "{best_final} vs park {park}"
    );
    let average = |name: &str| policy(name)["average_fidelity"]["mean"].as_f64().unwrap();
    assert!(average("park") < average("greedy") - 0.1);
    assert!(std::path::Path::new(sc["plot"].as_str().unwrap()).exists());
    assert!(dir.join("eval.json").exists());
    let timed: Vec<&str> = r["inference"]
        .as_array()
        .unwrap()
        .iter()
        .map(|t| t["policy"].as_str().unwrap())
        .collect();
    assert_eq!(
        timed,
        [
            "transformer",
            "transformer@qubit-fig2-optimal",
            "greedy",
            "paqs",
            "random",
            "zero",
            "optimal",
            "optimal=final",
            "park"
        ]
    );
    fails_with(
        &["eval", "--scenario", "fig9", "--out", dir.to_str().unwrap()],
        "unknown scenario",
    );
    std::fs::remove_dir_all(&dir).ok();
}

/// Every shipped model loads from the binary, records the data it was trained on, serves an
/// episode of its own target, and refuses an episode of another target.
#[test]
fn shipped_models_serve_their_target_only() {
    use physics::TargetSpec;
    use policies::episode::run_episode;
    for m in learning::shipped::SHIPPED {
        let (mut p, data): (Box<dyn policies::Policy>, _) = if m.policy == "transformer" {
            let p = m.policy().unwrap();
            let data = p.trained_on().cloned();
            (Box::new(p), data)
        } else {
            let p = m.recurrent().unwrap();
            let data = p.trained_on().cloned();
            (Box::new(p), data)
        };
        let data = data.expect("a shipped model records its data");
        // An episode of its training distribution, shortened.
        let own = EpisodeSpec {
            steps: 10,
            ..data.spec(0, [0.0, 0.0, 1.0]).unwrap()
        };
        assert_eq!(
            run_episode(&own, p.as_mut()).unwrap().controls.len(),
            10,
            "{}",
            m.name
        );
        let other = EpisodeSpec {
            target: TargetSpec::Bloch([0.0, 0.0, 1.0]),
            ..own.clone()
        };
        assert!(
            run_episode(&other, p.as_mut()).is_err(),
            "{} served another target",
            m.name
        );
    }
    assert_eq!(learning::shipped::SHIPPED.len(), 7);
}

/// A folder in the working directory named like a shipped model but holding no checkpoint (a
/// dataset written to `cavity/`) does not hide the shipped model: `--weights cavity` and the
/// cavity scenario's defaults load the shipped networks; `./cavity` means the folder.
#[test]
fn a_data_folder_named_like_a_shipped_model_does_not_hide_it() {
    let dir = std::env::temp_dir().join(format!("qloop-shadow-{}", std::process::id()));
    std::fs::create_dir_all(dir.join("cavity")).unwrap();
    std::fs::create_dir_all(dir.join("cavity-gru")).unwrap();
    let run = |args: &[&str]| {
        common::qloop()
            .current_dir(&dir)
            .args(args)
            .output()
            .unwrap()
    };
    let out = run(&[
        "eval",
        "--scenario",
        "cavity",
        "--policy",
        "transformer,gru",
        "--trajectories",
        "2",
        "--timing-episodes",
        "0",
        "--json",
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let out = run(&[
        "eval",
        "--scenario",
        "cavity",
        "--policy",
        "transformer",
        "--weights",
        "./cavity",
        "--trajectories",
        "2",
    ]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("model.json"), "{err}");
    std::fs::remove_dir_all(&dir).ok();
}

/// The on-policy path end to end: a tiny transformer drives episodes (`qloop dataset
/// --driver`), then fine-tunes on them with the regret loss against the optimum, the anchor,
/// its own decoder tokens and two gradient shards; the regret it is validated on falls.
#[test]
fn a_transformer_fine_tunes_on_the_regret_over_its_own_episodes() {
    let dir = std::env::temp_dir().join(format!("qloop-learn-regret-{}", std::process::id()));
    let (data, model, driven, tuned) = (
        dir.join("data"),
        dir.join("model"),
        dir.join("driven"),
        dir.join("tuned"),
    );
    let s = |p: &std::path::Path| p.to_str().unwrap().to_string();
    json(&[
        "dataset",
        "--out",
        &s(&data),
        "--trajectories",
        "48",
        "--steps",
        "20",
        "--seed",
        "3",
        "--json",
    ]);
    json(&[
        "train",
        "--data",
        &s(&data),
        "--out",
        &s(&model),
        "--preset",
        "tiny",
        "--max-steps",
        "10",
        "--batch",
        "8",
        "--lr",
        "3e-3",
        "--json",
    ]);
    let d = json(&[
        "dataset",
        "--out",
        &s(&driven),
        "--trajectories",
        "40",
        "--steps",
        "20",
        "--seed",
        "4",
        "--teacher",
        "optimal",
        "--driver",
        "transformer",
        "--driver-weights",
        &s(&model),
        "--json",
    ]);
    assert_eq!(d["driver"], "transformer");
    let t = json(&[
        "train",
        "--data",
        &s(&driven),
        "--out",
        &s(&tuned),
        "--init-from",
        &s(&model),
        "--preset",
        "tiny",
        "--cross-entropy-weight",
        "0",
        "--regret-weight",
        "1",
        "--anchor-weight",
        "0.01",
        "--own-tokens",
        "1",
        "--shards",
        "2",
        "--max-steps",
        "20",
        "--batch",
        "8",
        "--lr",
        "3e-3",
        "--json",
    ]);
    let (first, best) = (
        t["initial_val_loss"].as_f64().unwrap(),
        t["best_val_loss"].as_f64().unwrap(),
    );
    // A regret is a time-averaged fidelity given up: between 0 and 1, and it falls.
    assert!(first > 0.0 && first < 1.0, "{first}");
    assert!(best < first, "the regret did not fall: {first} -> {best}");
    assert!(tuned.join("model.safetensors").exists());
    std::fs::remove_dir_all(&dir).ok();
}

/// The rotation loss trains a strided transformer on the qubit and a cavity mode: on its own
/// (`--cross-entropy-weight 0`, so validation scores it too) it is a reduced fidelity given up,
/// between 0 and 1, and it falls.
#[test]
fn a_strided_cavity_transformer_trains_on_the_rotation_loss() {
    let dir = std::env::temp_dir().join(format!("qloop-learn-rotation-{}", std::process::id()));
    let (data, model) = (dir.join("data"), dir.join("model"));
    let s = |p: &std::path::Path| p.to_str().unwrap().to_string();
    json(&[
        "dataset",
        "--model",
        "qubit-cavity",
        "--out",
        &s(&data),
        "--trajectories",
        "40",
        "--steps",
        "60",
        "--seed",
        "3",
        "--json",
    ]);
    let t = json(&[
        "train",
        "--data",
        &s(&data),
        "--out",
        &s(&model),
        "--preset",
        "tiny",
        "--stride",
        "10",
        "--record-only",
        "--cross-entropy-weight",
        "0",
        "--rotation-weight",
        "1",
        "--max-steps",
        "30",
        "--eval-every",
        "10",
        "--batch",
        "8",
        "--lr",
        "3e-3",
        "--json",
    ]);
    let (first, best) = (
        t["initial_val_loss"].as_f64().unwrap(),
        t["best_val_loss"].as_f64().unwrap(),
    );
    assert!(first > 0.0 && first < 1.0, "{first}");
    assert!(
        best < first,
        "the rotation loss did not fall: {first} -> {best}"
    );
    std::fs::remove_dir_all(&dir).ok();
}

/// A model file's two-level system through the learning chain: `qloop dataset --model-file`
/// (the Rabi example, its moving reference, the lookahead teacher) writes the file's model
/// into the data, a tiny transformer trained on them serves that model in `qloop eval
/// --model-file` (`transformer@<folder>`) and refuses another; the shipped qubit and
/// qubit + cavity files' data are the built-in models', byte for byte; a file without a qubit
/// is refused.
#[test]
fn a_model_files_dataset_trains_a_transformer_that_serves_its_system() {
    let dir = std::env::temp_dir().join(format!("qloop-learn-file-{}", std::process::id()));
    let (data, model) = (dir.join("data"), dir.join("model"));
    let system = |f: &str| format!("{}/systems/{f}", env!("CARGO_MANIFEST_DIR"));
    let d = json(&[
        "dataset",
        "--model-file",
        &system("qubit-dispersive.toml"),
        "--teacher",
        "greedy=lookahead",
        "--out",
        data.to_str().unwrap(),
        "--trajectories",
        "48",
        "--steps",
        "30",
        "--json",
    ]);
    assert_eq!(d["trajectories"], 48);
    let meta: serde_json::Value =
        serde_json::from_slice(&std::fs::read(data.join("metadata.json")).unwrap()).unwrap();
    let text = meta.to_string();
    assert!(text.contains("qubit-dispersive"), "{text}");
    assert!(text.contains("\"target_follows_drift\":true"), "{text}");
    let t = json(&[
        "train",
        "--data",
        data.to_str().unwrap(),
        "--out",
        model.to_str().unwrap(),
        "--preset",
        "tiny",
        "--max-steps",
        "30",
        "--batch",
        "8",
        "--lr",
        "3e-3",
        "--json",
    ]);
    assert!(t["best_val_loss"].as_f64().unwrap() < t["initial_val_loss"].as_f64().unwrap());
    let served = format!("transformer@{}", model.display());
    let e = json(&[
        "eval",
        "--model-file",
        &system("qubit-dispersive.toml"),
        "--steps",
        "30",
        "--policy",
        &format!("{served},zero"),
        "--trajectories",
        "16",
        "--json",
    ]);
    let rows = e["policies"].as_array().unwrap();
    assert_eq!(rows[0]["policy"], served.as_str());
    assert!(
        rows[0]["final_fidelity"]["mean"]
            .as_f64()
            .unwrap()
            .is_finite()
    );
    fails_with(
        &[
            "eval",
            "--model-file",
            &system("qubit.toml"),
            "--policy",
            &served,
        ],
        "trained for the qubit-dispersive model, not qubit",
    );
    // The shipped qubit file is the built-in qubit: the same data, byte for byte.
    let shard = |args: &[&str], name: &str| {
        let out = dir.join(name);
        let common = ["--trajectories", "16", "--seed", "4", "--json", "--out"];
        json(&[args, &common[..], &[out.to_str().unwrap()][..]].concat());
        std::fs::read(out.join("shard-00000.safetensors")).unwrap()
    };
    let file = shard(
        &["dataset", "--model-file", &system("qubit.toml")],
        "from-file",
    );
    assert!(
        file == shard(&["dataset"], "built-in"),
        "the file's data differ"
    );
    // So is the cavity file the built-in qubit + cavity (the mode in vacuum, the qubit's
    // reduced state the token): the same data, byte for byte.
    let cavity = shard(
        &[
            "dataset",
            "--model-file",
            &system("qubit-cavity.toml"),
            "--steps",
            "120",
        ],
        "cavity-file",
    );
    assert!(
        cavity
            == shard(
                &["dataset", "--model", "qubit-cavity", "--steps", "120"],
                "cavity-built-in"
            ),
        "the cavity file's data differ"
    );
    fails_with(
        &[
            "dataset",
            "--model-file",
            &system("ising.toml"),
            "--out",
            dir.join("chain").to_str().unwrap(),
        ],
        "first subsystem is not a qubit",
    );
    std::fs::remove_dir_all(&dir).ok();
}

/// The heterodyne example (two record channels, two drives) through the learning chain: its
/// dataset holds both channels' increments and both controls' labels per step, each control
/// binned on its own bounds; a tiny transformer and a small GRU trained on it (read by the
/// softmax mean by default, as networks of several controls are) read both channels and
/// answer both drives, in `qloop eval` and over Zenoh in `qloop demo` (whose
/// recording replays through the GRU and resimulates bit for bit), and hold
/// the qubit nearer the target than no feedback (zero control leaves the ground state at
/// fidelity 1/2 to the equatorial target, exactly); they refuse a one-control system, and a
/// drive without a bound is refused by the dataset.
#[test]
fn a_two_channel_two_control_dataset_trains_networks_that_answer_both_drives() {
    let dir = std::env::temp_dir().join(format!("qloop-learn-het-{}", std::process::id()));
    let data = dir.join("data");
    let system = |f: &str| format!("{}/systems/{f}", env!("CARGO_MANIFEST_DIR"));
    let het = system("qubit-heterodyne.toml");
    let (trajectories, steps) = (96, 40);
    json(&[
        "dataset",
        "--model-file",
        &het,
        "--out",
        data.to_str().unwrap(),
        "--trajectories",
        &trajectories.to_string(),
        "--steps",
        &steps.to_string(),
        "--bins",
        "21",
        "--json",
    ]);
    let d = learning::Dataset::load(&data).unwrap();
    assert_eq!((d.channels(), d.controls()), (2, 2));
    assert_eq!(d.dr.len(), trajectories * steps * 2);
    assert_eq!(d.control.len(), trajectories * steps * 2);
    assert_eq!(d.config.more_bins.len(), 1);
    for (j, (&c, &b)) in d.control.iter().zip(&d.bin).enumerate() {
        let grid = d.config.control_bins();
        assert_eq!(grid.of(j % 2).index(c as f64) as u32, b, "label {j}");
    }
    // Both drives act: the greedy teacher uses the y drive as well as the x drive.
    assert!(d.control.iter().skip(1).step_by(2).any(|&y| y.abs() > 0.5));
    let train = |policy: &str, extra: &[&str]| {
        let out = dir.join(policy);
        let common = [
            "train",
            "--policy",
            policy,
            "--data",
            data.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
            "--json",
        ];
        let t = json(&[&common[..], extra].concat());
        assert!(
            t["best_val_loss"].as_f64().unwrap() < t["initial_val_loss"].as_f64().unwrap(),
            "{policy}: {t}"
        );
        // Several controls: read by the softmax mean unless told otherwise.
        let config: serde_json::Value =
            serde_json::from_slice(&std::fs::read(out.join("model.json")).unwrap()).unwrap();
        assert_eq!(config["readout"], "mean", "{policy}");
        format!("{policy}@{}", out.display())
    };
    let transformer = train(
        "transformer",
        &[
            "--preset",
            "tiny",
            "--max-steps",
            "80",
            "--batch",
            "16",
            "--lr",
            "3e-3",
        ],
    );
    let gru = train(
        "gru",
        &[
            "--hidden",
            "32",
            "--max-steps",
            "200",
            "--batch",
            "64",
            "--lr",
            "3e-3",
        ],
    );
    let e = json(&[
        "eval",
        "--model-file",
        &het,
        "--steps",
        &steps.to_string(),
        "--policy",
        &format!("{transformer},{gru},zero"),
        "--trajectories",
        "64",
        "--json",
    ]);
    let rows = e["policies"].as_array().unwrap();
    let average = |row: &serde_json::Value| {
        let a = &row["average_fidelity"];
        (a["mean"].as_f64().unwrap(), a["sem"].as_f64().unwrap())
    };
    let zero = average(&rows[2]);
    assert!((zero.0 - 0.5).abs() < 1e-9, "{zero:?}");
    for row in &rows[..2] {
        let (mean, sem) = average(row);
        assert!(
            mean > 0.6 && mean > 0.5 + 5.0 * sem,
            "{}: average fidelity {mean} ± {sem} against zero's 0.5",
            row["policy"]
        );
    }
    // Over Zenoh: the GRU serves both drives, nothing missing or rejected.
    let weights = gru.split_once('@').unwrap().1;
    let demo = json(&[
        "demo",
        "--model-file",
        &het,
        "--steps",
        &steps.to_string(),
        "--policy",
        "gru",
        "--weights",
        weights,
        "--episodes",
        "2",
        "--out",
        dir.join("runs").to_str().unwrap(),
        "--json",
    ]);
    let row = &demo["policies"][0];
    assert_eq!(row["policy"], "gru");
    assert_eq!(
        (row["missing"].as_u64(), row["rejected"].as_u64()),
        (Some(0), Some(0))
    );
    assert!(row["final_fidelity"]["mean"].as_f64().unwrap() > 0.5);
    // The recording replays through the GRU (both controls of every answer, bit for bit) and
    // resimulates.
    let recording = demo["recording"].as_str().unwrap();
    let replay = json(&["replay", recording, "--weights", weights, "--json"]);
    assert_eq!(replay["divergence"], serde_json::Value::Null, "{replay}");
    assert_eq!(replay["compared"].as_u64(), Some(2 * steps as u64));
    let resim = json(&["resim", recording, "--json"]);
    assert_eq!(resim["divergence"], serde_json::Value::Null, "{resim}");
    fails_with(
        &[
            "eval",
            "--model-file",
            &system("qubit-dispersive.toml"),
            "--policy",
            &transformer,
        ],
        "trained for the qubit-heterodyne model, not qubit-dispersive",
    );
    fails_with(
        &[
            "dataset",
            "--model-file",
            &het,
            "--param",
            "drive_y_max=0",
            "--out",
            dir.join("unbounded").to_str().unwrap(),
        ],
        "every control needs a positive bound",
    );
    std::fs::remove_dir_all(&dir).ok();
}
