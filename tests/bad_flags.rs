//! Hostile numeric flags: every subcommand that takes numbers refuses bad values with an error
//! naming the flag (exit 1, or clap's 2), quickly, before any allocation, session or file.

mod common;

use common::{Guard, qloop, wait_with_timeout};
use std::io::Read;
use std::process::Stdio;
use std::time::{Duration, Instant};

/// How long a refusal may take: no work happens before the checks.
const QUICK: Duration = Duration::from_secs(10);

/// Runs `qloop args`, which must exit 1 or 2 (not a panic's 101, not an abort's 134, not a
/// signal) within [`QUICK`], without a panic message, with every `needles` in its stderr.
fn refused(args: &[&str], needles: &[&str]) {
    let start = Instant::now();
    // The guard kills a child that outlives the limit (a check that did not happen).
    let mut child = Guard(
        qloop()
            .args(args)
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap(),
    );
    let status = wait_with_timeout(&mut child.0, QUICK);
    let elapsed = start.elapsed();
    let mut err = String::new();
    child
        .0
        .stderr
        .take()
        .unwrap()
        .read_to_string(&mut err)
        .unwrap();
    assert!(
        matches!(status.code(), Some(1 | 2)),
        "qloop {args:?} exited with {status:?}: {err}"
    );
    assert!(
        !err.contains("panicked") && !err.contains("RUST_BACKTRACE"),
        "qloop {args:?} panicked: {err}"
    );
    for needle in needles {
        assert!(
            err.contains(needle),
            "qloop {args:?}: no {needle:?} in {err}"
        );
    }
    assert!(elapsed < QUICK, "qloop {args:?} took {elapsed:?}");
}

#[test]
fn non_finite_model_parameters_are_refused_not_replaced_by_defaults() {
    refused(&["ensemble", "--dt", "nan"], &["'--dt", "finite"]);
    refused(&["ensemble", "--eta", "nan"], &["'--eta", "finite"]);
    refused(&["ensemble", "--kappa", "inf"], &["'--kappa", "finite"]);
    refused(&["sim", "--dt", "nan"], &["'--dt", "finite"]);
    refused(&["sim", "--eta", "NaN"], &["'--eta", "finite"]);
    refused(&["sim", "--kappa", "-inf"], &["'--kappa", "finite"]);
    refused(&["ground", "--lambda", "nan"], &["'--lambda", "finite"]);
    refused(
        &["ensemble", "--model", "qubit-cavity", "--omega", "inf"],
        &["'--omega"],
    );
    refused(&["ensemble", "--lambda", "inf"], &["'--lambda", "finite"]);
    refused(&["ensemble", "--init", "nan,0,1"], &["--init", "finite"]);
    refused(&["sim", "--target", "0,inf,0"], &["--target", "finite"]);
}

#[test]
fn physical_ranges_are_enforced_with_the_flag_named() {
    refused(&["ensemble", "--eta", "1.5"], &["1.5 for --eta", "(0, 1]"]);
    refused(&["sim", "--eta", "0"], &["--eta", "(0, 1]"]);
    refused(&["ensemble", "--kappa", "-1"], &["--kappa", "non-negative"]);
    refused(&["ensemble", "--dt", "0"], &["--dt", "> 0"]);
    refused(&["sim", "--dt", "-0.1"], &["--dt", "> 0"]);
    refused(
        &["sim", "--dt", "1e307", "--steps", "1000"],
        &["--dt", "duration"],
    );
    refused(&["sim", "--steps", "0"], &["--steps", "at least 1"]);
    refused(&["sim", "--lambda-max", "-1"], &["--lambda-max", ">= 0"]);
    refused(
        &["sim", "--lambda-max", "2", "--initial-control", "3"],
        &["--initial-control", "[-2, 2]"],
    );
    refused(&["sim", "--init", "2,0,0"], &["--init", "exceeds 1"]);
    refused(
        &["ensemble", "--model", "qubit-cavity", "--d", "1000"],
        &["--d", "2..=64"],
    );
    refused(
        &["ground", "--model", "ising", "--n", "4,13"],
        &["--n", "1..=12"],
    );
    refused(
        &["ground", "--model", "ising", "--lambda0", "nan"],
        &["'--lambda0"],
    );
}

