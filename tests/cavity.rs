//! The qubit + cavity chain as a user runs it: `qloop dataset --model qubit-cavity` (greedy
//! teacher on the reduced or the joint fidelity), `qloop train --stride`, and the checkpoint
//! served by `qloop control` against `qloop sim --model qubit-cavity` over loopback Zenoh.

mod common;
use common::{Guard, fails_with, json, qloop, wait_with_timeout};

use std::process::Stdio;
use std::time::Duration;

#[test]
fn cavity_dataset_strided_training_and_serving_over_zenoh() {
    let dir = std::env::temp_dir().join(format!("qloop-cavity-{}", std::process::id()));
    let (data, joint, model) = (dir.join("data"), dir.join("joint"), dir.join("model"));
    let d = json(&[
        "dataset",
        "--model",
        "qubit-cavity",
        "--out",
        data.to_str().unwrap(),
        "--trajectories",
        "24",
        "--steps",
        "40",
        "--seed",
        "3",
        "--json",
    ]);
    assert_eq!(d["steps"], 40);
    let meta: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(data.join("metadata.json")).unwrap())
            .unwrap();
    assert_eq!(meta["config"]["cavity"]["d"], 6);
    assert_eq!(meta["config"]["kappa"], 0.2);
    // The joint-fidelity teacher is another teacher: other controls, so other data.
    let j = json(&[
        "dataset",
        "--model",
        "qubit-cavity",
        "--teacher",
        "greedy=joint",
        "--out",
        joint.to_str().unwrap(),
        "--trajectories",
        "24",
        "--steps",
        "40",
        "--seed",
        "3",
        "--json",
    ]);
    assert_ne!(d["mean_final_fidelity"], j["mean_final_fidelity"]);
    let t = json(&[
        "train",
        "--data",
        data.to_str().unwrap(),
        "--out",
        model.to_str().unwrap(),
        "--preset",
        "tiny",
        "--stride",
        "4",
        "--max-steps",
        "5",
        "--batch",
        "8",
        "--json",
    ]);
    assert_eq!(t["steps"], 5);
    let cfg: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(model.join("model.json")).unwrap()).unwrap();
    assert_eq!(cfg["stride"], 4);
    // dr_scale = 1 / sqrt(stride dt): a token's noise has unit variance.
    assert!((cfg["dr_scale"].as_f64().unwrap() - 1.0 / (4.0f64 * 0.03).sqrt()).abs() < 1e-9);

    // The checkpoint serves a cavity episode, holding each decision over 4 steps.
    let spec = qloop::args::EpisodeArgs {
        trajectory: qloop::args::TrajectoryArgs {
            model: qloop::args::ModelArgs {
                model: Some(qloop::args::ModelKind::QubitCavity),
                ..Default::default()
            },
            steps: Some(40),
            init: Some("0,0,1".into()),
            ..Default::default()
        },
        ..Default::default()
    }
    .specs(1)
    .unwrap()
    .remove(0);
    let mut p = learning::policy_by_name("transformer", Some(model.to_str().unwrap())).unwrap();
    let run = policies::episode::run_episode(&spec, p.as_mut()).unwrap();
    assert_eq!(run.controls.len(), 40);
    for k in 0..40 {
        let held = if k < 3 {
            0.0
        } else {
            run.controls[4 * ((k + 1) / 4) - 1]
        };
        assert_eq!(run.controls[k], held, "step {k}");
    }
    // It refuses the bare qubit, which it was not trained for.
    let qubit = qloop::args::EpisodeArgs {
        trajectory: qloop::args::TrajectoryArgs {
            steps: Some(40),
            ..Default::default()
        },
        ..Default::default()
    }
    .specs(1)
    .unwrap()
    .remove(0);
    assert!(p.reset(&qubit).is_err());

    // Over the network: sim --model qubit-cavity, control --policy transformer.
    let port = transport::free_loopback_port().unwrap();
    let endpoint = transport::loopback_endpoint(port);
    let mut sim = Guard(
        qloop()
            .args([
                "sim",
                "--model",
                "qubit-cavity",
                "--listen",
                &endpoint,
                "--run",
                "cavity",
                "--episodes",
                "2",
                "--steps",
                "40",
                "--init",
                "0,0,1",
                "--json",
            ])
            .stdout(Stdio::piped())
            .spawn()
            .unwrap(),
    );
    std::thread::sleep(Duration::from_millis(300));
    let mut control = Guard(
        qloop()
            .args([
                "control",
                "--connect",
                &endpoint,
                "--run",
                "cavity",
                "--policy",
                "transformer",
                "--weights",
                model.to_str().unwrap(),
                "--episodes",
                "2",
            ])
            .stdout(Stdio::null())
            .spawn()
            .unwrap(),
    );
    assert!(wait_with_timeout(&mut sim.0, Duration::from_secs(60)).success());
    assert!(wait_with_timeout(&mut control.0, Duration::from_secs(30)).success());
    let mut out = String::new();
    std::io::Read::read_to_string(sim.0.stdout.as_mut().unwrap(), &mut out).unwrap();
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    let outcomes = v["outcomes"].as_array().unwrap();
    assert_eq!(outcomes.len(), 2);
    for o in outcomes {
        assert_eq!(o["missing"], 0, "{o}");
        assert_eq!(o["steps"], 40);
        let f = o["final_fidelity"].as_f64().unwrap();
        assert!((0.0..=1.0).contains(&f));
    }
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn cavity_dataset_flags_are_checked() {
    let out = std::env::temp_dir().join(format!("qloop-cavity-bad-{}", std::process::id()));
    let out = out.to_str().unwrap();
    fails_with(&["dataset", "-o", out, "--g", "0.3"], "--g applies to");
    fails_with(
        &["dataset", "-o", out, "--teacher", "greedy=joint"],
        "needs --model qubit-cavity",
    );
    fails_with(
        &[
            "dataset",
            "-o",
            out,
            "--model",
            "qubit-cavity",
            "--teacher",
            "paqs",
        ],
        "PaQS",
    );
    fails_with(
        &["dataset", "-o", out, "--model", "ising"],
        "unknown --model",
    );
}
