//! The `qloop ensemble`, `ground`, `bench` and `schema` commands as a user runs them: the
//! binary, its JSON reports, configs and error messages.

use std::process::Command;

fn qloop(args: &[&str]) -> (i32, String, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_qloop"))
        .args(args)
        .output()
        .expect("qloop runs");
    (
        out.status.code().unwrap_or(-1),
        String::from_utf8_lossy(&out.stdout).into(),
        String::from_utf8_lossy(&out.stderr).into(),
    )
}

fn json(args: &[&str]) -> serde_json::Value {
    let (code, stdout, stderr) = qloop(args);
    assert_eq!(code, 0, "qloop {args:?} failed: {stderr}");
    serde_json::from_str(&stdout)
        .unwrap_or_else(|e| panic!("stdout of {args:?} is not one JSON object ({e}): {stdout}"))
}

fn series(v: &serde_json::Value, name: &str, field: &str) -> Vec<f64> {
    v["observables"][name][field]
        .as_array()
        .unwrap_or_else(|| panic!("no {name}.{field}"))
        .iter()
        .map(|x| x.as_f64().unwrap())
        .collect()
}

#[test]
fn ensemble_json_has_the_documented_shape() {
    let v = json(&["ensemble", "--traj", "50", "--steps", "20", "--json"]);
    let t: Vec<f64> = v["t"]
        .as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap())
        .collect();
    assert_eq!(t.len(), 21);
    assert_eq!(t[0], 0.0);
    assert!((t[20] - 0.6).abs() < 1e-12);
    for name in ["sx", "sy", "sz", "fidelity", "energy"] {
        assert_eq!(series(&v, name, "mean").len(), 21, "{name}");
        assert_eq!(series(&v, name, "sem").len(), 21, "{name}");
    }
    // t = 0 is the paper's initial state sqrt(7/12)|0> + sqrt(5/12)|1>: z = 1/6, no spread.
    assert!((series(&v, "sz", "mean")[0] - 1.0 / 6.0).abs() < 1e-12);
    assert_eq!(series(&v, "sz", "sem")[0], 0.0);
}

#[test]
fn ensemble_mean_follows_lindblad_for_every_model() {
    use physics::models::{QubitCavityParams, QubitParams};
    use physics::{Lindblad, ModelSpec};
    // sz at the last step vs an independent Lindblad integration: within 5 s.e. + 2 dt
    // (the Rouchon map's weak error).
    let cases: Vec<(
        Vec<&str>,
        ModelSpec,
        nalgebra::DMatrix<num_complex::Complex64>,
    )> = vec![
        (
            vec!["--model", "qubit", "--lambda", "1.2", "--eta", "0.7"],
            ModelSpec::Qubit(QubitParams {
                eta: 0.7,
                ..Default::default()
            }),
            physics::State::from_bloch(qloop::states::paper_initial_bloch())
                .unwrap()
                .to_density(),
        ),
        (
            vec![
                "--model",
                "qubit-cavity",
                "--lambda",
                "1.2",
                "--kappa",
                "1",
                "--d",
                "4",
            ],
            ModelSpec::QubitCavity(QubitCavityParams {
                kappa: 1.0,
                d: 4,
                ..Default::default()
            }),
            physics::State::from_bloch(qloop::states::paper_initial_bloch())
                .unwrap()
                .tensor(&physics::State::basis(4, 0).unwrap())
                .to_density(),
        ),
    ];
    for (flags, spec, rho0) in cases {
        let mut args = vec![
            "ensemble", "--traj", "2000", "--steps", "60", "--dt", "0.01", "--json",
        ];
        args.extend(flags.iter().copied());
        let v = json(&args);
        let model = spec.build().unwrap();
        let sz_op = &model.observables()[2].1;
        let exact = Lindblad::new(model.as_ref()).evolve(&rho0, 1.2, 0.6, 600);
        let want = sz_op.trace_with(&exact).re;
        let (mean, sem) = (
            *series(&v, "sz", "mean").last().unwrap(),
            *series(&v, "sz", "sem").last().unwrap(),
        );
        assert!(
            (mean - want).abs() < 5.0 * sem + 0.02,
            "{flags:?}: sz {mean} +- {sem} vs Lindblad {want}"
        );
    }
}

