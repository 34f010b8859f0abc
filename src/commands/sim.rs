//! `qloop sim`: the simulator node.

use crate::args::{EpisodeArgs, ZenohArgs};
use crate::config::merge_with_file;
use crate::flags;
use crate::recording::open_log;
use anyhow::{Result, bail};
use clap::Args;
use serde::{Deserialize, Serialize};
use serde_json::json;
use sim_node::{ClockMode, Fallback, SimConfig, serve};
use std::path::PathBuf;
use std::time::Duration;
use transport::Role;

/// Options of `qloop sim`.
#[derive(Args, Clone, Debug, Default, Serialize, Deserialize)]
pub struct SimArgs {
    /// TOML file with any of these options (keys as the flags, with '_' for '-'); flags win.
    #[arg(long)]
    #[serde(skip)]
    pub config: Option<PathBuf>,
    /// Zenoh session and keys.
    #[command(flatten)]
    #[serde(flatten)]
    pub zenoh: ZenohArgs,
    /// The episodes to serve.
    #[command(flatten)]
    #[serde(flatten)]
    pub episode: EpisodeArgs,
    /// Clock: lockstep (wait for each control) or realtime (fixed period) [default: lockstep].
    #[arg(long)]
    pub clock: Option<String>,
    /// Lockstep: how long to wait for one control, in ms, >= 1 [default: 1000].
    #[arg(long = "timeout-ms", allow_negative_numbers = true, value_parser = flags::whole::<u64>)]
    pub timeout_ms: Option<u64>,
    /// Realtime: the step period in microseconds, >= 1 [default: 1000].
    #[arg(long = "period-us", allow_negative_numbers = true, value_parser = flags::whole::<u64>)]
    pub period_us: Option<u64>,
    /// What a missing control becomes: hold (the last one) or zero [default: hold].
    #[arg(long)]
    pub fallback: Option<String>,
    /// The active controller's id at start [default: the first controller that announces itself].
    #[arg(long)]
    pub controller: Option<String>,
    /// How long to wait for a ready controller per episode, in seconds, > 0 [default: 30].
    #[arg(long = "start-timeout-s", allow_hyphen_values = true, value_parser = flags::finite)]
    pub start_timeout_s: Option<f64>,
    /// Serve this many runs at once (1..=1024, a thread each), named `<run>-0` ..
    /// `<run>-<N-1>`; run `i` adds `i` to the seed, so the runs see different noise
    /// [default: 1, the run `--run` itself].
    #[arg(long, allow_negative_numbers = true, value_parser = flags::whole::<usize>)]
    pub runs: Option<usize>,
    /// Record this node's own traffic to an MCAP file (on SIGINT or SIGTERM the file is
    /// finished and the node exits 130 or 143; a killed node loses about its last second).
    #[arg(long)]
    pub record: Option<PathBuf>,
    /// Print one JSON object with every outcome on stdout.
    #[arg(long)]
    #[serde(default)]
    pub json: bool,
}

/// The simulator configuration of these options.
pub fn sim_config(args: &SimArgs) -> Result<SimConfig> {
    let d = SimConfig::default();
    let (timeout_ms, period_us) = (
        args.timeout_ms
            .unwrap_or(ClockMode::LOCKSTEP_TIMEOUT.as_millis() as u64),
        args.period_us
            .unwrap_or(ClockMode::REALTIME_PERIOD.as_micros() as u64),
    );
    flags::ticks("timeout-ms", timeout_ms, 1000)?;
    flags::ticks("period-us", period_us, 1_000_000)?;
    let clock = match args.clock.as_deref().unwrap_or("lockstep") {
        "lockstep" => ClockMode::Lockstep {
            timeout: Duration::from_millis(timeout_ms),
        },
        "realtime" => ClockMode::Realtime {
            period: Duration::from_micros(period_us),
        },
        other => bail!("unknown clock {other:?} (expected lockstep or realtime)"),
    };
    let fallback = match args.fallback.as_deref() {
        None => d.fallback,
        Some("hold") => Fallback::Hold,
        Some("zero") => Fallback::Zero,
        Some(other) => bail!("unknown fallback {other:?} (expected hold or zero)"),
    };
    let start_timeout = match args.start_timeout_s {
        Some(s) => flags::seconds("start-timeout-s", s, false)?,
        None => d.start_timeout,
    };
    Ok(SimConfig {
        keys: args.zenoh.keys()?,
        clock,
        fallback,
        start_timeout,
        controller: args.controller.clone(),
    })
}

