//! `qloop play F.mcap`: republishes a recording's messages on their recorded keys, e.g. a lab
//! log's spec and measurements into a running `qloop control`.

use crate::args::SessionArgs;
use crate::config::merge_with_file;
use crate::recording::{DamageArgs, read_checked};
use anyhow::{Context, Result, bail};
use clap::Args;
use recordings::{Pace, PlayOptions, RecordedMessage, Recording, play};
use regex::Regex;
use serde::{Deserialize, Serialize};
use serde_json::json;
use std::path::PathBuf;
use std::time::Duration;
use transport::Role;
use zenoh::Wait;

/// Options of `qloop play`.
#[derive(Args, Clone, Debug, Default, Serialize, Deserialize)]
pub struct PlayArgs {
    /// TOML file with any of these options (keys as the flags, with '_' for '-'); flags win.
    #[arg(long)]
    #[serde(skip)]
    pub config: Option<PathBuf>,
    /// The MCAP recording to play.
    pub file: PathBuf,
    /// Zenoh session (the keys are the recorded topics).
    #[command(flatten)]
    #[serde(flatten)]
    pub zenoh: SessionArgs,
    /// Speed: the recorded gaps between messages are divided by R (2: twice as fast); 0 plays
    /// as fast as possible [default: 1, the recorded timing].
    #[arg(long, allow_hyphen_values = true, value_parser = crate::flags::finite)]
    pub rate: Option<f64>,
    /// Play the recording again and again until Ctrl-C (or SIGTERM).
    #[arg(long = "loop")]
    #[serde(default, rename = "loop")]
    pub repeat: bool,
    /// Play only the channels whose topic matches this regular expression (unanchored), e.g.
    /// '/(spec|measurement)$' [default: every channel].
    #[arg(long)]
    pub topics: Option<String>,
    /// Wait up to this many seconds for a subscriber on one of the played keys before the
    /// first message (0: start at once) [default: 10].
    #[arg(long = "wait-s", allow_hyphen_values = true, value_parser = crate::flags::finite)]
    pub wait_s: Option<f64>,
    /// Print one JSON summary on stdout when done.
    #[arg(long)]
    #[serde(default)]
    pub json: bool,
    /// Whether a damaged file is an error.
    #[command(flatten)]
    #[serde(flatten)]
    pub damage: DamageArgs,
}

/// The regular expression of `--topics`, with a clear error when it is not one.
pub fn topic_filter(pattern: &str) -> Result<Regex> {
    Regex::new(pattern)
        .with_context(|| format!("--topics {pattern:?} is not a valid regular expression"))
}

/// The messages of `rec` on topics matching `topics` (every message when `None`), in file
/// order. Errors when there is nothing to play.
pub fn select(rec: &Recording, topics: Option<&Regex>) -> Result<Vec<RecordedMessage>> {
    if rec.messages.is_empty() {
        bail!(
            "the recording holds no readable message{}",
            rec.damage
                .as_ref()
                .map_or(String::new(), |d| format!(" (damaged: {d})"))
        );
    }
    let Some(re) = topics else {
        return Ok(rec.messages.clone());
    };
    let selected: Vec<RecordedMessage> = rec
        .messages
        .iter()
        .filter(|m| re.is_match(&m.topic))
        .cloned()
        .collect();
    if selected.is_empty() {
        let known: Vec<String> = rec.channels().into_keys().collect();
        bail!(
            "no channel matches --topics {:?}; the recording has {known:?}",
            re.as_str()
        );
    }
    Ok(selected)
}

fn pace(rate: Option<f64>) -> Result<Pace> {
    match rate {
        None => Ok(Pace::Recorded(1.0)),
        Some(0.0) => Ok(Pace::AsFastAsPossible),
        Some(r) if r.is_finite() && r > 0.0 => Ok(Pace::Recorded(r)),
        Some(r) => bail!(
            "invalid value {} for --rate: must be a finite number > 0 (or 0 for as fast as possible)",
            crate::flags::show(r)
        ),
    }
}

/// Entry point of `qloop play`.
pub fn run(args: PlayArgs) -> Result<()> {
    let args = merge_with_file(&args, args.config.as_deref())?;
    let pace = pace(args.rate)?;
    let wait = match args.wait_s {
        None => Duration::from_secs(10),
        Some(s) => crate::flags::seconds("wait-s", s, true)?,
    };
    let filter = args.topics.as_deref().map(topic_filter).transpose()?;
    let rec = read_checked(&args.file, args.damage).context("cannot read the recording")?;
    let messages = select(&rec, filter.as_ref())?;
    let keys = messages
        .iter()
        .map(|m| m.topic.as_str())
        .collect::<std::collections::BTreeSet<_>>()
        .len();
    let session = args.zenoh.options_as(Role::Sim).open()?;
    let stop = crate::interrupt::stop_signal()?;
    tracing::info!(
        file = %args.file.display(),
        messages = messages.len(),
        keys,
        "playing{}",
        if args.repeat { " until Ctrl-C" } else { "" }
    );
    let opts = PlayOptions {
        pace,
        repeat: args.repeat,
        wait_for_subscriber: wait,
    };
    let report = play(&session, &messages, &opts, stop.flag())?;
    // Closing drains what is still queued for the wire.
    session
        .close()
        .wait()
        .map_err(|e| anyhow::anyhow!("zenoh: {e}"))?;
    let total: u64 = report.published.values().sum();
    let rate = match pace {
        Pace::Recorded(r) => json!(r),
        Pace::AsFastAsPossible => json!(null),
    };
    if args.json {
        let v = json!({
            "file": args.file.display().to_string(),
            "messages": total,
            "keys": report.published.iter().map(|(k, n)| json!({"key": k, "messages": n})).collect::<Vec<_>>(),
            "passes": report.passes,
            "duration_s": report.duration_s,
            "rate": rate,
            "loop": args.repeat,
            "interrupted": report.interrupted,
            "subscriber_matched": report.subscriber_matched,
            "spec_queries": report.spec_queries,
            "damage": rec.damage,
        });
        println!("{}", serde_json::to_string(&v)?);
        return Ok(());
    }
    println!(
        "{}: {total} messages published on {} keys in {:.3} s ({} pass{}{}{})",
        args.file.display(),
        report.published.len(),
        report.duration_s,
        report.passes,
        if report.passes == 1 { "" } else { "es" },
        match pace {
            Pace::Recorded(r) => format!(", rate {r}"),
            Pace::AsFastAsPossible => ", as fast as possible".into(),
        },
        if report.interrupted {
            ", interrupted"
        } else {
            ""
        }
    );
    println!("\n{:<48} {:>8}", "key", "messages");
    for (key, n) in &report.published {
        println!("{key:<48} {n:>8}");
    }
    if report.spec_queries > 0 {
        println!("\n{} spec queries answered", report.spec_queries);
    }
    if let Some(d) = &rec.damage {
        println!(
            "\nthe recording is damaged; only the messages before the damage were played: {d}"
        );
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rate_zero_is_as_fast_as_possible_and_bad_rates_are_rejected() {
        assert_eq!(pace(None).unwrap(), Pace::Recorded(1.0));
        assert_eq!(pace(Some(0.0)).unwrap(), Pace::AsFastAsPossible);
        assert_eq!(pace(Some(2.5)).unwrap(), Pace::Recorded(2.5));
        for bad in [-1.0, f64::NAN, f64::INFINITY] {
            assert!(pace(Some(bad)).is_err(), "{bad}");
        }
    }
}