#[test]
fn ensemble_is_reproducible_and_thread_independent() {
    let a = qloop(&[
        "ensemble",
        "--traj",
        "100",
        "--steps",
        "30",
        "--seed",
        "5",
        "--threads",
        "1",
        "--json",
    ]);
    let b = qloop(&[
        "ensemble",
        "--traj",
        "100",
        "--steps",
        "30",
        "--seed",
        "5",
        "--threads",
        "2",
        "--json",
    ]);
    let c = qloop(&[
        "ensemble", "--traj", "100", "--steps", "30", "--seed", "6", "--json",
    ]);
    assert_eq!(a.0, 0);
    assert_eq!(a.1, b.1, "thread count changed the result");
    assert_ne!(a.1, c.1, "the seed had no effect");
}

#[test]
fn ising_ensemble_runs_with_sse_from_the_ground_state() {
    let v = json(&[
        "ensemble", "--model", "ising", "--n", "4", "--traj", "8", "--steps", "200", "--json",
    ]);
    assert_eq!(v["scheme"], "sse");
    // Starting in the ground state of H(lambda_0), the fidelity to the ground state of
    // H(lambda_T) is below 1 and the energy of H(lambda_T) is above its ground energy.
    let f0 = series(&v, "fidelity", "mean")[0];
    let e0 = series(&v, "energy", "mean")[0];
    assert!(f0 > 0.0 && f0 < 0.99, "initial fidelity {f0}");
    assert!(e0 > -6.5199 * 6.07, "initial energy {e0}");
}