/// Entry point of `qloop sim`.
pub fn run(args: SimArgs) -> Result<()> {
    let args = merge_with_file(&args, args.config.as_deref())?;
    let cfg = sim_config(&args)?;
    let runs = args.runs.unwrap_or(1);
    crate::limits::runs(runs)?;
    let episodes = args.episode.episodes(1)?;
    episodes.check_memory(runs as u64, "qloop sim")?;
    let specs = episodes.specs();
    let session = args.zenoh.options_as(Role::Sim).open()?;
    tracing::info!(
        run = cfg.keys.run(),
        episodes = specs.len(),
        "simulator serving"
    );
    let log = args
        .record
        .as_deref()
        .map(|p| open_log(p, &specs, cfg.keys.run()))
        .transpose()?;
    // SIGINT / SIGTERM: finish the recording (summary, footer) and exit 130 / 143.
    if let Some(log) = &log {
        crate::interrupt::finish_on_signal(log.clone())?;
    }
    if runs > 1 {
        let result = serve_many(&session, &cfg, &specs, runs, log.clone(), args.json);
        if let Some(log) = log {
            crate::recording::finish_log(log)?;
        }
        return result;
    }
    let reports = serve(&session, &cfg, &specs, log.clone());
    if let Some(log) = log {
        crate::recording::finish_log(log)?;
    }
    let reports = reports?;
    if args.json {
        let outcomes: Vec<_> = reports
            .iter()
            .map(|r| {
                json!({"episode": r.outcome.episode, "steps": r.outcome.steps, "final_fidelity": r.outcome.final_fidelity, "final_energy": r.outcome.final_energy,
                       "missing": r.outcome.missing, "late": r.outcome.late, "rejected": r.outcome.rejected,
                       "latency_p50_us": r.stats.latency_p50_us, "latency_p99_us": r.stats.latency_p99_us})
            })
            .collect();
        println!(
            "{}",
            serde_json::to_string(&json!({ "run": cfg.keys.run(), "outcomes": outcomes }))?
        );
    } else {
        for r in &reports {
            println!(
                "episode {:>4}: final fidelity {:.4}, final energy {:.4}, missing {}, late {}, rejected {}, loop p50 {:.0} us, p99 {:.0} us",
                r.outcome.episode,
                r.outcome.final_fidelity,
                r.outcome.final_energy,
                r.outcome.missing,
                r.outcome.late,
                r.outcome.rejected,
                r.stats.latency_p50_us,
                r.stats.latency_p99_us
            );
        }
    }
    Ok(())
}

/// `qloop sim --runs N`: the runs `<run>-<i>` at once, run `i` with seed + `i`; a summary per
/// run (episodes, mean final fidelity, missing, rejected, loop latency).
fn serve_many(
    session: &zenoh::Session,
    cfg: &SimConfig,
    specs: &[physics::EpisodeSpec],
    runs: usize,
    log: Option<recordings::SharedLog>,
    json_out: bool,
) -> Result<()> {
    let base = cfg.keys.run().to_string();
    let cfgs: Vec<SimConfig> = (0..runs)
        .map(|i| {
            Ok(SimConfig {
                keys: messages::keys::RunKeys::new(cfg.keys.prefix(), &format!("{base}-{i}"))?,
                ..cfg.clone()
            })
        })
        .collect::<Result<_>>()?;
    let per_run: Vec<Vec<physics::EpisodeSpec>> = (0..runs as u64)
        .map(|i| {
            specs
                .iter()
                .map(|s| physics::EpisodeSpec {
                    seed: s.seed.wrapping_add(i),
                    ..s.clone()
                })
                .collect()
        })
        .collect();
    let results = sim_node::serve_runs(session, &cfgs, &per_run, log);
    let mut rows = Vec::new();
    let mut failed = 0;
    for (c, r) in cfgs.iter().zip(results) {
        match r {
            Ok(reports) => {
                let n = reports.len().max(1) as f64;
                let mut lat: Vec<f64> = reports
                    .iter()
                    .flat_map(|r| r.latencies_us.clone())
                    .collect();
                lat.sort_by(f64::total_cmp);
                let q = |p: f64| {
                    lat.get(((lat.len().max(1) - 1) as f64 * p).round() as usize)
                        .copied()
                        .unwrap_or(0.0)
                };
                rows.push(json!({
                    "run": c.keys.run(), "episodes": reports.len(),
                    "mean_final_fidelity": reports.iter().map(|r| r.outcome.final_fidelity).sum::<f64>() / n,
                    "missing": reports.iter().map(|r| r.outcome.missing).sum::<u32>(),
                    "rejected": reports.iter().map(|r| r.outcome.rejected).sum::<u32>(),
                    "latency_p50_us": q(0.5), "latency_p99_us": q(0.99),
                }));
            }
            Err(e) => {
                failed += 1;
                tracing::error!(run = c.keys.run(), error = %e, "run failed");
                rows.push(json!({"run": c.keys.run(), "error": e.to_string()}));
            }
        }
    }
    if json_out {
        println!("{}", serde_json::to_string(&json!({ "runs": rows }))?);
    } else {
        for r in &rows {
            println!("{r}");
        }
    }
    if failed > 0 {
        bail!("{failed} of {runs} runs failed");
    }
    Ok(())
}
