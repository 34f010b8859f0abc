//! `qloop`: measurement-based feedback control of quantum systems.

use clap::{Parser, Subcommand};
use qloop::commands::{bench, ensemble, ground};
use std::process::ExitCode;

/// Measurement-based feedback control of continuously monitored quantum systems.
#[derive(Parser)]
#[command(name = "qloop", version, about, long_about = None)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// In-process ensemble of one model under constant control: per-step means and s.e.
    Ensemble(ensemble::EnsembleArgs),
    /// Exact ground energies and gaps of a model's H(lambda).
    Ground(ground::GroundArgs),
    /// Performance figures (ns per trajectory step, ensemble throughput).
    Bench(bench::BenchArgs),
}

fn main() -> ExitCode {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()),
        )
        .with_writer(std::io::stderr)
        .init();
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Ensemble(a) => ensemble::run(a),
        Command::Ground(a) => ground::run(a),
        Command::Bench(a) => bench::run(a),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}
