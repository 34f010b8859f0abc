//! `qloop dataset`: teacher trajectories on the qubit, the qubit + cavity model or a model
//! file's system (its first subsystem a qubit) for training (safetensors shards + JSON); with `--driver` a trained
//! policy drives the episodes and the teacher labels them (DAgger data, [`learning::dataset`]).

use crate::args::{ModelArgs, flag_error, parse_bloch};
use crate::{flags, footprint};
use anyhow::{Context, Result, bail};
use clap::Args;
use learning::dataset::{CavityMode, Driver};
use learning::{Bins, DatasetConfig, dataset};
use physics::model_file::ModelFile;
use physics::{MAX_STEPS, presets};
use physics::{ModelSpec, TargetSpec};
use policies::{Draw, ExploreConfig, PolicyConfig};
use serde_json::json;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Instant;

/// Options of `qloop dataset`.
#[derive(Args, Clone, Debug)]
pub struct DatasetArgs {
    /// Output folder (metadata.json + shard-*.safetensors).
    #[arg(long, short)]
    pub out: PathBuf,
    /// Model and parameters: `--model qubit` or `qubit-cavity` (the qubit coupled to a damped
    /// cavity mode that starts in vacuum; the record is the cavity output's), with the model
    /// flags of every command (`--eta`, `--eps`, `--kappa`; `--omega`, `--g`, `--d`); or
    /// `--model-file F` (with `--param`): a system whose first subsystem is a qubit (the
    /// rest starts in its first basis state, a mode's vacuum), any number of record channels
    /// and controls, its episode's dt, steps, bounds and target the defaults.
    #[command(flatten)]
    pub model: ModelArgs,
    /// Teacher policy: greedy (maximises the qubit's reduced fidelity), greedy=joint (the
    /// overlap with target (x) vacuum, qubit-cavity only), paqs (qubit only), optimal or
    /// optimal=final (the dynamic-programming optimum, qubit only), or any other `qloop
    /// control` analytic policy.
    #[arg(long, default_value = "greedy")]
    pub teacher: String,
    /// Policy that drives the episodes while the teacher labels every step (DAgger): a
    /// trained network (transformer, gru, rnn, with an optional =mean readout) or any
    /// `qloop control` policy. The data then cover the states the driver visits; train on
    /// them together with teacher-driven data (`qloop train --data A --data B`, record only
    /// for the transformer) [default: the teacher drives].
    #[arg(long)]
    pub driver: Option<String>,
    /// Weights of the driver (a checkpoint folder from `qloop train`, or a shipped model's
    /// name) [default: the shipped ones for the system: on qubit-cavity `cavity`,
    /// `cavity-gru`, `cavity-rnn`].
    #[arg(long = "driver-weights")]
    pub driver_weights: Option<PathBuf>,
    /// Exploration, a probability in [0, 1]: at each decision of the driver (the teacher
    /// where there is none) a random control (`--explore-draw`) replaces its choice with this
    /// probability, while the teacher labels every step. Data for networks that read
    /// their own controls, which on the teacher's own episodes learn to copy the last control
    /// (train on them alone, or with other driven data).
    #[arg(long, allow_hyphen_values = true, value_parser = flags::finite)]
    pub explore: Option<f64>,
    /// Decisions of the exploration: once per this many intervals, held in between, >= 1;
    /// the stride of the network to be trained (`qloop train --stride`) and the teacher's
    /// `hold:S` [default: the teacher's hold, else 1].
    #[arg(long = "explore-every", allow_negative_numbers = true, value_parser = flags::whole::<usize>)]
    pub explore_every: Option<usize>,
    /// What an exploring decision applies: uniform (over the bounds) or bounds (one of the two,
    /// the controls of a bang-bang teacher such as greedy on the cavity).
    #[arg(long = "explore-draw", value_enum, default_value = "uniform")]
    pub explore_draw: ExploreDraw,
    /// Number of trajectories, >= 1 (all held in memory until written: about 32 bytes per
    /// trajectory step).
    #[arg(long, default_value_t = 1000, allow_negative_numbers = true, value_parser = flags::whole::<usize>)]
    pub trajectories: usize,
    /// Steps per trajectory, 1..=4294967295 [default: qubit 100, qubit-cavity 2000].
    #[arg(long, allow_negative_numbers = true, value_parser = flags::whole::<usize>)]
    pub steps: Option<usize>,
    /// Time step, > 0 [default: 0.03; a model file's episode.dt].
    #[arg(long, allow_hyphen_values = true, value_parser = flags::finite)]
    pub dt: Option<f64>,
    /// Control bound L > 0 (controls in [-L, L]; on a model file every control's) [default: 4;
    /// a model file's bounds, which must then be symmetric].
    #[arg(long = "lambda-max", allow_hyphen_values = true, value_parser = flags::finite)]
    pub lambda_max: Option<f64>,
    /// Number of control bins over [-L, L], >= 2 (per control).
    #[arg(long, default_value_t = 51, allow_negative_numbers = true, value_parser = flags::whole::<usize>)]
    pub bins: usize,
    /// Fraction of mixed initial states in [0, 1] (the rest are pure, uniform on the Bloch
    /// sphere).
    #[arg(long = "mixed-fraction", default_value_t = 0.5, allow_hyphen_values = true, value_parser = flags::finite)]
    pub mixed_fraction: f64,
    /// Target state as a unit Bloch vector `x,y,z` [default: 0,1,0, i.e. (|0> + i|1>)/sqrt2;
    /// a model file's target].
    #[arg(long, allow_hyphen_values = true)]
    pub target: Option<String>,
    /// Seed.
    #[arg(long, default_value_t = 0, allow_negative_numbers = true, value_parser = flags::whole::<u64>)]
    pub seed: u64,
    /// Step every trajectory alone: the bare qubit under the greedy teacher otherwise runs in
    /// blocks of 16 trajectories side by side (with its filter batched too where it assumes
    /// another bias, greedy=eps:E), which gives the same data bit for bit, faster.
    #[arg(long = "one-by-one")]
    pub one_by_one: bool,
    /// Print one JSON summary on stdout.
    #[arg(long)]
    pub json: bool,
}

