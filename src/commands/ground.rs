//! `qloop ground`: exact ground energies and gaps of a model's `H(lambda)`.

use crate::args::{ModelArgs, ModelKind};
use crate::config::merge_with_file;
use anyhow::Result;
use clap::Args;
use physics::{ModelSpec, spectrum};
use serde::{Deserialize, Serialize};
use serde_json::json;
use std::path::PathBuf;
use std::time::Instant;

/// Options of `qloop ground`.
#[derive(Args, Clone, Debug, Default, Serialize, Deserialize)]
pub struct GroundArgs {
    /// TOML file with any of these options (keys as the flags, with '_' for '-'); flags win.
    #[arg(long)]
    #[serde(skip)]
    pub config: Option<PathBuf>,
    /// Model and parameters (`--n 4,6,8` gives one row per chain length).
    #[command(flatten)]
    #[serde(flatten)]
    pub model: ModelArgs,
    /// Control of H(lambda) [default: lambda_T for ising, 0 otherwise].
    #[arg(long, allow_hyphen_values = true, value_parser = crate::flags::finite)]
    pub lambda: Option<f64>,
    /// Print one JSON object on stdout instead of a table.
    #[arg(long)]
    #[serde(default)]
    pub json: bool,
}

/// One diagonalised Hamiltonian.
#[derive(Clone, Debug, Serialize)]
pub struct GroundRow {
    /// Model name.
    pub model: String,
    /// Chain length (ising only).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub n: Option<usize>,
    /// Hilbert-space dimension.
    pub dim: usize,
    /// The control of `H(lambda)`.
    pub lambda: f64,
    /// Lowest eigenvalue.
    pub ground_energy: f64,
    /// Gap to the next eigenvalue.
    pub gap: f64,
    /// Ground energy in units of the chain coupling g (ising only).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub ground_energy_over_g: Option<f64>,
    /// Wall time of the diagonalisation in seconds.
    pub seconds: f64,
}

/// Diagonalises every requested model.
pub fn compute(args: &GroundArgs) -> Result<Vec<GroundRow>> {
    let ns = match (args.model.kind(), args.model.ising.n.is_empty()) {
        (ModelKind::Ising, false) => args.model.ising.n.clone(),
        _ => vec![args.model.single_n()?],
    };
    let mut rows = Vec::new();
    for n in ns {
        let spec = args.model.spec(n)?;
        let model = spec.build()?;
        let (lambda, g, n) = match &spec {
            ModelSpec::Ising(p) => (args.lambda.unwrap_or(p.lambda_t), Some(p.g), Some(p.n)),
            // A model file's target control (its [target] ground), else 0.
            _ => (
                args.lambda.unwrap_or(model.energy_control().unwrap_or(0.0)),
                None,
                None,
            ),
        };
        let start = Instant::now();
        let s = spectrum::ground_state(model.as_ref(), lambda)?;
        rows.push(GroundRow {
            model: spec.name().to_string(),
            n,
            dim: model.dim(),
            lambda,
            ground_energy: s.ground_energy,
            gap: s.gap,
            ground_energy_over_g: g.map(|g| s.ground_energy / g),
            seconds: start.elapsed().as_secs_f64(),
        });
    }
    Ok(rows)
}

/// Entry point of `qloop ground`.
pub fn run(args: GroundArgs) -> Result<()> {
    let args = merge_with_file(&args, args.config.as_deref())?;
    let rows = compute(&args)?;
    if args.json {
        println!("{}", serde_json::to_string(&json!({ "results": rows }))?);
        return Ok(());
    }
    println!(
        "{:<13} {:>3} {:>6} {:>10} {:>14} {:>10} {:>12} {:>9}",
        "model", "N", "dim", "lambda", "E0", "E0/g", "gap", "time [s]"
    );
    for r in rows {
        let n = r.n.map_or("-".to_string(), |n| n.to_string());
        let per_g = r
            .ground_energy_over_g
            .map_or("-".to_string(), |e| format!("{e:.5}"));
        println!(
            "{:<13} {:>3} {:>6} {:>10.4} {:>14.6} {:>10} {:>12.6} {:>9.3}",
            r.model, n, r.dim, r.lambda, r.ground_energy, per_g, r.gap, r.seconds
        );
    }
    Ok(())
}
