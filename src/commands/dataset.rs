//! `qloop dataset`: teacher trajectories on the qubit for training (safetensors shards + JSON).

use crate::args::parse_bloch;
use anyhow::{Context, Result, bail};
use clap::Args;
use controller_node::policies::PolicyConfig;
use learning::{Bins, DatasetConfig, dataset};
use serde_json::json;
use std::path::PathBuf;
use std::time::Instant;

/// Options of `qloop dataset`.
#[derive(Args, Clone, Debug)]
pub struct DatasetArgs {
    /// Output folder (metadata.json + shard-*.safetensors).
    #[arg(long, short)]
    pub out: PathBuf,
    /// Teacher policy: greedy or paqs [default: greedy].
    #[arg(long, default_value = "greedy")]
    pub teacher: String,
    /// Number of trajectories.
    #[arg(long, default_value_t = 1000)]
    pub trajectories: usize,
    /// Steps per trajectory.
    #[arg(long, default_value_t = 100)]
    pub steps: usize,
    /// Time step.
    #[arg(long, default_value_t = 0.03)]
    pub dt: f64,
    /// Detection efficiency.
    #[arg(long, default_value_t = 0.7, allow_negative_numbers = true)]
    pub eta: f64,
    /// Qubit detuning.
    #[arg(long, default_value_t = 0.0, allow_negative_numbers = true)]
    pub eps: f64,
    /// Decay rate.
    #[arg(long, default_value_t = 1.0, allow_negative_numbers = true)]
    pub kappa: f64,
    /// Control bound L (controls in [-L, L]).
    #[arg(long = "lambda-max", default_value_t = 4.0)]
    pub lambda_max: f64,
    /// Number of control bins over [-L, L].
    #[arg(long, default_value_t = 51)]
    pub bins: usize,
    /// Fraction of mixed initial states (the rest are pure, uniform on the Bloch sphere).
    #[arg(long = "mixed-fraction", default_value_t = 0.5)]
    pub mixed_fraction: f64,
    /// Target state as a unit Bloch vector `x,y,z` [default: 0,1,0, i.e. (|0> + i|1>)/sqrt2].
    #[arg(long, default_value = "0,1,0", allow_hyphen_values = true)]
    pub target: String,
    /// Seed.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Print one JSON summary on stdout.
    #[arg(long)]
    pub json: bool,
}

/// Entry point of `qloop dataset`.
pub fn run(args: DatasetArgs) -> Result<()> {
    let teacher: PolicyConfig = args.teacher.parse()?;
    if !matches!(teacher, PolicyConfig::Greedy(_) | PolicyConfig::Paqs(_)) {
        bail!("the teacher must be greedy or paqs, got {}", args.teacher);
    }
    let cfg = DatasetConfig {
        teacher,
        eta: args.eta,
        eps: args.eps,
        kappa: args.kappa,
        dt: args.dt,
        steps: args.steps,
        lambda_max: args.lambda_max,
        trajectories: args.trajectories,
        mixed_fraction: args.mixed_fraction,
        seed: args.seed,
        target: parse_bloch(&args.target)?,
        bins: Bins {
            count: args.bins,
            min: -args.lambda_max,
            max: args.lambda_max,
        },
        ..DatasetConfig::default()
    };
    let start = Instant::now();
    let data = dataset::generate(&cfg, !args.json)?;
    let generated = start.elapsed().as_secs_f64();
    data.save(&args.out)
        .with_context(|| format!("writing {}", args.out.display()))?;
    let fidelity = data.mean_final_fidelity();
    if args.json {
        println!(
            "{}",
            serde_json::to_string(
                &json!({"out": args.out.display().to_string(), "trajectories": data.len(), "steps": data.steps,
                "teacher_mean_final_fidelity": fidelity, "seconds": generated})
            )?
        );
    } else {
        println!(
            "{} trajectories x {} steps ({} teacher, mean final fidelity {fidelity:.4}) in {generated:.1} s -> {}",
            data.len(),
            data.steps,
            args.teacher,
            args.out.display()
        );
    }
    Ok(())
}