/// Checks every number of `cfg` (from the flags) with the flag's name, and that the data fit
/// in memory, before anything is generated.
fn check(cfg: &DatasetConfig) -> Result<()> {
    let steps = cfg.steps as u64;
    flags::at_least("trajectories", cfg.trajectories as u64, 1)?;
    flags::count(
        "steps",
        steps,
        1,
        MAX_STEPS as u64,
        "an episode's steps are a uint32 on the wire",
    )?;
    flags::positive("dt", cfg.dt)?;
    flags::float(
        "dt",
        cfg.dt,
        (cfg.dt * cfg.steps as f64).is_finite(),
        "the duration steps x dt must be finite",
    )?;
    cfg.model().validate().map_err(flag_error)?;
    flags::positive("lambda-max", cfg.lambda_max)?;
    flags::count(
        "bins",
        cfg.bins.count as u64,
        2,
        u64::from(u32::MAX),
        "bins are stored as uint32",
    )?;
    flags::float(
        "mixed-fraction",
        cfg.mixed_fraction,
        (0.0..=1.0).contains(&cfg.mixed_fraction),
        "must lie in [0, 1]",
    )?;
    let t = cfg.target;
    let norm = (t[0] * t[0] + t[1] * t[1] + t[2] * t[2]).sqrt();
    if (norm - 1.0).abs() > 1e-6 {
        bail!(
            "invalid value {t:?} for --target: a pure target needs a unit Bloch vector, this one has length {norm}"
        );
    }
    crate::limits::check_memory(
        footprint::dataset(cfg.trajectories as u128, steps.into()),
        &format!(
            "qloop dataset of {} trajectories x {steps} steps",
            cfg.trajectories
        ),
        "--trajectories or --steps",
    )
}

