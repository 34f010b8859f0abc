//! `qloop record`: the Zenoh -> MCAP recorder.

use crate::args::ZenohArgs;
use crate::config::merge_with_file;
use anyhow::{Context, Result, bail};
use clap::Args;
use recordings::{CODE_VERSION, McapLog, Recorder};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::PathBuf;
use std::time::{Duration, Instant};
use transport::Role;

/// Options of `qloop record`.
#[derive(Args, Clone, Debug, Default, Serialize, Deserialize)]
pub struct RecordArgs {
    /// TOML file with any of these options (keys as the flags, with '_' for '-'); flags win.
    #[arg(long)]
    #[serde(skip)]
    pub config: Option<PathBuf>,
    /// Zenoh session and keys.
    #[command(flatten)]
    #[serde(flatten)]
    pub zenoh: ZenohArgs,
    /// The MCAP file to write.
    #[arg(long, short)]
    pub output: Option<PathBuf>,
    /// Record every run under the prefix, not just --run.
    #[arg(long)]
    #[serde(default)]
    pub all: bool,
    /// Stop after this many seconds, > 0 [default: until Ctrl-C or SIGTERM].
    #[arg(long = "duration-s", allow_hyphen_values = true, value_parser = crate::flags::finite)]
    pub duration_s: Option<f64>,
    /// Stop (and close the file) once this many seconds (> 0) pass without a new message,
    /// after the first one: e.g. when the simulator exits or dies [default: never].
    #[arg(long = "idle-s", allow_hyphen_values = true, value_parser = crate::flags::finite)]
    pub idle_s: Option<f64>,
}

/// Entry point of `qloop record`.
pub fn run(args: RecordArgs) -> Result<()> {
    let args = merge_with_file(&args, args.config.as_deref())?;
    let Some(output) = args.output.clone() else {
        bail!("--output F.mcap is required")
    };
    let seconds =
        |flag, v: Option<f64>| v.map(|s| crate::flags::seconds(flag, s, false)).transpose();
    let limit = seconds("duration-s", args.duration_s)?;
    let idle = seconds("idle-s", args.idle_s)?;
    let keys = args.zenoh.keys()?;
    let subscriptions = if args.all {
        vec![
            format!("{}/run/**", keys.prefix()),
            format!("{}/controller/*", keys.prefix()),
        ]
    } else {
        vec![keys.all(), format!("{}/controller/*", keys.prefix())]
    };
    // Installed before the session and the file: a signal from here on stops the loop below,
    // which finishes the file (summary and footer) instead of leaving it cut off.
    let stop = crate::interrupt::stop_signal()?;
    let session = args.zenoh.options_as(Role::Observer).open()?;
    let mut log =
        McapLog::create(&output).with_context(|| format!("creating {}", output.display()))?;
    let mut meta = BTreeMap::new();
    meta.insert("code_version".to_string(), CODE_VERSION.to_string());
    meta.insert("recorder".to_string(), "qloop record".to_string());
    meta.insert("subscriptions".to_string(), subscriptions.join(" "));
    log.metadata("qloop", meta)?;
    let log = log.shared();
    let recorder = Recorder::start(&session, &subscriptions, log.clone())?;
    eprintln!(
        "recording {subscriptions:?} to {} (Ctrl-C or SIGTERM to stop)",
        output.display()
    );
    let start = Instant::now();
    let (mut seen, mut last_change) = (0u64, Instant::now());
    while !stop.is_set() && limit.is_none_or(|l| start.elapsed() < l) {
        std::thread::sleep(Duration::from_millis(50));
        let now_seen = recorder.recorded();
        if now_seen != seen {
            (seen, last_change) = (now_seen, Instant::now());
        } else if seen > 0 && idle.is_some_and(|i| last_change.elapsed() >= i) {
            eprintln!(
                "no message for {:.1} s; stopping",
                last_change.elapsed().as_secs_f64()
            );
            break;
        }
    }
    let (recorded, failed) = recorder.stop()?;
    log.finish()?;
    let stopped_by = stop
        .name()
        .map_or(String::new(), |s| format!("stopped by {s}; "));
    eprintln!(
        "{stopped_by}{recorded} messages recorded to {} ({failed} failed), file finished",
        output.display()
    );
    Ok(())
}
