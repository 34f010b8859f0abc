//! `qloop ensemble`: an in-process ensemble of one model under open-loop (constant) control,
//! with per-step means and standard errors of the qubit observables, fidelity and energy.

use crate::args::{TrajectoryArgs, default_scheme, state_flag, steps_and_dt};
use crate::config::merge_with_file;
use crate::progress::progress_bar;
use crate::states::{initial_state, target};
use crate::{flags, footprint, limits};
use anyhow::{Context, Result};
use clap::Args;
use physics::ensemble::{
    BatchedQubit, BatchedSparse, OpenLoop, Probe, open_loop_trajectory, run_parallel,
};
use physics::{ModelSpec, Scheme, State, Stepper, WienerNoise};
use serde::{Deserialize, Serialize};
use serde_json::{Value, json};
use std::path::PathBuf;

/// Options of `qloop ensemble`.
#[derive(Args, Clone, Debug, Default, Serialize, Deserialize)]
pub struct EnsembleArgs {
    /// TOML file with any of these options (keys as the flags, with '_' for '-'); flags win.
    #[arg(long)]
    #[serde(skip)]
    pub config: Option<PathBuf>,
    /// Model, steps, time step, seed, integrator and states.
    #[command(flatten)]
    #[serde(flatten)]
    pub trajectory: TrajectoryArgs,
    /// Constant control lambda held over the whole run (by every control, of a model file with
    /// several) [default: 0].
    #[arg(long, allow_hyphen_values = true, value_parser = flags::finite)]
    pub lambda: Option<f64>,
    /// Number of trajectories, >= 1 (with --steps, as many as fit in the available memory:
    /// about 2.5 bytes per trajectory step are held until the end) [default: 1000].
    #[arg(long, allow_negative_numbers = true, value_parser = flags::whole::<usize>)]
    pub traj: Option<usize>,
    /// Worker threads, 0 for all cores, at most 4 x the cores [default: 0]. Results do not
    /// depend on it.
    #[arg(long, allow_negative_numbers = true, value_parser = flags::whole::<usize>)]
    pub threads: Option<usize>,
    /// Print one JSON object on stdout instead of a table.
    #[arg(long)]
    #[serde(default)]
    pub json: bool,
    /// Step every trajectory alone instead of sixteen side by side on the batched path (the
    /// qubit's, or the sparse one of the cavity and the chain under rouchon or sse; the numbers
    /// are the same, bit for bit; for timing comparisons).
    #[arg(long)]
    #[serde(default)]
    pub one_by_one: bool,
    /// Also integrate the Lindblad equation (the ensemble mean's deterministic law; RK4, four
    /// substeps per step, models of dimension <= 64) and report every column beside it, with
    /// the largest deviation as a fraction of 5 standard errors plus 2 dt (the schemes' weak
    /// O(dt) error at rates of order 1).
    #[arg(long)]
    #[serde(default)]
    pub lindblad: bool,
}

/// Largest dimension `--lindblad` integrates (dense matrices, cubic cost per step).
const MAX_LINDBLAD_DIM: usize = 64;

/// How far the ensemble means lie from the Lindblad solution.
#[derive(Clone, Debug, PartialEq)]
pub struct LindbladCheck {
    /// The Lindblad solution's value of every column, same layout as the means.
    pub exact: Vec<Vec<f64>>,
    /// The largest `|mean - exact| / (5 sem + 2 dt)`.
    pub worst: f64,
    /// Where it is: the column's name and the time.
    pub at: (String, f64),
}

impl std::ops::Deref for EnsembleArgs {
    type Target = TrajectoryArgs;

    fn deref(&self) -> &TrajectoryArgs {
        &self.trajectory
    }
}

/// Per-step ensemble statistics.
#[derive(Clone, Debug)]
pub struct EnsembleReport {
    /// Times `t_k = k dt`, `k = 0..=steps`.
    pub t: Vec<f64>,
    /// Observable names, in column order.
    pub names: Vec<String>,
    /// Means, `mean[k][j]` for time `k` and observable `j`.
    pub mean: Vec<Vec<f64>>,
    /// Standard errors of the means, same layout.
    pub sem: Vec<Vec<f64>>,
    /// Number of trajectories.
    pub traj: usize,
    /// The resolved model.
    pub spec: ModelSpec,
    /// The scheme used.
    pub scheme: Scheme,
    /// The Lindblad comparison, under `--lindblad`.
    pub lindblad: Option<LindbladCheck>,
}

