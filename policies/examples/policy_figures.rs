//! Figures of the analytic policies on the source paper's qubit scenario (docs/physics.md, system 1:
//! eta = 0.7, kappa = 1, eps = 0, target Bloch (0, 1, 0), initial Bloch (2 sqrt(35)/12, 0, 1/6),
//! dt = 0.03, 100 steps) with bounds [-4, 4] and [-40, 40], plus the qubit-cavity model with the
//! reduced-qubit target, and the cost of one `act` call.
//!
//! `cargo run --release -p controller-node --example policy_figures -- [episodes] [threads]`
//! (default 2000 episodes, all cores). The numbers do not depend on the thread count.

use physics::models::{ModelSpec, QubitCavityParams};
use physics::{EpisodeSpec, State, StateData};
use policies::Observation;
use policies::episode::{run_ensemble, run_episode};
use policies::{PolicyConfig, build};
use std::time::Instant;

fn paper_spec(bound: f64) -> EpisodeSpec {
    EpisodeSpec {
        seed: 2024,
        lambda_min: -bound,
        lambda_max: bound,
        ..physics::presets::FIG2.spec()
    }
}

fn cavity_spec(bound: f64) -> EpisodeSpec {
    let p = QubitCavityParams::default();
    let q = State::pure_from_bloch(physics::presets::paper_initial_bloch()).expect("unit");
    let vac = State::basis(p.d, 0).expect("vacuum");
    EpisodeSpec {
        model: ModelSpec::QubitCavity(p),
        initial: StateData::from_state(&q.tensor(&vac)),
        ..paper_spec(bound)
    }
}

fn table(title: &str, base: &EpisodeSpec, names: &[&str], episodes: u64, threads: usize) {
    println!("\n{title} ({episodes} episodes, seed {})", base.seed);
    println!("| policy | mean final fidelity | s.e. |");
    println!("|---|---|---|");
    for name in names {
        let cfg: PolicyConfig = name.parse().expect("known policy");
        let t = Instant::now();
        let summary = run_ensemble(
            |e| EpisodeSpec {
                episode: e,
                ..base.clone()
            },
            episodes,
            || build(&cfg),
            threads,
        )
        .expect("ensemble runs");
        let f = summary.final_fidelity();
        println!(
            "| {name} | {:.4} | {:.4} |   ({:.2} s)",
            f.mean,
            f.sem,
            t.elapsed().as_secs_f64()
        );
    }
}

/// Nanoseconds per `act` on the observations of one closed-loop episode, repeated.
fn ns_per_act(spec: &EpisodeSpec, name: &str, repeats: usize) -> f64 {
    let cfg: PolicyConfig = name.parse().expect("known policy");
    let mut policy = build(&cfg);
    let run = run_episode(spec, policy.as_mut()).expect("episode runs");
    let applied: Vec<f64> = (0..spec.steps)
        .map(|k| run.applied(spec, k).expect("within the episode"))
        .collect();
    let mut total = 0.0;
    let mut sink = 0.0;
    for _ in 0..repeats {
        policy.reset(spec).expect("reset");
        let t = Instant::now();
        for (k, (dr, &lambda)) in run.dr.iter().zip(&applied).enumerate() {
            sink += policy
                .act(&Observation {
                    step: k as u64,
                    dr,
                    applied: lambda.into(),
                })
                .expect("act");
        }
        total += t.elapsed().as_secs_f64();
    }
    std::hint::black_box(sink);
    total * 1e9 / (repeats * spec.steps) as f64
}

fn main() {
    let mut args = std::env::args().skip(1);
    let episodes: u64 = args.next().and_then(|a| a.parse().ok()).unwrap_or(2000);
    let threads: usize = args.next().and_then(|a| a.parse().ok()).unwrap_or(0);
    let names = ["zero", "random", "linear", "greedy", "paqs"];
    for bound in [4.0, 40.0] {
        table(
            &format!("Qubit, paper scenario, bounds [-{bound}, {bound}]"),
            &paper_spec(bound),
            &names,
            episodes,
            threads,
        );
    }
    table(
        "Qubit-cavity (defaults), reduced-qubit target, bounds [-4, 4]",
        &cavity_spec(4.0),
        &["zero", "greedy", "paqs"],
        (episodes / 4).max(2),
        threads,
    );
    println!("\nns per act (one thread, closed-loop observations of one episode):");
    for (label, spec) in [
        ("qubit", paper_spec(4.0)),
        ("qubit-cavity", cavity_spec(4.0)),
    ] {
        for name in ["greedy", "paqs"] {
            let repeats = if label == "qubit" { 20_000 } else { 500 };
            println!(
                "  {label:13} {name:7} {:9.0} ns",
                ns_per_act(&spec, name, repeats)
            );
        }
    }
}
