//! `qloop control --policy P`: the controller node.

use crate::args::ZenohArgs;
use crate::config::merge_with_file;
use crate::flags;
use anyhow::{Context, Result, bail};
use clap::Args;
use controller_node::node::{ControllerConfig, NodeReport, serve};
use recordings::McapLog;
use serde::{Deserialize, Serialize};
use serde_json::json;
use std::path::PathBuf;
use transport::Role;

/// Options of `qloop control`.
#[derive(Args, Clone, Debug, Default, Serialize, Deserialize)]
pub struct ControlArgs {
    /// TOML file with any of these options (keys as the flags, with '_' for '-'); flags win.
    #[arg(long)]
    #[serde(skip)]
    pub config: Option<PathBuf>,
    /// Zenoh session and keys.
    #[command(flatten)]
    #[serde(flatten)]
    pub zenoh: ZenohArgs,
    /// Policy: zero, constant=<lambda>, random[=<seed>], linear[=<gain>], greedy[=joint], paqs[=<epsilon>], sweep (ising), transformer (the shipped model, or --weights), rnn, gru (the shipped cavity models, or --weights), decision-transformer (ising; --weights DIR from `qloop train --policy decision-transformer`) [default: greedy].
    #[arg(long)]
    pub policy: Option<String>,
    /// Weights for --policy transformer: a folder written by `qloop train`, or a shipped model
    /// (qubit-fig2, qubit-fig4a, qubit-fig4b, cavity) [default: qubit-fig2]; for rnn and gru a
    /// folder written by `qloop train --policy rnn|gru` or a shipped model [default:
    /// cavity-rnn, cavity-gru]; for --policy decision-transformer the folder written by its
    /// training.
    #[arg(long)]
    pub weights: Option<String>,
    /// Controller id (its name on the wire) [default: the policy string].
    #[arg(long)]
    pub id: Option<String>,
    /// Standby: publish on the shadow key instead of driving the run.
    #[arg(long)]
    #[serde(default)]
    pub shadow: bool,
    /// Stop after this many episodes, >= 1 [default: serve until interrupted or idle].
    #[arg(long, allow_negative_numbers = true, value_parser = flags::whole::<u64>)]
    pub episodes: Option<u64>,
    /// Give up after this many seconds (> 0) without traffic from a simulator: an error when
    /// an episode was in progress, none was served yet, or fewer than --episodes were done,
    /// else a normal stop [default: 60].
    #[arg(long = "idle-s", allow_hyphen_values = true, value_parser = flags::finite)]
    pub idle_s: Option<f64>,
    /// Serve this many runs at once (1..=1024, a thread each), `<run>-0` .. `<run>-<N-1>`
    /// (as `qloop sim --runs N`), one policy instance per run [default: 1, the run `--run`
    /// itself].
    #[arg(long, allow_negative_numbers = true, value_parser = flags::whole::<usize>)]
    pub runs: Option<usize>,
    /// With --runs and the transformer: step each run's network on its own (no batching thread).
    #[arg(long = "no-batch")]
    #[serde(default)]
    pub no_batch: bool,
    /// Record this node's own traffic to an MCAP file (on SIGINT or SIGTERM the file is
    /// finished and the node exits 130 or 143; a killed node loses about its last second).
    #[arg(long)]
    pub record: Option<PathBuf>,
    /// Print one JSON summary on stdout when done.
    #[arg(long)]
    #[serde(default)]
    pub json: bool,
}