impl EnsembleReport {
    /// The JSON report: `{"t":[..], "observables":{"sx":{"mean":[..],"sem":[..]}, ..}, ..}`.
    pub fn to_json(&self) -> Value {
        let mut obs = serde_json::Map::new();
        for (j, name) in self.names.iter().enumerate() {
            let mut o = json!({
                "mean": self.mean.iter().map(|r| r[j]).collect::<Vec<_>>(),
                "sem": self.sem.iter().map(|r| r[j]).collect::<Vec<_>>(),
            });
            if let Some(l) = &self.lindblad {
                o["lindblad"] = json!(l.exact.iter().map(|r| r[j]).collect::<Vec<_>>());
            }
            obs.insert((*name).to_string(), o);
        }
        let mut out = json!({
            "t": self.t,
            "observables": obs,
            "traj": self.traj,
            "scheme": self.scheme.name(),
            "spec": self.spec,
        });
        if let Some(l) = &self.lindblad {
            out["lindblad_check"] = json!({
                "worst": l.worst,
                "column": l.at.0,
                "t": l.at.1,
                "bound": "5 sem + 2 dt",
            });
        }
        out
    }
}

/// Refuses an ensemble of `traj` trajectories x `steps` steps of `columns` numbers on
/// `threads` threads whose records (the ensemble's accumulators and the report) do not fit
/// in the available memory.
fn check_memory(traj: usize, steps: usize, columns: usize, threads: usize) -> Result<()> {
    let rows = (steps as u128).saturating_add(1);
    let numbers = rows.saturating_mul(columns as u128);
    let accumulators = footprint::parallel_ensemble(traj as u128, numbers, threads as u128);
    // The report: means and standard errors (one row per time) and the times; its JSON form
    // holds each number again as a value.
    let per_number = 2 * (8 + std::mem::size_of::<Value>() as u128);
    let report = numbers
        .saturating_mul(per_number)
        .saturating_add(rows.saturating_mul(8));
    limits::check_memory(
        accumulators.saturating_add(report),
        &format!("qloop ensemble of {traj} trajectories x {steps} steps"),
        "--traj or --steps",
    )
}

/// Runs the ensemble described by `args` (already merged with its config file).
pub fn compute(args: &EnsembleArgs, show_progress: bool) -> Result<EnsembleReport> {
    let n = args.model.single_n()?;
    let (spec, file) = args.model.spec_and_file(n)?;
    let file = file.as_ref();
    let model = spec.build()?;
    let lambda = physics::Controls::splat(args.lambda.unwrap_or(0.0), model.controls());
    let (steps, dt) = steps_and_dt(&spec, file, args.steps, args.dt);
    let scheme = args.scheme.unwrap_or(default_scheme(&spec, file));
    let traj = args.traj.unwrap_or(1000);
    flags::at_least("traj", traj as u64, 1)?;
    flags::at_least("steps", steps as u64, 1)?;
    flags::positive("dt", dt)?;
    flags::float(
        "dt",
        dt,
        (dt * steps as f64).is_finite(),
        "the duration steps x dt must be finite",
    )?;
    let threads = crate::limits::threads("threads", args.threads.unwrap_or(0))?;
    check_memory(traj, steps, model.observables().len() + 2, threads)?;
    if args.lindblad && model.dim() > MAX_LINDBLAD_DIM {
        anyhow::bail!(
            "--lindblad integrates dense matrices: models of dimension <= {MAX_LINDBLAD_DIM}, this one has {}",
            model.dim()
        );
    }
    let seed = args.seed.unwrap_or(0);
    let stepper = Stepper::new(model.as_ref(), scheme, dt)?;
    let init = initial_state(
        &spec,
        file,
        model.as_ref(),
        args.init.as_deref(),
        lambda.first(),
        scheme,
    )
    .with_context(|| state_flag("init", args.init.as_deref()))?;
    let target = target(&spec, file, model.as_ref(), args.target.as_deref())
        .with_context(|| state_flag("target", args.target.as_deref()))?;
    let probe = Probe::new(model.as_ref(), Some(target), &lambda)?;
    let k = probe.names().len();
    let bar = progress_bar(traj as u64, "trajectories", show_progress);
    let run = OpenLoop {
        init: &init,
        lambda,
        steps,
        seed,
        dt,
    };
    let progress = |done: usize| bar.inc(done as u64);
    // Sixteen trajectories side by side, each bit-identical to the one-trajectory path below:
    // the qubit's fixed-size kernel, or the sparse kernel of the other models.
    let batched = if args.one_by_one {
        None
    } else if let Some(b) =
        BatchedQubit::of(&stepper, &probe).filter(|_| matches!(init, State::Density(_)))
    {
        Some(b.ensemble(run, traj, threads, &progress)?)
    } else if let Some(b) =
        BatchedSparse::of(&stepper, &probe).filter(|b| b.batch.lanes_of(&init).is_ok())
    {
        Some(b.ensemble(run, traj, threads, &progress)?)
    } else {
        None
    };
    let acc = match batched {
        Some(acc) => acc,
        None => run_parallel(
            traj,
            (steps + 1) * k,
            threads,
            || stepper.clone(),
            |stepper, idx, row| {
                let mut noise = WienerNoise::new(seed, idx as u64, dt);
                open_loop_trajectory(stepper, &init, &lambda, steps, &mut noise, &probe, row)
            },
            &progress,
        )?,
    };
    bar.finish_and_clear();
    let (mean, sem) = (acc.mean(), acc.sem());
    let mean: Vec<Vec<f64>> = mean.chunks(k).map(<[f64]>::to_vec).collect();
    let sem: Vec<Vec<f64>> = sem.chunks(k).map(<[f64]>::to_vec).collect();
    let lindblad = args.lindblad.then(|| {
        let exact = lindblad_columns(model.as_ref(), &init, &lambda, steps, dt, &probe);
        compare(&exact, &mean, &sem, probe.names(), dt)
    });
    Ok(EnsembleReport {
        t: (0..=steps).map(|s| s as f64 * dt).collect(),
        names: probe.names().to_vec(),
        mean,
        sem,
        traj,
        spec,
        scheme,
        lindblad,
    })
}

