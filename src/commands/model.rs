//! `qloop model`: checks a model (a model file or a built-in one) and says what it is: its
//! space, parameters, Hamiltonians, channels, observables and the episode `qloop sim` would
//! serve; `--spec-out F.pb` writes that episode's spec as the protocol's bytes, for a lab bridge
//! that serves the same system (examples/python-bridge, `--spec`).

use crate::args::EpisodeArgs;
use anyhow::{Context, Result};
use clap::Args;
use physics::model_file::SubsystemKind;
use physics::{ModelSpec, spectrum};
use prost::Message;
use serde_json::json;
use std::path::PathBuf;

/// Options of `qloop model`.
#[derive(Args, Clone, Debug)]
pub struct ModelArgs {
    /// The model and its episode (--model-file F with --param, or --model and its flags;
    /// --steps, --dt, --init, --target, --delay-steps, ...).
    #[command(flatten)]
    pub episode: EpisodeArgs,
    /// Write episode 0's spec (an encoded qloop.v1.EpisodeSpec, the model's operators
    /// included) to this file.
    #[arg(long = "spec-out", value_name = "F.pb")]
    pub spec_out: Option<PathBuf>,
    /// Print one JSON object on stdout instead of the summary.
    #[arg(long)]
    pub json: bool,
}

/// The largest |entry| of an operator (0 for none).
fn largest(op: &physics::SparseOp) -> f64 {
    op.vals().iter().map(|v| v.norm()).fold(0.0, f64::max)
}

/// Entry point of `qloop model`.
pub fn run(args: ModelArgs) -> Result<()> {
    let episodes = args.episode.episodes(1)?;
    let (spec, file) = (&episodes.first, &episodes.file);
    let model = spec.model.build()?;
    let ground = (model.dim() <= 4096)
        .then(|| spectrum::ground_state(model.as_ref(), spec.initial_control).ok())
        .flatten();
    if let Some(path) = &args.spec_out {
        let bytes = messages::convert::episode_to_wire(spec).encode_to_vec();
        std::fs::write(path, &bytes).with_context(|| format!("writing {}", path.display()))?;
    }
    let channels: Vec<_> = model
        .channels()
        .iter()
        .map(|c| json!({"eta": c.eta, "entries": c.op.nnz(), "largest": largest(&c.op)}))
        .collect();
    let controls: Vec<&physics::SparseOp> =
        physics::models::control_hamiltonians(model.as_ref()).collect();
    let control_json: Vec<_> = controls
        .iter()
        .zip(spec.axes())
        .map(|(h, a)| {
            json!({"entries": h.nnz(), "largest": largest(h), "min": a.min, "max": a.max, "initial": a.initial})
        })
        .collect();
    let observables: Vec<&str> = model
        .observables()
        .iter()
        .map(|(n, _)| n.as_str())
        .collect();
    if args.json {
        let mut out = json!({
            "name": model.name(),
            "dim": model.dim(),
            "h_drift": {"entries": model.h_drift().nnz(), "largest": largest(model.h_drift())},
            "h_control": {"entries": model.h_control().nnz(), "largest": largest(model.h_control())},
            "controls": control_json,
            "channels": channels,
            "observables": observables,
            "episode": spec,
            "ground_energy": ground.as_ref().map(|g| g.ground_energy),
        });
        if let Some(f) = file {
            out["parameters"] = json!(f.parameters);
            out["description"] = json!(f.description);
        }
        println!("{}", serde_json::to_string(&out)?);
        return Ok(());
    }
    println!("model {} (dimension {})", model.name(), model.dim());
    if let Some(f) = file {
        if let Some(d) = &f.description {
            println!("  {d}");
        }
        let subs: Vec<String> = f
            .subsystems
            .iter()
            .map(|s| match s.kind {
                SubsystemKind::Qubit => format!("{} (qubit)", s.name),
                SubsystemKind::Spins(n) => format!("{} ({n} spins)", s.name),
                SubsystemKind::Mode(d) => format!("{} (mode, cutoff {d})", s.name),
            })
            .collect();
        println!("subsystems: {}", subs.join(" x "));
        let params: Vec<String> = f
            .parameters
            .iter()
            .map(|(k, v)| format!("{k} = {v}"))
            .collect();
        println!("parameters: {}", params.join(", "));
    } else if let ModelSpec::Custom(_) = spec.model {
        println!("(given by its operators)");
    }
    println!(
        "H_drift: {} entries (largest {:.4})",
        model.h_drift().nnz(),
        largest(model.h_drift()),
    );
    for (k, (h, a)) in controls.iter().zip(spec.axes()).enumerate() {
        println!(
            "control {}: H_{}: {} entries (largest {:.4}), in [{}, {}] from {}",
            k + 1,
            k + 1,
            h.nnz(),
            largest(h),
            a.min,
            a.max,
            a.initial
        );
    }
    for (j, c) in model.channels().iter().enumerate() {
        println!(
            "channel {j}: eta {}, {} entries (largest {:.4})",
            c.eta,
            c.op.nnz(),
            largest(&c.op)
        );
    }
    println!("observables: {}", observables.join(", "));
    println!(
        "episode: {} steps of dt = {}, scheme {}{}",
        spec.steps,
        spec.dt,
        spec.scheme.name(),
        if spec.delay_steps > 0 {
            format!(", loop delay {} intervals", spec.delay_steps)
        } else {
            String::new()
        }
    );
    if let Some(g) = &ground {
        println!(
            "H({}) ground energy {:.6}, gap {:.6}",
            spec.initial_control, g.ground_energy, g.gap
        );
    }
    if let Some(path) = &args.spec_out {
        println!("spec written to {}", path.display());
    }
    Ok(())
}
