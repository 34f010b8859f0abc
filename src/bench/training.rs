//! The training throughput of the shipped transformer's size (2 + 2 layers, d_model 64,
//! context 128; RAdam, batch 32 of 100-step trajectories of the paper's qubit, CPU), on two
//! paths in one run: the default one (`train_step_ms`: one thread, the batch whole) and the
//! data-parallel one (`train_step_ms_2_shards`: `--shards 2`, the batch in two shards on two
//! threads whose gradients are summed), with their ratio. Each path runs as `qloop train`
//! runs it, in a child `qloop train` process (the process set-up differs between the two:
//! `commands::train::before_threads`), on one dataset written to a temporary folder; the
//! figure is the child's mean time per optimiser step (validation and loading excluded).

use anyhow::{Context, Result, bail};
use physics::figures::{Figure, figure};
use std::path::{Path, PathBuf};
use std::process::Command;

/// The `qloop` binary: this process, or (under `cargo bench`, whose binary sits in
/// `target/<profile>/deps`) the one cargo built beside it.
fn qloop_exe() -> Result<PathBuf> {
    let me = std::env::current_exe().context("locating this executable")?;
    if me.file_stem().is_some_and(|s| s == "qloop") {
        return Ok(me);
    }
    let sibling = me
        .parent()
        .and_then(Path::parent)
        .map(|dir| dir.join(format!("qloop{}", std::env::consts::EXE_SUFFIX)));
    match sibling {
        Some(p) if p.is_file() => Ok(p),
        _ => bail!("cannot find the qloop binary beside {}", me.display()),
    }
}

/// The mean milliseconds per step of `qloop train` on `data` for `steps` steps with `extra`
/// flags.
fn step_ms(exe: &Path, data: &Path, out: &Path, steps: u64, extra: &[&str]) -> Result<f64> {
    let output = Command::new(exe)
        .arg("train")
        .arg("--data")
        .arg(data)
        .arg("-o")
        .arg(out)
        .args(["--max-steps", &steps.to_string(), "--json"])
        .args(extra)
        .output()
        .context("running qloop train")?;
    if !output.status.success() {
        bail!(
            "qloop train {} failed: {}",
            extra.join(" "),
            String::from_utf8_lossy(&output.stderr)
        );
    }
    let summary: serde_json::Value =
        serde_json::from_slice(&output.stdout).context("reading qloop train --json")?;
    summary["step_ms"]
        .as_f64()
        .context("qloop train --json gave no step_ms")
}

/// `train_step_ms`, `train_step_ms_2_shards` and their ratio, `steps` steps per path.
pub(super) fn training_figures(steps: u64) -> Result<Vec<Figure>> {
    let exe = qloop_exe()?;
    let tmp = tempfile::tempdir().context("creating a temporary folder")?;
    let data = tmp.path().join("data");
    learning::dataset::generate(
        &learning::DatasetConfig {
            trajectories: 256,
            seed: 5,
            ..learning::DatasetConfig::default()
        },
        false,
    )?
    .save(&data)?;
    let steps = steps.max(1);
    let one = step_ms(&exe, &data, &tmp.path().join("one"), steps, &[])?;
    let two = step_ms(
        &exe,
        &data,
        &tmp.path().join("two"),
        steps,
        &["--shards", "2"],
    )?;
    let size = "the shipped transformer size (2 + 2 layers, d_model 64, context 128; RAdam, batch 32 of 100-step trajectories, CPU)";
    Ok(vec![
        figure(
            "train_step_ms",
            one,
            "ms",
            &format!(
                "one optimiser step of {size}, one thread, the batch whole (qloop train's default), mean of {steps} steps; {:.2} steps/s",
                1e3 / one
            ),
        ),
        figure(
            "train_step_ms_2_shards",
            two,
            "ms",
            &format!(
                "the same with the batch in two shards on two threads, their gradients summed (qloop train --shards 2), mean of {steps} steps; {:.2} steps/s",
                1e3 / two
            ),
        ),
        figure(
            "train_speedup_2_shards",
            one / two,
            "x",
            "optimiser steps/s of --shards 2 over the default path, measured in the same run",
        ),
    ])
}
