//! `qloop demo`, the main job: a simulator, controllers and a recorder as Zenoh peers on
//! loopback in one process; episodes of the paper's qubit example under each policy; a table,
//! an MCAP recording and a PNG plot under `runs/`.

use crate::args::EpisodeArgs;
use anyhow::{Context, Result};
use clap::Args;
use controller_node::node::{ControllerConfig, serve as serve_controller};
use learning::evaluation::plot::{Curve, curves_png};
use messages::keys::RunKeys;
use physics::Simulator;
use physics::ensemble::Accumulator;
use recordings::{CODE_VERSION, McapLog, Recorder};
use serde_json::json;
use sim_node::{ClockMode, EpisodeReport, SimConfig, serve as serve_sim};
use std::collections::BTreeMap;
use std::path::PathBuf;
use std::time::{Duration, Instant};
use transport::{ZenohOptions, free_loopback_port, loopback_endpoint};

/// Options of `qloop demo`.
#[derive(Args, Clone, Debug)]
pub struct DemoArgs {
    /// The episodes (model flags, --steps, --seed, ...): the paper's qubit example by default.
    #[command(flatten)]
    pub episode: EpisodeArgs,
    /// Policies to compare, comma-separated [default: transformer,greedy,paqs,random,zero; with
    /// --model-file greedy,greedy=lookahead,paqs,random,zero, less those that cannot serve it].
    #[arg(long, value_delimiter = ',')]
    pub policy: Vec<String>,
    /// Weights of the transformer: a folder written by `qloop train` or a shipped model
    /// [default: qubit-fig2, the shipped model of this scenario]; of rnn or gru: a folder
    /// written by `qloop train --policy rnn|gru`.
    #[arg(long)]
    pub weights: Option<String>,
    /// Folder for the recording and the plot.
    #[arg(long, default_value = "runs")]
    pub out: PathBuf,
    /// Print one JSON object on stdout instead of the table.
    #[arg(long)]
    pub json: bool,
}

/// One policy's results.
#[derive(Debug)]
pub struct PolicyResult {
    /// The policy string.
    pub policy: String,
    /// The simulator's per-episode reports.
    pub reports: Vec<EpisodeReport>,
}

/// The nearest-rank percentile, 0 for no values.
fn percentile(sorted: &[f64], p: f64) -> f64 {
    physics::stats::percentile(sorted, p).unwrap_or(0.0)
}

/// Policies built, in the order of their names.
type Built = Vec<Box<dyn policies::Policy>>;

/// The policies that can serve `spec` (a model file's, say): with the default list
/// (`defaults`), the others are left out with a note; a policy the user named that cannot
/// serve it is an error, before any node starts.
fn servable(
    names: Vec<String>,
    built: Vec<Box<dyn policies::Policy>>,
    spec: &physics::EpisodeSpec,
    defaults: bool,
) -> Result<(Vec<String>, Built)> {
    let (mut keep_names, mut keep) = (Vec::new(), Vec::new());
    for (name, mut policy) in names.into_iter().zip(built) {
        match policies::check_controls(policy.as_ref(), spec).and_then(|()| policy.reset(spec)) {
            Ok(()) => {
                keep_names.push(name);
                keep.push(policy);
            }
            Err(e) if defaults => eprintln!("note: {name} is left out: {e}"),
            Err(e) => anyhow::bail!("--policy {name}: {e}"),
        }
    }
    if keep.is_empty() {
        anyhow::bail!("none of the policies can serve these episodes");
    }
    Ok((keep_names, keep))
}

