//! `--model-file` as a user runs it: a model that is not built in (two record channels, two
//! controls) served
//! by `qloop sim` and controlled by `qloop control` as separate processes on loopback, the
//! recording resimulated and replayed bit for bit; `qloop ensemble` of a shipped file equal to
//! the built-in model's; clear errors for flags that do not belong and for damaged files.

mod common;
use common::{fails_with, json, qloop, sim_and_control};

fn system(name: &str) -> String {
    format!("{}/systems/{name}", env!("CARGO_MANIFEST_DIR"))
}

/// `qloop resim` of the recording `rec` compares `values` numbers without a divergence, and
/// `qloop replay --policy policy` finds its `controls` controls identical.
fn assert_resim_and_replay(rec: &std::path::Path, values: u64, policy: &str, controls: u64) {
    let rec = rec.to_str().unwrap();
    let resim = json(&["resim", rec, "--json"]);
    assert_eq!(resim["compared"], values, "{resim}");
    assert!(resim["divergence"].is_null(), "{resim}");
    let out = qloop()
        .args(["replay", rec, "--policy", policy])
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success() && text.contains(&format!("{controls} controls identical")),
        "{text}"
    );
}

#[test]
fn a_model_file_runs_over_zenoh_and_its_recording_replays_bit_for_bit() {
    let dir = std::env::temp_dir().join(format!("qloop-model-file-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let rec = dir.join("heterodyne.mcap");
    let model = system("qubit-heterodyne.toml");
    // The controller has no model file: it builds its filter from the spec's operators.
    let v = sim_and_control(
        "mf",
        &["--model-file", &model, "--steps", "30"],
        "greedy",
        2,
        &rec,
    );
    let outcomes = v["outcomes"].as_array().unwrap();
    assert_eq!(outcomes.len(), 2);
    for o in outcomes {
        assert_eq!(o["missing"], 0, "{o}");
        assert_eq!(o["rejected"], 0, "{o}");
        assert!(o["final_fidelity"].as_f64().unwrap() > 0.0);
    }
    // Two controls per answer (the drives about x and y), both used; the truth and the
    // measurements carry both as applied.
    let recording = recordings::read_recording(&rec).unwrap();
    let controls: Vec<(String, messages::v1::Control)> = recording.decode_leaf("control").unwrap();
    assert_eq!(controls.len(), 60);
    assert!(controls.iter().all(|(_, c)| c.lambda.len() == 2));
    assert!(controls.iter().any(|(_, c)| c.lambda[0] != c.lambda[1]));
    let truth: Vec<(String, messages::v1::Truth)> = recording.decode_leaf("truth").unwrap();
    assert!(truth.iter().all(|(_, t)| t.more_lambda.len() == 1));
    let measurements: Vec<(String, messages::v1::Measurement)> =
        recording.decode_leaf("measurement").unwrap();
    assert!(measurements.iter().all(|(_, m)| m.more_applied.len() == 1));
    // 2 episodes x 30 steps x (two record increments and the truth's fidelity).
    assert_resim_and_replay(&rec, 180, "greedy", 60);
    std::fs::remove_dir_all(&dir).ok();
}

/// The Rabi example over Zenoh: the dispersive file's target follows the drive, the spec says
/// so, and the controller's lookahead aims at it; the recording resimulates (the truth's
/// fidelity to the moving target included) and replays bit for bit.
#[test]
fn the_rabi_example_runs_over_zenoh_and_replays_bit_for_bit() {
    let dir = std::env::temp_dir().join(format!("qloop-rabi-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let rec = dir.join("rabi.mcap");
    let model = system("qubit-dispersive.toml");
    let v = sim_and_control(
        "rabi",
        &["--model-file", &model, "--steps", "60"],
        "greedy=lookahead",
        2,
        &rec,
    );
    for o in v["outcomes"].as_array().unwrap() {
        assert_eq!(o["missing"], 0, "{o}");
        assert_eq!(o["rejected"], 0, "{o}");
    }
    let recording = recordings::read_recording(&rec).unwrap();
    let specs: Vec<(String, messages::v1::EpisodeSpec)> = recording.decode_leaf("spec").unwrap();
    assert!(specs.iter().all(|(_, s)| s.target_follows_drift));
    // 2 episodes x 60 steps x (one record increment and the truth's fidelity).
    assert_resim_and_replay(&rec, 240, "greedy=lookahead", 120);
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn the_shipped_qubit_file_gives_the_built_in_qubits_ensemble() {
    let common = ["--traj", "64", "--steps", "40", "--seed", "3", "--json"];
    let file = json(
        &[
            &[
                "ensemble",
                "--model-file",
                &system("qubit.toml"),
                "--param",
                "eta=0.6",
            ][..],
            &common[..],
        ]
        .concat(),
    );
    let builtin = json(
        &[
            &["ensemble", "--model", "qubit", "--eta", "0.6"][..],
            &common[..],
        ]
        .concat(),
    );
    for name in ["sx", "sy", "sz", "fidelity"] {
        let a = file["observables"][name]["mean"].as_array().unwrap();
        let b = builtin["observables"][name]["mean"].as_array().unwrap();
        assert_eq!(a.len(), 41);
        for (x, y) in a.iter().zip(b) {
            let (x, y) = (x.as_f64().unwrap(), y.as_f64().unwrap());
            assert!((x - y).abs() < 1e-12, "{name}: {x} vs {y}");
        }
    }
}

#[test]
fn flags_that_do_not_belong_and_damaged_files_are_refused() {
    let qubit = system("qubit.toml");
    fails_with(
        &["ensemble", "--model-file", &qubit, "--eta", "0.5"],
        "--eta is a parameter of the built-in models",
    );
    fails_with(
        &["ensemble", "--model", "qubit", "--param", "eta=0.5"],
        "give --model-file",
    );
    fails_with(
        &["ensemble", "--model-file", &qubit, "--param", "zeta=1"],
        "no parameter \"zeta\"",
    );
    fails_with(
        &["ensemble", "--model-file", &qubit, "--model", "qubit"],
        "cannot be used with",
    );
    fails_with(
        &["ensemble", "--model-file", "/nonexistent.toml"],
        "cannot read",
    );
    let dir = std::env::temp_dir().join(format!("qloop-bad-model-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let bad = dir.join("bad.toml");
    let text = std::fs::read_to_string(&qubit)
        .unwrap()
        .replace("eps / 2 * sz", "eps / 2 * sz + sx * sy");
    std::fs::write(&bad, text).unwrap();
    fails_with(
        &["sim", "--model-file", bad.to_str().unwrap()],
        "not Hermitian",
    );
    std::fs::write(&bad, b"\xff\xfe garbage").unwrap();
    fails_with(
        &["ensemble", "--model-file", bad.to_str().unwrap()],
        "invalid model",
    );
    std::fs::remove_dir_all(&dir).ok();
}

/// `qloop ensemble --lindblad` on a model that is not built in: the means follow the Lindblad
/// equation within the bound at a small step, and the check says so when they do not (Euler at
/// a step too large for the Rabi drive).
#[test]
fn the_ensemble_of_a_model_file_follows_its_lindblad_equation() {
    let model = system("qubit-dispersive.toml");
    let run = |extra: &[&str]| {
        let args = [
            &["ensemble", "--model-file", &model, "--lindblad", "--json"][..],
            &["--traj", "2000", "--lambda", "0.7"][..],
            extra,
        ]
        .concat();
        json(&args)["lindblad_check"]["worst"].as_f64().unwrap()
    };
    let good = run(&[]);
    assert!(good <= 1.0, "rouchon at dt 0.01: {good}");
    let coarse = run(&["--scheme", "euler", "--dt", "0.05", "--steps", "60"]);
    assert!(coarse > 1.0, "euler at dt 0.05 passed the check: {coarse}");
    // Both drives of the heterodyne file held at --lambda.
    let two = json(&[
        "ensemble",
        "--model-file",
        &system("qubit-heterodyne.toml"),
        "--lindblad",
        "--json",
        "--traj",
        "2000",
        "--lambda",
        "1.5",
    ]);
    let worst = two["lindblad_check"]["worst"].as_f64().unwrap();
    assert!(worst <= 1.0, "heterodyne, two drives: {worst}");
    let last = two["observables"]["sx"]["mean"]
        .as_array()
        .unwrap()
        .last()
        .unwrap()
        .as_f64()
        .unwrap();
    assert!(
        last.abs() > 0.05,
        "the y drive moved no x component: {last}"
    );
    fails_with(
        &[
            "ensemble",
            "--model-file",
            &system("ising.toml"),
            "--param",
            "n=7",
            "--lindblad",
        ],
        "dimension <= 64",
    );
}

/// `qloop eval --model-file` on the shipped qubit file gives the built-in Fig. 2 scenario's
/// numbers for greedy (the same system, episodes and noise); on the two-channel, two-control file it leaves
/// PaQS (one control, one channel) out of its defaults, and refuses it when named.
#[test]
fn eval_of_a_model_file_is_the_scenario_it_writes_down() {
    let common = ["--policy", "greedy", "--trajectories", "60", "--json"];
    let file = json(
        &[
            &["eval", "--model-file", &system("qubit.toml")][..],
            &common[..],
        ]
        .concat(),
    );
    let out = std::env::temp_dir().join(format!("qloop-eval-file-{}", std::process::id()));
    let builtin = json(
        &[
            &[
                "eval",
                "--scenario",
                "fig2",
                "--timing-episodes",
                "0",
                "--out",
            ][..],
            &[out.to_str().unwrap()][..],
            &common[..],
        ]
        .concat(),
    );
    let b = &builtin["scenarios"][0]["policies"][0];
    let f = &file["policies"][0];
    for what in ["final_fidelity", "average_fidelity"] {
        let (x, y) = (
            f[what]["mean"].as_f64().unwrap(),
            b[what]["mean"].as_f64().unwrap(),
        );
        assert!((x - y).abs() < 1e-9, "{what}: file {x}, built-in {y}");
    }
    let het = json(&[
        "eval",
        "--model-file",
        &system("qubit-heterodyne.toml"),
        "--trajectories",
        "40",
        "--json",
    ]);
    let names: Vec<&str> = het["policies"]
        .as_array()
        .unwrap()
        .iter()
        .map(|p| p["policy"].as_str().unwrap())
        .collect();
    assert_eq!(names, ["greedy", "greedy=lookahead", "random", "zero"]);
    fails_with(
        &[
            "eval",
            "--model-file",
            &system("qubit-heterodyne.toml"),
            "--policy",
            "paqs",
        ],
        "this policy answers one",
    );
    std::fs::remove_dir_all(&out).ok();
}
