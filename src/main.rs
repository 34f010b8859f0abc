//! `qloop`: measurement-based feedback control of quantum systems.

use clap::{Parser, Subcommand};
use qloop::commands::{
    bench, certs, control, dataset, demo, ensemble, eval, ground, inspect, model, optimal, play,
    record, replay, resim, router, schema, sim, swap, train,
};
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
    /// The main job: simulator, controllers and recorder as Zenoh peers on loopback; a table, a recording and a plot under runs/.
    Demo(Box<demo::DemoArgs>),
    /// Simulator node: serves episodes over Zenoh (listens on tcp/127.0.0.1:7447 by default).
    Sim(Box<sim::SimArgs>),
    /// Controller node: runs a policy over Zenoh (connects to tcp/127.0.0.1:7447 by default).
    Control(control::ControlArgs),
    /// Make another controller drive a run, at the next step boundary.
    Swap(swap::SwapArgs),
    /// Zenoh -> MCAP recorder.
    Record(record::RecordArgs),
    /// Summary of a recording: channels, counts, episodes, outcomes; or, with --recover, a repaired copy of a damaged one.
    Inspect(inspect::InspectArgs),
    /// Republish a recording's messages on their recorded keys, with the recorded timing (listens on tcp/127.0.0.1:7447 by default, in the simulator's place).
    Play(play::PlayArgs),
    /// Re-feed a recording's measurements to a policy and compare its controls (exit 1 at the first divergence).
    Replay(replay::ReplayArgs),
    /// Re-simulate a recording from its spec, seed and controls and compare every measurement bit for bit.
    Resim(resim::ResimArgs),
    /// Write the protocol's FileDescriptorSet (for building message classes in other languages without protoc).
    Schema(schema::SchemaArgs),
    /// In-process ensemble of one model under constant control: per-step means and s.e.
    Ensemble(ensemble::EnsembleArgs),
    /// Exact ground energies and gaps of a model's H(lambda).
    Ground(ground::GroundArgs),
    /// Check a model (a model file or a built-in one) and summarise it; --spec-out writes the spec a lab bridge can serve.
    Model(Box<model::ModelArgs>),
    /// Teacher trajectories (greedy or PaQS) for training, as safetensors shards.
    Dataset(dataset::DatasetArgs),
    /// Train a policy: the transformer on a teacher dataset, or the Ising chain's decision transformer (--policy decision-transformer --model ising).
    Train(Box<train::TrainArgs>),
    /// A Zenoh router for nodes on several machines (they connect with --mode client).
    Router(router::RouterArgs),
    /// Make a CA and a certificate per role (sim, controller, operator, observer, router) for mutual TLS between the nodes (--secure DIR).
    Certs(certs::CertsArgs),
    /// Evaluate the transformer against its teacher and baselines in the paper's scenarios; --model ising: the chain's Table II.
    Eval(eval::EvalArgs),
    /// How fine the optimal policy's dynamic program must be: its predicted and Monte Carlo values, and its gain over greedy, as the grid and the control set are refined.
    Optimal(optimal::OptimalArgs),
    /// Performance figures (ns per trajectory step, ensemble throughput).
    Bench(bench::BenchArgs),
}

impl Command {
    /// The nodes that keep links to other processes open (and may use TLS).
    fn is_node(&self) -> bool {
        matches!(
            self,
            Command::Sim(_)
                | Command::Control(_)
                | Command::Swap(_)
                | Command::Record(_)
                | Command::Play(_)
                | Command::Router(_)
        )
    }
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    // Die quietly on a closed pipe (`qloop inspect F | head`) like other command-line tools.
    // The nodes keep ignoring SIGPIPE: a TLS link writes with writev, which raises it when the
    // peer has gone, and a node must outlive the peers that leave.
    #[cfg(unix)]
    if !cli.command.is_node() {
        // SAFETY: restoring the default disposition of SIGPIPE before any thread starts.
        unsafe {
            libc::signal(libc::SIGPIPE, libc::SIG_DFL);
        }
    }
    if let Command::Train(a) = &cli.command {
        train::before_threads(a);
    }
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| "info,zenoh=warn,zenoh_transport=warn".into()),
        )
        .with_writer(std::io::stderr)
        .init();
    let result = match cli.command {
        Command::Demo(a) => demo::run(*a),
        Command::Sim(a) => sim::run(*a),
        Command::Control(a) => control::run(a),
        Command::Swap(a) => swap::run(a),
        Command::Record(a) => record::run(a),
        Command::Inspect(a) => inspect::run(a),
        Command::Play(a) => play::run(a),
        Command::Replay(a) => replay::run(a),
        Command::Resim(a) => resim::run(a),
        Command::Schema(a) => schema::run(a),
        Command::Ensemble(a) => ensemble::run(a),
        Command::Ground(a) => ground::run(a),
        Command::Model(a) => model::run(*a),
        Command::Bench(a) => bench::run(a),
        Command::Dataset(a) => dataset::run(a),
        Command::Train(a) => train::run(*a),
        Command::Eval(a) => eval::run(a),
        Command::Optimal(a) => optimal::run(a),
        Command::Router(a) => router::run(a),
        Command::Certs(a) => certs::run(a),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::CommandFactory;
    use clap::error::ErrorKind;
    use std::any::TypeId;

    /// Every float flag of every subcommand refuses NaN, and every integer flag `1e12`, with
    /// the shared parsers' messages (a flag added without them fails here).
    #[test]
    fn every_numeric_flag_goes_through_the_checked_parsers() {
        let (mut floats, mut integers) = (0, 0);
        for sub in Cli::command().get_subcommands() {
            for arg in sub.get_arguments() {
                let Some(long) = arg.get_long() else {
                    continue;
                };
                let ty = arg.get_value_parser().type_id();
                let (bad, needle) = if ty == TypeId::of::<f64>() {
                    floats += 1;
                    ("nan", "finite")
                } else if ty == TypeId::of::<u64>() || ty == TypeId::of::<usize>() {
                    integers += 1;
                    ("1e12", "digits")
                } else {
                    continue;
                };
                let flag = format!("--{long}");
                let args = ["qloop", sub.get_name(), flag.as_str(), bad];
                let Err(e) = Cli::try_parse_from(args) else {
                    panic!("{args:?} was accepted");
                };
                assert_eq!(e.kind(), ErrorKind::ValueValidation, "{args:?}: {e}");
                assert!(e.to_string().contains(needle), "{args:?}: {e}");
                if ty != TypeId::of::<f64>() {
                    let args = ["qloop", sub.get_name(), flag.as_str(), "-1"];
                    let Err(e) = Cli::try_parse_from(args) else {
                        panic!("{args:?} was accepted");
                    };
                    assert!(e.to_string().contains("negative"), "{args:?}: {e}");
                }
            }
        }
        assert!(
            floats >= 40 && integers >= 40,
            "{floats} float, {integers} integer flags"
        );
    }
}