#[test]
fn integer_flags_in_float_notation_are_refused_clearly() {
    refused(
        &["ensemble", "--traj", "1e12", "--steps", "1e9"],
        &["'--traj", "digits", "1000000000000"],
    );
    refused(
        &["sim", "--steps", "4e9"],
        &["'--steps", "digits", "4000000000"],
    );
    refused(&["sim", "--episodes", "1e11"], &["'--episodes", "digits"]);
    refused(&["sim", "--steps", "-5"], &["'--steps", "negative"]);
    refused(&["sim", "--seed", "2.5"], &["'--seed", "whole number"]);
    refused(
        &["sim", "--seed", "18446744073709551616"],
        &["'--seed", "too large"],
    );
}

#[test]
fn sizes_beyond_the_machine_are_refused_before_allocating() {
    refused(
        &[
            "ensemble",
            "--traj",
            "1000000000000",
            "--steps",
            "1000000000",
        ],
        &["memory", "MemAvailable", "--traj or --steps"],
    );
    refused(
        &["sim", "--steps", "4000000000"],
        &["memory", "--episodes or --steps"],
    );
    refused(
        &["sim", "--steps", "5000000000"],
        &["--steps", "4294967295", "uint32"],
    );
    refused(
        &["sim", "--episodes", "100000000000"],
        &["--episodes", "uint32"],
    );
    refused(
        &["sim", "--episodes", "4000000000", "--steps", "100000"],
        &["memory", "--episodes or --steps"],
    );
    refused(
        &[
            "sim",
            "--runs",
            "1000",
            "--episodes",
            "1000000",
            "--steps",
            "10000",
        ],
        &["memory", "1000 runs"],
    );
    refused(
        &["demo", "--steps", "4000000000", "--policy", "zero"],
        &["memory", "--episodes or --steps"],
    );
    let out = std::env::temp_dir().join(format!("qloop-bad-flags-data-{}", std::process::id()));
    let out = out.to_str().unwrap();
    refused(
        &[
            "dataset",
            "-o",
            out,
            "--trajectories",
            "1000000000000",
            "--steps",
            "1000000",
        ],
        &["memory", "--trajectories or --steps"],
    );
    assert!(
        !std::path::Path::new(out).exists(),
        "the dataset folder was made"
    );
    refused(
        &[
            "eval",
            "--trajectories",
            "100000000000000",
            "--timing-episodes",
            "0",
        ],
        &["memory", "--trajectories"],
    );
    refused(&["bench", "--scale", "1e12"], &["memory", "--scale"]);
    refused(
        &[
            "train",
            "--policy",
            "decision-transformer",
            "--model",
            "ising",
            "-o",
            "never",
            "--pretrain",
            "100000000000000",
        ],
        &["memory", "--pretrain"],
    );
}

#[test]
fn threads_and_runs_are_bounded() {
    refused(&["ensemble", "--threads", "10000"], &["--threads", "cores"]);
    refused(&["sim", "--runs", "100000"], &["--runs", "1024", "thread"]);
    refused(&["sim", "--runs", "0"], &["--runs", "at least 1"]);
    refused(&["control", "--runs", "100000"], &["--runs", "1024"]);
    refused(&["eval", "--threads", "100000"], &["--threads", "cores"]);
    refused(
        &[
            "train",
            "--data",
            "missing",
            "-o",
            "missing-out",
            "--threads",
            "100000",
        ],
        &["--threads", "cores"],
    );
    refused(
        &[
            "train",
            "--data",
            "missing",
            "-o",
            "missing-out",
            "--threads",
            "0",
        ],
        &["--threads", "at least 1"],
    );
}