/// The probe's columns on the Lindblad solution from `init` under `lambda`, at every step.
fn lindblad_columns(
    model: &dyn physics::Model,
    init: &State,
    lambda: &[f64],
    steps: usize,
    dt: f64,
    probe: &Probe,
) -> Vec<Vec<f64>> {
    let l = physics::Lindblad::new(model);
    let mut rho = init.to_density();
    let mut rows = Vec::with_capacity(steps + 1);
    for step in 0..=steps {
        if step > 0 {
            rho = l.evolve_controls(&rho, lambda, dt, 4);
        }
        let mut row = vec![0.0; probe.names().len()];
        probe.measure(&State::Density(rho.clone()), &mut row);
        rows.push(row);
    }
    rows
}

/// The largest deviation of the means from `exact`, as a fraction of `5 sem + 2 dt`.
fn compare(
    exact: &[Vec<f64>],
    mean: &[Vec<f64>],
    sem: &[Vec<f64>],
    names: &[String],
    dt: f64,
) -> LindbladCheck {
    let mut worst = (0.0, (names[0].clone(), 0.0));
    for (k, (e, (m, s))) in exact.iter().zip(mean.iter().zip(sem)).enumerate() {
        for j in 0..e.len() {
            let r = (m[j] - e[j]).abs() / (5.0 * s[j] + 2.0 * dt);
            if r > worst.0 {
                worst = (r, (names[j].clone(), k as f64 * dt));
            }
        }
    }
    LindbladCheck {
        exact: exact.to_vec(),
        worst: worst.0,
        at: worst.1,
    }
}

/// Entry point of `qloop ensemble`.
pub fn run(args: EnsembleArgs) -> Result<()> {
    let args = merge_with_file(&args, args.config.as_deref())?;
    let report = compute(&args, !args.json)?;
    if args.json {
        println!("{}", serde_json::to_string(&report.to_json())?);
        return Ok(());
    }
    println!(
        "{} ensemble: {} trajectories, {} steps of dt = {}, scheme {}",
        report.spec.name(),
        report.traj,
        report.t.len() - 1,
        report.t.get(1).copied().unwrap_or(0.0),
        report.scheme.name()
    );
    print!("{:>9}", "t");
    for name in &report.names {
        print!("  {name:>20}");
    }
    println!();
    let rows = report.t.len();
    let shown: Vec<usize> = (0..=10)
        .map(|i| i * (rows - 1) / 10)
        .collect::<std::collections::BTreeSet<_>>()
        .into_iter()
        .collect();
    for k in shown {
        print!("{:>9.4}", report.t[k]);
        for j in 0..report.names.len() {
            print!("  {:>11.5} ± {:<7.5}", report.mean[k][j], report.sem[k][j]);
        }
        println!();
        if let Some(l) = &report.lindblad {
            print!("{:>9}", "lindblad");
            for v in &l.exact[k] {
                print!("  {v:>11.5}{:9}", "");
            }
            println!();
        }
    }
    if let Some(l) = &report.lindblad {
        println!(
            "Lindblad check: the largest deviation is {:.2} of 5 s.e. + 2 dt ({} at t = {:.4}): {}",
            l.worst,
            l.at.0,
            l.at.1,
            if l.worst <= 1.0 {
                "the ensemble mean follows the Lindblad equation"
            } else {
                "OUTSIDE the bound (more trajectories, a smaller dt, or a model the scheme integrates poorly)"
            }
        );
    }
    Ok(())
}