/// The exploration of `--explore` and `--explore-every`, checked.
fn explore(args: &DatasetArgs, teacher: &PolicyConfig) -> Result<Option<ExploreConfig>> {
    let Some(probability) = args.explore else {
        if args.explore_every.is_some() {
            bail!("--explore-every needs --explore");
        }
        if args.explore_draw != ExploreDraw::Uniform {
            bail!("--explore-draw needs --explore");
        }
        return Ok(None);
    };
    flags::float(
        "explore",
        probability,
        (0.0..=1.0).contains(&probability),
        "a probability lies in [0, 1]",
    )?;
    let hold = match teacher {
        PolicyConfig::Greedy(g) => g.hold,
        _ => 1,
    };
    let every = args.explore_every.unwrap_or(hold);
    flags::at_least("explore-every", every as u64, 1)?;
    let draw = match args.explore_draw {
        ExploreDraw::Uniform => Draw::Uniform,
        ExploreDraw::Bounds => Draw::Bounds,
    };
    Ok(Some(ExploreConfig {
        probability,
        every,
        draw,
    }))
}

/// What a model file gives a dataset: its episode's step, length, symmetric control bounds
/// (one per control) and Bloch target.
struct FileDefaults {
    dt: f64,
    steps: usize,
    bounds: Vec<f64>,
    target: [f64; 3],
    follows_drift: bool,
}

impl FileDefaults {
    /// The defaults of `file`, if there is one; a file whose episode cannot make a dataset
    /// for the networks is refused with the reason (asymmetric bounds unless `--lambda-max`
    /// replaces them, `bound_given`).
    fn of(file: Option<&ModelFile>, bound_given: bool) -> Result<Option<Self>> {
        let Some(f) = file else {
            return Ok(None);
        };
        let spec = f.episode().context("--model-file")?;
        let model = spec.model.build()?;
        if !model.has_qubit() {
            bail!(
                "--model-file: the networks' initial-state token is a qubit's state; {}'s first subsystem is not a qubit",
                model.name()
            );
        }
        for (k, axis) in spec.axes().enumerate() {
            if axis.min != -axis.max && !bound_given {
                bail!(
                    "--model-file: the networks' bins cover [-L, L]; the file's control {} lies in [{}, {}] (give --lambda-max)",
                    k + 1,
                    axis.min,
                    axis.max
                );
            }
        }
        let TargetSpec::Bloch(target) = spec.target else {
            bail!("--model-file: the networks are trained for a qubit's Bloch-vector target");
        };
        Ok(Some(Self {
            dt: spec.dt,
            steps: spec.steps,
            bounds: spec.axes().map(|a| a.max).collect(),
            target,
            follows_drift: spec.target_follows_drift,
        }))
    }
}

/// `--explore-draw`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum ExploreDraw {
    /// Uniform over the bounds.
    Uniform,
    /// One of the two bounds.
    Bounds,
}