#[test]
fn zero_and_non_finite_timeouts_and_periods_are_refused() {
    refused(
        &["sim", "--timeout-ms", "0"],
        &["--timeout-ms", "at least 1"],
    );
    refused(
        &["sim", "--clock", "realtime", "--period-us", "0"],
        &["--period-us", "at least 1"],
    );
    refused(
        &["sim", "--timeout-ms", "18446744073709551615"],
        &["--timeout-ms", "at most"],
    );
    refused(
        &["sim", "--start-timeout-s", "0"],
        &["--start-timeout-s", "> 0"],
    );
    refused(
        &["sim", "--start-timeout-s", "1e300"],
        &["--start-timeout-s", "at most 1000000000"],
    );
    refused(&["control", "--idle-s", "0"], &["--idle-s", "> 0"]);
    refused(&["control", "--idle-s", "inf"], &["'--idle-s", "finite"]);
    refused(
        &["control", "--episodes", "0"],
        &["--episodes", "at least 1"],
    );
    refused(
        &["record", "-o", "never.mcap", "--duration-s", "0"],
        &["--duration-s", "> 0"],
    );
    assert!(!std::path::Path::new("never.mcap").exists());
    refused(
        &["record", "-o", "never.mcap", "--idle-s", "nan"],
        &["'--idle-s", "finite"],
    );
    refused(&["router", "--duration-s", "-1"], &["--duration-s", "> 0"]);
    refused(
        &["play", "missing.mcap", "--rate", "-1"],
        &["--rate", "> 0"],
    );
    refused(
        &["play", "missing.mcap", "--wait-s", "inf"],
        &["'--wait-s", "finite"],
    );
    refused(
        &["swap", "--to", "paqs", "--timeout-s", "nan"],
        &["'--timeout-s", "finite"],
    );
    refused(
        &["swap", "--to", "paqs", "--timeout-s", "-1"],
        &["--timeout-s", "> 0"],
    );
    refused(
        &["swap", "--to", "paqs", "--timeout-s", "0"],
        &["--timeout-s", "> 0"],
    );
}

#[test]
fn other_subcommands_check_their_numbers() {
    refused(
        &["replay", "missing.mcap", "--tolerance", "-1"],
        &["--tolerance", ">= 0"],
    );
    refused(
        &["replay", "missing.mcap", "--tolerance", "inf"],
        &["'--tolerance", "finite"],
    );
    refused(&["demo", "--episodes", "0"], &["--episodes", "at least 1"]);
    refused(
        &["dataset", "-o", "never", "--eta", "0"],
        &["--eta", "(0, 1]"],
    );
    refused(
        &["dataset", "-o", "never", "--mixed-fraction", "2"],
        &["--mixed-fraction", "[0, 1]"],
    );
    refused(
        &["dataset", "-o", "never", "--bins", "1"],
        &["--bins", "at least 2"],
    );
    refused(
        &["dataset", "-o", "never", "--explore", "1.5"],
        &["--explore", "[0, 1]"],
    );
    refused(
        &[
            "dataset",
            "-o",
            "never",
            "--explore",
            "0.3",
            "--explore-every",
            "0",
        ],
        &["--explore-every", "at least 1"],
    );
    refused(
        &["dataset", "-o", "never", "--explore-draw", "bounds"],
        &["--explore-draw", "needs --explore"],
    );
    refused(
        &["dataset", "-o", "never", "--lambda-max", "0"],
        &["--lambda-max", "> 0"],
    );
    refused(
        &["dataset", "-o", "never", "--target", "1,1,0"],
        &["--target", "unit"],
    );
    refused(
        &["train", "--data", "missing", "-o", "never", "--lr", "0"],
        &["--lr", "> 0"],
    );
    refused(
        &["train", "--data", "missing", "-o", "never", "--batch", "0"],
        &["--batch", "at least 1"],
    );
    // The anchor alone is an objective: there the flags pass and the missing data are what
    // fails.
    let missing = ["train", "--data", "missing", "-o", "never"];
    let cases: [(&[&str], &[&str]); 8] = [
        (&["--shards", "0"], &["--shards", "at least 1"]),
        (
            &["--batch", "4", "--shards", "5"],
            &["--shards 5", "--batch 4"],
        ),
        (&["--regret-weight", "-1"], &["--regret-weight"]),
        (&["--rotation-weight", "-1"], &["--rotation-weight"]),
        (&["--anchor-weight", "-1"], &["--anchor-weight"]),
        (
            &["--cross-entropy-weight", "0", "--anchor-weight", "1"],
            &["reading dataset missing"],
        ),
        (
            &["--cross-entropy-weight", "0"],
            &["all 0", "nothing to train on"],
        ),
        (&["--max-seconds", "nan"], &["'--max-seconds", "finite"]),
    ];
    for (extra, needles) in cases {
        let args: Vec<&str> = missing.iter().chain(extra).copied().collect();
        refused(&args, needles);
    }
    for (flag, value, why) in [
        ("--bins", "4", "odd"),
        ("--elite", "0", "at least 1"),
        ("--mutation-scale", "-0.5", ">= 0"),
    ] {
        refused(
            &[
                "train",
                "--policy",
                "decision-transformer",
                "--model",
                "ising",
                "-o",
                "never",
                flag,
                value,
            ],
            &[flag, why],
        );
    }
    refused(
        &["eval", "--trajectories", "0"],
        &["--trajectories", "at least 1"],
    );
    refused(
        &["eval", "--thresholds", "0.5,2"],
        &["--thresholds", "[0, 1]"],
    );
    refused(
        &["eval", "--model", "ising", "--eval-episodes", "0"],
        &["--eval-episodes", "at least 1"],
    );
    refused(
        &["eval", "--model", "ising", "--n", "20"],
        &["--n", "1..=12"],
    );
    refused(&["optimal", "--grid", "2"], &["grid", "3..=129"]);
    refused(
        &["optimal", "--controls", "17,1"],
        &["controls", "2..=1025"],
    );
    refused(
        &["optimal", "--scenario", "cavity"],
        &["unknown scenario", "fig2"],
    );
    refused(&["optimal", "--objective", "best"], &["average or final"]);
    refused(
        &["optimal", "--trajectories", "1"],
        &["--trajectories", "at least 2"],
    );
    refused(
        &["eval", "--scenario", "fig2", "--paired-with", "gru"],
        &["--paired-with gru", "not among"],
    );
    refused(&["bench", "--scale", "0"], &["--scale", "> 0"]);
    refused(&["bench", "--scale", "nan"], &["'--scale", "finite"]);
    for p in ["never", "missing-out"] {
        assert!(!std::path::Path::new(p).exists(), "{p} was made");
    }
}