/// Runs the demo and returns each policy's reports (also used by tests).
pub fn run_demo(args: &DemoArgs, recording: Option<&std::path::Path>) -> Result<Vec<PolicyResult>> {
    let episodes = args.episode.episodes(200)?;
    // A model file's system is compared as `qloop eval --model-file` compares it.
    let policies = match (&episodes.file, args.policy.is_empty()) {
        (Some(_), true) => super::eval_file::FILE_COMPARED
            .iter()
            .map(|s| s.to_string())
            .collect(),
        _ => policies::registry::or_compared(&args.policy),
    };
    episodes.check_memory(policies.len() as u64, "qloop demo")?;
    let specs = episodes.specs();
    // Every policy is built (and its weights loaded) before any node starts.
    let built: Vec<Box<dyn policies::Policy>> = policies
        .iter()
        .map(|p| {
            let learned = matches!(
                p.parse::<policies::registry::PolicyName>(),
                Ok(policies::registry::PolicyName::Learned { .. })
            );
            let weights = if learned {
                args.weights.as_deref()
            } else {
                None
            };
            learning::policy_by_name(p, weights).map_err(anyhow::Error::from)
        })
        .collect::<Result<_>>()?;
    let (policies, built) = servable(policies, built, &specs[0], args.policy.is_empty())?;
    let port = free_loopback_port()?;
    let endpoint = loopback_endpoint(port);
    let sim_session = ZenohOptions::listening(&endpoint).open()?;
    let ctrl_session = ZenohOptions::connecting(&endpoint).open()?;
    let rec_session = ZenohOptions::connecting(&endpoint).open()?;
    let prefix = messages::keys::DEFAULT_PREFIX;
    let (recorder, log) = match recording {
        Some(path) => {
            let mut log =
                McapLog::create(path).with_context(|| format!("creating {}", path.display()))?;
            let mut meta = BTreeMap::new();
            meta.insert("code_version".to_string(), CODE_VERSION.to_string());
            meta.insert("job".to_string(), "qloop demo".to_string());
            meta.insert("seed".to_string(), specs[0].seed.to_string());
            meta.insert("episodes".to_string(), specs.len().to_string());
            meta.insert("policies".to_string(), policies.join(","));
            meta.insert("spec".to_string(), serde_json::to_string(&specs[0])?);
            log.metadata("qloop", meta)?;
            let log = log.shared();
            let rec = Recorder::start(
                &rec_session,
                &[format!("{prefix}/run/**"), format!("{prefix}/controller/*")],
                log.clone(),
            )?;
            (Some(rec), Some(log))
        }
        None => (None, None),
    };
    // Once the recorder's session answers a query, the simulator's session knows the
    // recorder's subscriptions.
    transport::wait_until_reachable(
        &sim_session,
        &rec_session,
        &format!("{prefix}/demo/recorder-ready"),
        Duration::from_secs(10),
    )?;
    let mut results = Vec::new();
    for (name, policy) in policies.iter().zip(built) {
        let run = format!("demo-{}", name.replace(['=', '.'], "_"));
        let keys = RunKeys::new(prefix, &run)?;
        let ccfg = ControllerConfig {
            keys: keys.clone(),
            id: name.clone(),
            episodes: Some(specs.len() as u64),
            idle: Some(Duration::from_secs(30)),
            ..ControllerConfig::default()
        };
        let session = ctrl_session.clone();
        let controller =
            std::thread::spawn(move || serve_controller(&session, &ccfg, policy, None));
        let scfg = SimConfig {
            keys,
            clock: ClockMode::Lockstep {
                timeout: Duration::from_secs(2),
            },
            start_timeout: Duration::from_secs(10),
            controller: Some(name.clone()),
            ..SimConfig::default()
        };
        let reports = serve_sim(&sim_session, &scfg, &specs, None);
        let served = controller
            .join()
            .map_err(|_| anyhow::anyhow!("controller thread panicked"))??;
        let reports = reports?;
        tracing::info!(policy = %name, episodes = served.episodes, "policy done");
        results.push(PolicyResult {
            policy: name.clone(),
            reports,
        });
    }
    if let (Some(rec), Some(log)) = (recorder, log) {
        // Let the last messages reach the recorder before closing the file.
        std::thread::sleep(Duration::from_millis(200));
        rec.stop()?;
        log.finish()?;
    }
    Ok(results)
}