/// Entry point of `qloop dataset`.
pub fn run(args: DatasetArgs) -> Result<()> {
    let teacher: PolicyConfig = args.teacher.parse()?;
    if args.model.channel.phi.is_some() {
        bail!("--phi: qloop dataset records the x quadrature only (phi = 0)");
    }
    // (eta, eps, kappa) of the measured channel, and the cavity mode if there is one.
    let (spec, file) = args.model.spec_and_file(1)?;
    let (params, cavity) = match spec {
        ModelSpec::Qubit(p) => {
            if matches!(teacher, PolicyConfig::Greedy(ref g) if !g.reduced) {
                bail!("--teacher greedy=joint needs --model qubit-cavity");
            }
            ((p.eta, p.eps, p.kappa), None)
        }
        ModelSpec::QubitCavity(p) => {
            if matches!(teacher, PolicyConfig::Paqs(_)) {
                bail!("PaQS is derived for a bare qubit; use --teacher greedy or greedy=joint");
            }
            let mode = CavityMode {
                omega: p.omega,
                g: p.g,
                d: p.d,
            };
            ((p.eta, p.eps, p.kappa), Some(mode))
        }
        // A model file's system: its operators, with its episode's defaults below.
        ModelSpec::Custom(_) => ((0.0, 0.0, 0.0), None),
        ModelSpec::Ising(_) => {
            bail!(
                "unknown --model \"ising\" for qloop dataset (expected qubit or qubit-cavity; the chain's decision transformer makes its own data: qloop train --policy decision-transformer)"
            )
        }
    };
    let from_file = FileDefaults::of(file.as_ref(), args.lambda_max.is_some())?;
    let default_steps = match (&from_file, &cavity) {
        (Some(f), _) => f.steps,
        (None, Some(_)) => presets::CAVITY_STEPS,
        (None, None) => presets::QUBIT_STEPS,
    };
    let lambda_max = args
        .lambda_max
        .or(from_file.as_ref().and_then(|f| f.bounds.first().copied()))
        .unwrap_or(presets::QUBIT_LAMBDA_MAX);
    // The extra controls' bounds: --lambda-max for every control, else the file's.
    let more_bounds: Vec<f64> = from_file.as_ref().map_or_else(Vec::new, |f| {
        f.bounds
            .iter()
            .skip(1)
            .map(|&b| args.lambda_max.unwrap_or(b))
            .collect()
    });
    if let Some(b) = more_bounds.iter().find(|&&b| b <= 0.0 || !b.is_finite()) {
        bail!(
            "--model-file: every control needs a positive bound L for its bins on [-L, L], one has {b} (give --lambda-max)"
        );
    }
    let target = match (&args.target, &from_file) {
        (Some(t), _) => parse_bloch(t).context("--target")?,
        (None, Some(f)) => f.target,
        (None, None) => DatasetConfig::default().target,
    };
    let cfg = DatasetConfig {
        teacher,
        eta: params.0,
        eps: params.1,
        kappa: params.2,
        cavity,
        dt: args
            .dt
            .or(from_file.as_ref().map(|f| f.dt))
            .unwrap_or(presets::QUBIT_DT),
        steps: args.steps.unwrap_or(default_steps),
        lambda_max,
        trajectories: args.trajectories,
        mixed_fraction: args.mixed_fraction,
        seed: args.seed,
        target,
        bins: Bins {
            count: args.bins,
            min: -lambda_max,
            max: lambda_max,
        },
        custom: file.as_ref().map(|f| Arc::new(f.spec.clone())),
        target_follows_drift: from_file.as_ref().is_some_and(|f| f.follows_drift),
        more_bins: more_bounds
            .iter()
            .map(|&l| Bins {
                count: args.bins,
                min: -l,
                max: l,
            })
            .collect(),
        ..DatasetConfig::default()
    };
    check(&cfg)?;
    if args.driver_weights.is_some() && args.driver.is_none() {
        bail!("--driver-weights needs --driver");
    }
    let weights = match (&args.driver_weights, &args.driver) {
        (Some(p), _) => Some(p.display().to_string()),
        (None, Some(name)) if cfg.cavity.is_some() => {
            learning::registry::shipped_weights(name, "cavity")
        }
        _ => None,
    };
    let driver = match &args.driver {
        None => None,
        Some(name) => Some(
            learning::policy_factory(name, weights.as_deref())
                .with_context(|| format!("loading the driver {name:?}"))?,
        ),
    };
    let explore = explore(&args, &cfg.teacher)?;
    let cfg = DatasetConfig {
        driver: args.driver.clone().map(|policy| Driver { policy, weights }),
        explore,
        ..cfg
    };
    let start = Instant::now();
    let data = if args.one_by_one {
        dataset::generate_one_by_one(&cfg, driver.as_deref(), !args.json)?
    } else {
        dataset::generate_driven(&cfg, driver.as_deref(), !args.json)?
    };
    let generated = start.elapsed().as_secs_f64();
    data.save(&args.out)
        .with_context(|| format!("writing {}", args.out.display()))?;
    let fidelity = data.mean_final_fidelity();
    let explored = cfg
        .explore
        .map(|e| format!(" exploring {} per {} steps", e.probability, e.every))
        .unwrap_or_default();
    let who = match &args.driver {
        None if explored.is_empty() => format!("{} teacher", args.teacher),
        None => format!("{} teacher{explored}, labels by it", args.teacher),
        Some(d) => format!(
            "driver {d}{explored}, labels by the {} teacher",
            args.teacher
        ),
    };
    if args.json {
        println!(
            "{}",
            serde_json::to_string(
                &json!({"out": args.out.display().to_string(), "trajectories": data.len(), "steps": data.steps,
                "driver": args.driver, "mean_final_fidelity": fidelity, "seconds": generated})
            )?
        );
    } else {
        println!(
            "{} trajectories x {} steps ({who}, mean final fidelity {fidelity:.4}) in {generated:.1} s -> {}",
            data.len(),
            data.steps,
            args.out.display()
        );
    }
    Ok(())
}