/// Entry point of `qloop control`.
pub fn run(args: ControlArgs) -> Result<()> {
    let args = merge_with_file(&args, args.config.as_deref())?;
    if let Some(n) = args.episodes {
        flags::at_least("episodes", n, 1)?;
    }
    let runs = args.runs.unwrap_or(1);
    crate::limits::runs(runs)?;
    let idle = Some(
        args.idle_s
            .map(|s| flags::seconds("idle-s", s, false))
            .transpose()?
            .unwrap_or(ControllerConfig::IDLE),
    );
    let policy_str = args.policy.clone().unwrap_or_else(|| "greedy".into());
    let policy = learning::policy_by_name(&policy_str, args.weights.as_deref())?;
    let id = args
        .id
        .clone()
        .unwrap_or_else(|| policy_str.replace(['/', '*', ' ', '$', '?', '#'], "_"));
    if !messages::keys::valid_chunk(&id) {
        bail!("controller id {id:?} must be one key chunk (no '/', '*', spaces)");
    }
    let cfg = ControllerConfig {
        keys: args.zenoh.keys()?,
        id: id.clone(),
        shadow: args.shadow,
        episodes: args.episodes,
        idle,
    };
    let session = args.zenoh.options_as(Role::Controller).open()?;
    let log = match &args.record {
        Some(p) => Some(
            McapLog::create(p)
                .with_context(|| format!("creating recording {}", p.display()))?
                .shared(),
        ),
        None => None,
    };
    // SIGINT / SIGTERM: finish the recording (summary, footer) and exit 130 / 143.
    if let Some(log) = &log {
        crate::interrupt::finish_on_signal(log.clone())?;
    }
    if runs > 1 {
        let base = cfg.keys.run().to_string();
        let cfgs: Vec<ControllerConfig> = (0..runs)
            .map(|i| {
                Ok(ControllerConfig {
                    keys: messages::keys::RunKeys::new(cfg.keys.prefix(), &format!("{base}-{i}"))?,
                    ..cfg.clone()
                })
            })
            .collect::<Result<_>>()?;
        let policies: Vec<Box<dyn policies::Policy>> = if policy_str == "transformer"
            && !args.no_batch
        {
            // One thread steps every run's transformer, batching the runs that step together.
            let net = learning::registry::load_transformer(args.weights.as_deref())?;
            let server = learning::BatchServer::start(net.net().clone())?;
            (0..runs)
                .map(|_| {
                    Box::new(net.clone().with_server(server.clone())) as Box<dyn policies::Policy>
                })
                .collect()
        } else {
            let mut policies = vec![policy];
            for _ in 1..runs {
                policies.push(learning::policy_by_name(
                    &policy_str,
                    args.weights.as_deref(),
                )?);
            }
            policies
        };
        tracing::info!(%id, policy = %policy_str, runs, "controller serving runs {base}-0..{base}-{}", runs - 1);
        let reports = controller_node::node::serve_runs(&session, &cfgs, policies, log.clone());
        if let Some(log) = log {
            log.finish()?;
        }
        let mut total = NodeReport::default();
        for (c, r) in cfgs.iter().zip(reports) {
            let r = r.with_context(|| format!("run {}", c.keys.run()))?;
            total.episodes += r.episodes;
            total.controls += r.controls;
            total.ignored += r.ignored;
            total.policy_errors += r.policy_errors;
        }
        if args.json {
            println!(
                "{}",
                serde_json::to_string(
                    &json!({"id": id, "runs": runs, "episodes": total.episodes, "controls": total.controls,
                    "ignored": total.ignored, "policy_errors": total.policy_errors})
                )?
            );
        } else {
            println!(
                "{id}: {runs} runs, {} episodes, {} controls, {} ignored measurements, {} policy errors",
                total.episodes, total.controls, total.ignored, total.policy_errors
            );
        }
        return Ok(());
    }
    tracing::info!(%id, policy = %policy_str, run = cfg.keys.run(), "controller serving");
    let report = serve(&session, &cfg, policy, log.clone());
    if let Some(log) = log {
        log.finish()?;
    }
    let report = report?;
    let mut compute = report.compute_ns.clone();
    compute.sort_unstable();
    let p50 = compute.get(compute.len() / 2).copied().unwrap_or(0);
    if args.json {
        println!(
            "{}",
            serde_json::to_string(
                &json!({"id": id, "episodes": report.episodes, "controls": report.controls,
                        "shadow_controls": report.shadow_controls, "ignored": report.ignored,
                        "refused": report.refused, "role_changes": report.role_changes,
                        "policy_errors": report.policy_errors, "compute_p50_ns": p50})
            )?
        );
    } else {
        println!(
            "{id}: {} episodes, {} controls, {} ignored measurements, {} policy errors, act p50 {p50} ns",
            report.episodes, report.controls, report.ignored, report.policy_errors
        );
    }
    Ok(())
}
