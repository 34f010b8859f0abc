//! The learning chain from the command line: `qloop dataset` writes teacher trajectories,
//! `qloop train` trains a tiny transformer on them, and the checkpoint loads as the
//! `transformer` policy that `qloop control` serves.

use physics::episode::EpisodeSpec;
use std::process::Command;

fn qloop(args: &[&str]) -> serde_json::Value {
    let out = Command::new(env!("CARGO_BIN_EXE_qloop"))
        .args(args)
        .env("RUST_LOG", "warn")
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "qloop {args:?}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).unwrap_or_else(|e| {
        panic!(
            "qloop {args:?} did not print JSON ({e}): {}",
            String::from_utf8_lossy(&out.stdout)
        )
    })
}

#[test]
fn dataset_then_train_then_serve_the_transformer() {
    let dir = std::env::temp_dir().join(format!("qloop-learn-{}", std::process::id()));
    let (data, model) = (dir.join("data"), dir.join("model"));
    let d = qloop(&[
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
    assert!(d["teacher_mean_final_fidelity"].as_f64().unwrap() > 0.5);
    assert!(data.join("metadata.json").exists());
    let t = qloop(&[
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
        steps: Some(20),
        ..Default::default()
    }
    .specs(1)
    .unwrap()
    .remove(0);
    let mut p =
        qloop::policies::policy_by_name("transformer", Some(model.to_str().unwrap())).unwrap();
    let run = controller_node::episode::run_episode(&spec, p.as_mut()).unwrap();
    assert_eq!(run.controls.len(), 20);
    assert!(run.controls.iter().all(|&l| spec.in_bounds(l)));
    // Without weights the shipped default model serves the paper's episode.
    let mut shipped = qloop::policies::policy_by_name("transformer", None).unwrap();
    let run = controller_node::episode::run_episode(&spec, shipped.as_mut()).unwrap();
    assert_eq!(run.controls.len(), 20);
    let missing = dir.join("missing");
    assert!(
        qloop::policies::policy_by_name("transformer", Some(missing.to_str().unwrap())).is_err()
    );
    assert!(qloop::policies::policy_by_name("greedy", Some("qubit-fig2")).is_err());
    std::fs::remove_dir_all(&dir).ok();
}
