//! `qloop inspect F.mcap`: a summary of a recording.

use anyhow::Result;
use clap::Args;
use messages::{Wire, v1};
use recordings::read_recording;
use serde_json::json;
use std::path::PathBuf;

/// Options of `qloop inspect`.
#[derive(Args, Clone, Debug)]
pub struct InspectArgs {
    /// The MCAP file.
    pub file: PathBuf,
    /// Print one JSON object on stdout instead of tables.
    #[arg(long)]
    pub json: bool,
}

/// Entry point of `qloop inspect`.
pub fn run(args: InspectArgs) -> Result<()> {
    let rec = read_recording(&args.file)?;
    let channels = rec.channels();
    let outcomes = rec.decode_leaf::<v1::Outcome>("outcome")?;
    let stats = rec.decode_leaf::<v1::LoopStats>("stats")?;
    let specs: Vec<(String, v1::EpisodeSpec)> = {
        let mut seen = std::collections::BTreeSet::new();
        rec.decode_leaf::<v1::EpisodeSpec>("spec")?
            .into_iter()
            .filter(|(t, s)| seen.insert((t.clone(), s.episode)))
            .collect()
    };
    let shadows = crate::replay::episodes(&rec)
        .map(|e| crate::replay::shadow_disagreement(&e))
        .unwrap_or_default();
    let undecodable = rec
        .messages
        .iter()
        .filter(|m| {
            m.schema == v1::Control::FULL_NAME && v1::Control::decode_bytes(&m.data).is_err()
        })
        .count();
    if args.json {
        let v = json!({
            "file": args.file.display().to_string(),
            "messages": rec.messages.len(),
            "damage": rec.damage,
            "channels": channels.iter().map(|(t, (s, n))| json!({"topic": t, "schema": s, "count": n})).collect::<Vec<_>>(),
            "episodes": specs.iter().map(|(t, s)| json!({"topic": t, "run": s.run, "episode": s.episode, "steps": s.steps, "seed": s.seed, "dt": s.dt})).collect::<Vec<_>>(),
            "outcomes": outcomes.iter().map(|(t, o)| json!({"topic": t, "episode": o.episode, "final_fidelity": o.final_fidelity, "final_energy": o.final_energy,
                "missing": o.missing, "late": o.late, "rejected": o.rejected,
                "rejections": o.rejections.iter().map(|r| json!({"reason": r.reason, "count": r.count})).collect::<Vec<_>>()})).collect::<Vec<_>>(),
            "stats": stats.iter().map(|(t, s)| json!({"topic": t, "episode": s.episode, "latency_p50_us": s.latency_p50_us, "latency_p99_us": s.latency_p99_us})).collect::<Vec<_>>(),
            "undecodable_controls": undecodable,
            "shadow": shadows,
            "metadata": rec.metadata.iter().map(|(n, m)| json!({"name": n, "entries": m})).collect::<Vec<_>>(),
        });
        println!("{}", serde_json::to_string(&v)?);
        return Ok(());
    }
    println!(
        "{}: {} messages{}",
        args.file.display(),
        rec.messages.len(),
        rec.damage
            .as_ref()
            .map_or(String::new(), |d| format!(" (reading stopped early: {d})"))
    );
    println!("\n{:<48} {:<28} {:>8}", "channel", "schema", "messages");
    for (t, (s, n)) in &channels {
        println!("{t:<48} {s:<28} {n:>8}");
    }
    if let Some(meta) = rec.metadata_named("qloop") {
        println!(
            "\nmetadata: {}",
            meta.iter()
                .map(|(k, v)| format!("{k}={v}"))
                .collect::<Vec<_>>()
                .join(", ")
        );
    }
    println!("\n{} episodes", specs.len());
    if !outcomes.is_empty() {
        println!(
            "\n{:<24} {:>7} {:>10} {:>8} {:>5} {:>8}  rejections",
            "run", "episode", "fidelity", "missing", "late", "rejected"
        );
        for (t, o) in &outcomes {
            let run = t.split('/').nth(2).unwrap_or("");
            let why = o
                .rejections
                .iter()
                .map(|r| format!("{}={}", r.reason, r.count))
                .collect::<Vec<_>>()
                .join(" ");
            println!(
                "{run:<24} {:>7} {:>10.4} {:>8} {:>5} {:>8}  {why}",
                o.episode, o.final_fidelity, o.missing, o.late, o.rejected
            );
        }
    }
    if !shadows.is_empty() {
        println!("\nstandby controllers vs the applied control");
        println!(
            "{:<24} {:>7} {:<16} {:>6} {:>12} {:>12}",
            "run", "episode", "controller", "steps", "mean |diff|", "max |diff|"
        );
        for d in &shadows {
            println!(
                "{:<24} {:>7} {:<16} {:>6} {:>12.4} {:>12.4}",
                d.run, d.episode, d.controller, d.steps, d.mean_abs, d.max_abs
            );
        }
    }
    if undecodable > 0 {
        println!("\n{undecodable} control messages do not decode (recorded bad input)");
    }
    Ok(())
}