#[test]
fn config_file_sets_options_and_flags_override_it() {
    let dir = std::env::temp_dir().join(format!("qloop-cli-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let f = dir.join("ens.toml");
    std::fs::write(&f, "steps = 7\ntraj = 10\neta = 0.9\n").unwrap();
    let v = json(&["ensemble", "--config", f.to_str().unwrap(), "--json"]);
    assert_eq!(v["t"].as_array().unwrap().len(), 8);
    assert_eq!(v["spec"]["eta"], 0.9);
    let v = json(&[
        "ensemble",
        "--config",
        f.to_str().unwrap(),
        "--steps",
        "3",
        "--json",
    ]);
    assert_eq!(v["t"].as_array().unwrap().len(), 4);
    std::fs::write(&f, "stepz = 7\n").unwrap();
    let (code, _, err) = qloop(&["ensemble", "--config", f.to_str().unwrap()]);
    assert_ne!(code, 0);
    assert!(err.contains("stepz"), "{err}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn bad_input_gives_a_clear_error() {
    for (args, needle) in [
        (vec!["ensemble", "--eta", "1.5"], "eta"),
        (vec!["ensemble", "--kappa", "-1"], "kappa"),
        (vec!["ensemble", "--dt", "-0.1"], "dt"),
        (vec!["ensemble", "--model", "qubit", "--n", "4"], "--n"),
        (vec!["ensemble", "--model", "qubit-cavity", "--d", "1"], "d"),
        (vec!["ensemble", "--model", "ising", "--n", "13"], "n"),
        (vec!["ensemble", "--init", "1,1,1"], "Bloch"),
        (vec!["ensemble", "--target", "0.5,0,0"], "unit"),
        (vec!["ensemble", "--scheme", "sse"], "eta = 1"),
        (
            vec!["ensemble", "--model", "ising", "--n", "4,6"],
            "one chain length",
        ),
    ] {
        let (code, stdout, err) = qloop(&args);
        assert_eq!(code, 1, "{args:?} should fail cleanly (stderr: {err})");
        assert!(stdout.is_empty(), "{args:?} printed on stdout: {stdout}");
        assert!(
            err.starts_with("error:") && err.contains(needle),
            "{args:?}: {err}"
        );
    }
}

#[test]
fn ground_reports_the_paper_energies() {
    let v = json(&["ground", "--model", "ising", "--n", "4,6,8", "--json"]);
    let rows = v["results"].as_array().unwrap();
    assert_eq!(rows.len(), 3);
    for (row, want) in rows.iter().zip([-6.5199, -9.7841, -13.0400]) {
        let got = row["ground_energy_over_g"].as_f64().unwrap();
        assert!((got - want).abs() < 1e-4, "{row}");
        assert!(row["gap"].as_f64().unwrap() > 0.0);
    }
    let v = json(&[
        "ground", "--model", "qubit", "--eps", "0.6", "--lambda", "0.8", "--json",
    ]);
    assert!((v["results"][0]["ground_energy"].as_f64().unwrap() + 0.5).abs() < 1e-12);
}

#[test]
fn bench_json_lists_every_figure() {
    let v = json(&["bench", "--scale", "0.002", "--json"]);
    let names: Vec<&str> = v["figures"]
        .as_array()
        .unwrap()
        .iter()
        .map(|f| f["name"].as_str().unwrap())
        .collect();
    for want in [
        "qubit_euler_ns_per_step",
        "qubit_rouchon_ns_per_step",
        "cavity_d6_rouchon_ns_per_step",
        "ising_n8_sse_ns_per_step",
        "cavity_d6_rouchon_batched_ns_per_step",
        "ising_n8_sse_batched_ns_per_step",
        "ising_n8_sse_2048_steps_infidelity",
        "ising_n8_sse_split_256_steps_infidelity",
        "dt_label_episodes_per_s",
        "dt_label_episodes_one_by_one_per_s",
        "ensemble_qubit_steps_per_s_all_threads",
        "greedy_ns_per_step",
        "paqs_ns_per_step",
        "optimal_ns_per_step",
        "optimal_solve_s",
        "train_step_ms",
        "train_step_ms_2_shards",
        "train_speedup_2_shards",
        "loop_p50_us",
        "loop_p99_us",
        "zenoh_pingpong_p50_us",
        "zenoh_pingpong_p99_us",
        "loop_over_pingpong_p50",
        "loop_over_pingpong_p99",
        "mcap_write_msgs_per_s",
        "transformer_us_per_step",
        "transformer_over_paqs_step_ratio",
        "dataset_paper_scale_s",
        "dataset_paper_scale_one_by_one_s",
        "load_lost_steps",
        "load_p50_us",
        "load_p99_us",
        "load_transformer_batched_steps_per_s",
        "load_transformer_unbatched_steps_per_s",
    ] {
        assert!(names.contains(&want), "missing {want} in {names:?}");
    }
    for f in v["figures"].as_array().unwrap() {
        if f["name"] == "load_lost_steps" {
            // 100 lockstep runs at once lose no step.
            assert_eq!(f["value"].as_f64().unwrap(), 0.0, "{f}");
            continue;
        }
        assert!(
            f["value"].as_f64().unwrap() > 0.0 && f["unit"].is_string() && f["note"].is_string(),
            "{f}"
        );
    }
}

#[test]
fn help_explains_every_subcommand() {
    for sub in ["ensemble", "ground", "bench"] {
        let (code, out, _) = qloop(&[sub, "--help"]);
        assert_eq!(code, 0);
        assert!(out.contains("--json"), "{sub} --help lacks --json");
    }
    let (_, out, _) = qloop(&["ensemble", "--help"]);
    for flag in [
        "--model",
        "--eta",
        "--kappa",
        "--eps",
        "--omega",
        "--g",
        "--d",
        "--n",
        "--h",
        "--phi",
        "--lambda",
        "--dt",
        "--steps",
        "--traj",
        "--seed",
        "--scheme",
        "--init",
        "--target",
        "--threads",
        "--config",
    ] {
        assert!(out.contains(flag), "ensemble --help lacks {flag}");
    }
}

#[test]
fn schema_writes_the_file_descriptor_set() {
    let dir = std::env::temp_dir().join(format!("qloop-schema-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("qloop.pb");
    let (code, _, stderr) = qloop(&["schema", "-o", path.to_str().unwrap()]);
    assert_eq!(code, 0, "{stderr}");
    assert_eq!(std::fs::read(&path).unwrap(), messages::FILE_DESCRIPTOR_SET);
    let out = Command::new(env!("CARGO_BIN_EXE_qloop"))
        .args(["schema", "-o", "-"])
        .output()
        .unwrap();
    assert!(out.status.success());
    assert_eq!(out.stdout, messages::FILE_DESCRIPTOR_SET);
    let (code, _, stderr) = qloop(&["schema", "-o", "/nonexistent-dir/qloop.pb"]);
    assert_ne!(code, 0);
    assert!(stderr.contains("/nonexistent-dir/qloop.pb"), "{stderr}");
    std::fs::remove_dir_all(&dir).ok();
}