#[test]
fn config_file_values_are_checked_like_flags() {
    let dir = std::env::temp_dir().join(format!("qloop-bad-flags-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let write = |name: &str, text: &str| {
        let f = dir.join(name);
        std::fs::write(&f, text).unwrap();
        f.to_str().unwrap().to_string()
    };
    let f = write("nan.toml", "eta = nan\n");
    refused(&["sim", "--config", &f], &["eta", "nan.toml", "finite"]);
    let f = write("inf.toml", "dt = inf\n");
    refused(&["ensemble", "--config", &f], &["dt", "inf.toml", "finite"]);
    let f = write("range.toml", "eta = 1.5\n");
    refused(&["ensemble", "--config", &f], &["1.5 for --eta", "(0, 1]"]);
    let f = write("threads.toml", "threads = 10000\n");
    refused(&["ensemble", "--config", &f], &["--threads", "cores"]);
    let f = write("float-steps.toml", "steps = 1e9\n");
    refused(&["sim", "--config", &f], &["steps", "float-steps.toml"]);
    let f = write("negative.toml", "runs = -3\n");
    refused(&["sim", "--config", &f], &["runs", "-3"]);
    let f = write("timeout.toml", "timeout_ms = 0\n");
    refused(&["sim", "--config", &f], &["--timeout-ms", "at least 1"]);
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn help_texts_state_the_allowed_ranges() {
    let help = |sub: &str| {
        let out = qloop().args([sub, "--help"]).output().unwrap();
        assert!(out.status.success());
        // clap wraps long lines: compare with single spaces.
        let text = String::from_utf8(out.stdout).unwrap();
        text.split_whitespace().collect::<Vec<_>>().join(" ")
    };
    let sim = help("sim");
    for range in [
        "(0, 1]",
        "1..=4294967295",
        "1..=1024",
        ">= 1",
        "> 0",
        ">= 0",
    ] {
        assert!(
            sim.contains(range),
            "qloop sim --help lacks {range:?}:\n{sim}"
        );
    }
    let ensemble = help("ensemble");
    assert!(ensemble.contains("4 x the cores"), "{ensemble}");
    assert!(ensemble.contains("available memory"), "{ensemble}");
    assert!(help("control").contains("1..=1024"));
    assert!(help("dataset").contains("[0, 1]"));
}