/// Entry point of `qloop demo`.
pub fn run(args: DemoArgs) -> Result<()> {
    let start = Instant::now();
    let episodes = args.episode.episodes(200)?;
    let policies = policies::registry::or_compared(&args.policy).len() as u64;
    episodes.check_memory(policies, "qloop demo")?;
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    let mcap = args.out.join("demo.mcap");
    let png = args.out.join("demo-fidelity.png");
    let results = run_demo(&args, Some(&mcap))?;
    let dt = episodes.first.dt;
    let f0 = Simulator::new(episodes.first.clone())?.truth().fidelity;
    let mut curves = Vec::new();
    let mut rows = Vec::new();
    for r in &results {
        let steps = r.reports[0].fidelity.len();
        // Per-step statistics over episodes with the ensemble accumulator; the curve's last
        // point is the final fidelity of each episode.
        let mut acc = Accumulator::new(steps);
        for e in &r.reports {
            acc.add(&e.fidelity);
        }
        let (mean, sem): (Vec<f64>, Vec<f64>) = (
            std::iter::once(f0).chain(acc.mean()).collect(),
            std::iter::once(0.0).chain(acc.sem()).collect(),
        );
        let (fm, fs) = (mean[steps], sem[steps]);
        curves.push(Curve {
            name: r.policy.clone(),
            t: (0..=steps).map(|k| k as f64 * dt).collect(),
            mean,
            sem,
        });
        let mut lat: Vec<f64> = Vec::new();
        let (mut lat_sum, mut lat_n) = (0.0, 0u64);
        for e in &r.reports {
            lat_sum += e.stats.latency_mean_us * e.stats.samples as f64;
            lat_n += e.stats.samples as u64;
            lat.push(e.stats.latency_p99_us);
        }
        lat.sort_by(f64::total_cmp);
        let missing: u32 = r.reports.iter().map(|e| e.outcome.missing).sum();
        let rejected: u32 = r.reports.iter().map(|e| e.outcome.rejected).sum();
        rows.push((
            r.policy.clone(),
            fm,
            fs,
            lat_sum / lat_n.max(1) as f64,
            percentile(&lat, 0.5),
            missing,
            rejected,
        ));
    }
    curves_png(
        &png,
        &format!(
            "{}: mean fidelity to the {}, {} episodes per policy",
            episodes.first.model.name(),
            if episodes.first.target_follows_drift {
                "moving reference"
            } else {
                "target"
            },
            episodes.count
        ),
        if episodes.file.is_some() {
            "t (the model's time unit)"
        } else {
            "t (1/kappa)"
        },
        "fidelity",
        &curves,
    )?;
    let seconds = start.elapsed().as_secs_f64();
    if args.json {
        let v = json!({
            "episodes": episodes.count,
            "seed": episodes.first.seed,
            "policies": rows.iter().map(|(p, fm, fs, lm, l99, miss, rej)| json!({"policy": p, "final_fidelity": {"mean": fm, "sem": fs},
                "latency_us": {"mean": lm, "p99_median_over_episodes": l99}, "missing": miss, "rejected": rej})).collect::<Vec<_>>(),
            "recording": mcap.display().to_string(),
            "plot": png.display().to_string(),
            "seconds": seconds,
        });
        println!("{}", serde_json::to_string(&v)?);
        return Ok(());
    }
    println!(
        "qloop demo: {} episodes x {} steps per policy (dt = {dt}), seed {}, simulator and controllers over Zenoh on loopback (lockstep)",
        episodes.count, episodes.first.steps, episodes.first.seed
    );
    println!(
        "\n{:<12} {:>22} {:>16} {:>16} {:>8} {:>9}",
        "policy", "final fidelity", "loop mean [us]", "loop p99 [us]", "missing", "rejected"
    );
    for (p, fm, fs, lm, l99, miss, rej) in &rows {
        println!(
            "{p:<12} {:>13.4} ± {:<6.4} {lm:>16.1} {l99:>16.1} {miss:>8} {rej:>9}",
            fm, fs
        );
    }
    println!(
        "\nloop p99: the median over episodes of each episode's p99 round trip (measurement published -> control received)"
    );
    println!(
        "recording: {}   plot: {}   ({seconds:.1} s)",
        mcap.display(),
        png.display()
    );
    Ok(())
}
