//! `qloop inspect F.mcap`: a summary of a recording; `--recover` writes a repaired copy of a
//! damaged one instead.

use crate::recording::{DamageArgs, damaged};
use anyhow::{Context, Result};
use clap::Args;
use messages::{Wire, v1};
use recordings::{
    Recording, RecoveryReport, describe_log_range, describe_log_time, read_recording, recover,
};
use serde_json::json;
use std::path::{Path, PathBuf};

/// Options of `qloop inspect`.
#[derive(Args, Clone, Debug)]
pub struct InspectArgs {
    /// The MCAP file.
    pub file: PathBuf,
    /// Print one JSON object on stdout instead of tables.
    #[arg(long)]
    pub json: bool,
    /// Write a repaired copy of a damaged or truncated file: every record that passes the
    /// integrity checks, with a new summary and footer. A chunk that fails its CRC is dropped
    /// whole (and named); the intact chunks after it are copied. Reading stops at a cut or at
    /// damage that breaks the record framing.
    #[arg(long)]
    pub recover: bool,
    /// With --recover: the repaired copy [default: F.recovered.mcap beside F].
    #[arg(long, short, requires = "recover")]
    pub output: Option<PathBuf>,
    /// Whether a damaged file is an error.
    #[command(flatten)]
    pub damage: DamageArgs,
}

/// The default name of the repaired copy of `file`: `F.recovered.mcap` for `F.mcap`.
pub fn recovered_path(file: &Path) -> PathBuf {
    let name = file
        .file_name()
        .map_or_else(String::new, |n| n.to_string_lossy().into_owned());
    let stem = name.strip_suffix(".mcap").unwrap_or(&name);
    file.with_file_name(format!("{stem}.recovered.mcap"))
}

fn print_recovery(input: &Path, output: &Path, r: &RecoveryReport) {
    let read = r.damage.as_ref().map_or(r.input_bytes, |d| d.offset);
    println!(
        "{} -> {} ({read} of its {} bytes read, {} written)",
        input.display(),
        output.display(),
        r.input_bytes,
        r.output_bytes
    );
    println!(
        "copied: {} messages on {} channels, {} schemas, {} metadata records, {} attachments",
        r.messages, r.channels, r.schemas, r.metadata, r.attachments
    );
    match r.log_time {
        Some(range) => println!("log times copied: {}", describe_log_range(range)),
        None => println!("log times copied: none (no message copied)"),
    }
    println!("chunks that pass their CRC: {}", r.chunks);
    if r.channels_from_summary > 0 {
        println!(
            "      {} channel definitions taken from the input's summary (their own records were in a dropped chunk)",
            r.channels_from_summary
        );
    }
    for d in &r.skipped {
        println!("dropped: {d}");
    }
    if r.orphaned_messages > 0 {
        println!(
            "dropped: {} messages of intact chunks whose channel was defined only in a dropped chunk",
            r.orphaned_messages
        );
    }
    match &r.damage {
        None if r.complete => println!("lost: nothing (the file was complete)"),
        None => println!("lost: only what is listed as dropped above"),
        Some(d) if d.in_summary => println!(
            "lost: only the summary section ({d}); every data record was checked and copied"
        ),
        Some(d) => {
            println!(
                "lost: {} bytes from byte {}: {}; any records after it, and the summary",
                d.lost_bytes, d.offset, d.reason
            );
            if let Some(c) = &d.chunk {
                let times = c
                    .log_time
                    .map_or_else(|| "an unknown log-time range".into(), describe_log_range);
                let after = r.log_time.map_or_else(String::new, |[_, last]| {
                    format!(", messages after {}", describe_log_time(last))
                });
                println!(
                    "      chunk {} ({} bytes present) held {times}{after}: not copied",
                    c.index, c.bytes
                );
            }
        }
    }
    if !r.topics.is_empty() {
        println!("\n{:<48} {:>8}", "channel", "copied");
        for (t, n) in &r.topics {
            println!("{t:<48} {n:>8}");
        }
    }
}

fn run_recover(args: &InspectArgs) -> Result<()> {
    let output = args
        .output
        .clone()
        .unwrap_or_else(|| recovered_path(&args.file));
    let report = recover(&args.file, &output)
        .with_context(|| format!("cannot recover {}", args.file.display()))?;
    if args.json {
        let mut v = serde_json::to_value(&report)?;
        v["file"] = json!(args.file.display().to_string());
        v["output"] = json!(output.display().to_string());
        println!("{}", serde_json::to_string(&v)?);
    } else {
        print_recovery(&args.file, &output, &report);
    }
    Ok(())
}

/// Entry point of `qloop inspect`.
pub fn run(args: InspectArgs) -> Result<()> {
    if args.recover {
        return run_recover(&args);
    }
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
        return refuse_damage(&args, &rec);
    }
    println!("{}: {} messages", args.file.display(), rec.messages.len());
    if let Some(d) = &rec.damage {
        println!(
            "DAMAGED ({}) {d}\n  everything below covers only what precedes the damage",
            d.kind.name()
        );
    }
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
    refuse_damage(&args, &rec)
}

/// Exit 1 for a damaged file unless `--allow-damaged` (the summary is printed either way).
fn refuse_damage(args: &InspectArgs, rec: &Recording) -> Result<()> {
    match &rec.damage {
        Some(d) if !args.damage.allow_damaged => Err(damaged(&args.file, d, rec.messages.len())),
        _ => Ok(()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_repaired_copy_is_named_after_its_input() {
        assert_eq!(
            recovered_path(Path::new("runs/lab.mcap")),
            Path::new("runs/lab.recovered.mcap")
        );
        assert_eq!(
            recovered_path(Path::new("a.b.mcap")),
            Path::new("a.b.recovered.mcap")
        );
        assert_eq!(
            recovered_path(Path::new("/tmp/log")),
            Path::new("/tmp/log.recovered.mcap")
        );
    }
}
