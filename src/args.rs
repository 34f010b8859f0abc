//! Argument groups shared by the subcommands (zenoh examples' `CommonArgs` pattern): the
//! model and its parameters ([`model`]), the trajectories and episodes of a model, and the
//! Zenoh session and keys.

use crate::flags;
pub use crate::flags::parse_bloch;
use anyhow::{Context, Result};
use clap::Args;
use messages::keys::RunKeys;
use physics::episode::ControlAxis;
use physics::model_file::ModelFile;
use physics::{EpisodeSpec, MAX_STEPS, ModelSpec, Scheme, StateData, TargetSpec, presets};
use serde::{Deserialize, Serialize};
use std::path::PathBuf;
use transport::{DEFAULT_ENDPOINT, Mode, Role, Secure, ZenohOptions};

mod model;
pub use model::{
    CavityArgs, ChannelArgs, CouplingArgs, IsingArgs, ModelArgs, ModelKind, QubitArgs, flag_error,
    parse_norm,
};

/// Where a node goes when given no endpoint: the simulator listens on the default endpoint,
/// everything else connects to it.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum DefaultEndpoint {
    /// Listen on [`DEFAULT_ENDPOINT`].
    Listen,
    /// Connect to [`DEFAULT_ENDPOINT`].
    Connect,
}

/// Zenoh session options shared by every networked command.
#[derive(Args, Clone, Debug, Default, Serialize, Deserialize)]
pub struct SessionArgs {
    /// Zenoh mode: peer, client or router [default: peer for the simulator and play, which
    /// listen; client for every node that connects, so that the simulator's session routes
    /// between them; the mode of --zenoh-config when given].
    #[arg(long)]
    pub mode: Option<Mode>,
    /// Endpoint to listen on, e.g. tcp/0.0.0.0:7447 (repeatable) [default for the simulator and
    /// play: tcp/127.0.0.1:7447 when no endpoint or config is given].
    #[arg(long)]
    #[serde(default)]
    pub listen: Vec<String>,
    /// Endpoint to connect to, e.g. tcp/192.0.2.10:7447 or a router (repeatable) [default for
    /// controllers and recorders: tcp/127.0.0.1:7447 when no endpoint or config is given].
    #[arg(long)]
    #[serde(default)]
    pub connect: Vec<String>,
    /// Zenoh JSON5 config file (applied first; the flags above override it).
    #[arg(long = "zenoh-config")]
    pub zenoh_config: Option<PathBuf>,
    /// Enable multicast scouting (off by default).
    #[arg(long)]
    #[serde(default)]
    pub multicast: bool,
    /// Mutual TLS with access control at the hub: this node's shipped configuration
    /// (config/secure/) with the certificates of DIR, made by `qloop certs --out DIR`; nodes
    /// then listen on or connect to tls/127.0.0.1:7447 unless told otherwise.
    #[arg(long, value_name = "DIR", conflicts_with = "zenoh_config")]
    pub secure: Option<PathBuf>,
}

impl SessionArgs {
    /// The session options, with the default endpoint when none is configured.
    pub fn options(&self, default: DefaultEndpoint) -> ZenohOptions {
        let connects = default == DefaultEndpoint::Connect
            && self.zenoh_config.is_none()
            && self.listen.is_empty();
        let mut o = ZenohOptions {
            mode: self.mode.or(connects.then_some(Mode::Client)),
            listen: self.listen.clone(),
            connect: self.connect.clone(),
            config: self.zenoh_config.clone(),
            multicast: self.multicast,
            secure: None,
        };
        if o.listen.is_empty()
            && o.connect.is_empty()
            && o.config.is_none()
            && self.secure.is_none()
        {
            match default {
                DefaultEndpoint::Listen => o.listen.push(DEFAULT_ENDPOINT.into()),
                DefaultEndpoint::Connect => o.connect.push(DEFAULT_ENDPOINT.into()),
            }
        }
        o
    }

    /// The session options of a node in `role` (the simulator and the router listen by
    /// default, the others connect), with its secure configuration under `--secure DIR`.
    pub fn options_as(&self, role: Role) -> ZenohOptions {
        let default = if role.serves() {
            DefaultEndpoint::Listen
        } else {
            DefaultEndpoint::Connect
        };
        let mut o = self.options(default);
        o.secure = self.secure.clone().map(|dir| Secure { dir, role });
        o
    }
}

/// Zenoh session and key options shared by the commands that take part in a run.
#[derive(Args, Clone, Debug, Default, Serialize, Deserialize)]
pub struct ZenohArgs {
    /// The session.
    #[command(flatten)]
    #[serde(flatten)]
    pub session: SessionArgs,
    /// Key prefix of every message [default: qloop].
    #[arg(long)]
    pub prefix: Option<String>,
    /// Run id: the key chunk that separates concurrent runs [default: r0].
    #[arg(long)]
    pub run: Option<String>,
}

impl ZenohArgs {
    /// The session options, with the default endpoint when none is configured.
    pub fn options(&self, default: DefaultEndpoint) -> ZenohOptions {
        self.session.options(default)
    }

    /// The session options of a node in `role` (see [`SessionArgs::options_as`]).
    pub fn options_as(&self, role: Role) -> ZenohOptions {
        self.session.options_as(role)
    }

    /// The run's keys.
    pub fn keys(&self) -> Result<RunKeys> {
        Ok(RunKeys::new(
            self.prefix
                .as_deref()
                .unwrap_or(messages::keys::DEFAULT_PREFIX),
            self.run.as_deref().unwrap_or(messages::keys::DEFAULT_RUN),
        )?)
    }
}

/// The trajectories of a model: the model, steps, time step, seed, integrator, initial state
/// and target. One group for every command that integrates a model (`sim`, `demo`, `ensemble`
/// and the others that take [`EpisodeArgs`]), so each flag and its help are written once.
#[derive(Args, Clone, Debug, Default, Serialize, Deserialize)]
pub struct TrajectoryArgs {
    /// Model and parameters.
    #[command(flatten)]
    #[serde(flatten)]
    pub model: ModelArgs,
    /// Steps per trajectory (episode), >= 1; an episode served over the network at most
    /// 4294967295 [default: 100; ising 2000, i.e. the paper's g T = 5.56].
    #[arg(long, allow_negative_numbers = true, value_parser = flags::whole::<usize>)]
    pub steps: Option<usize>,
    /// Time step, > 0 [default: 0.03; ising T/steps].
    #[arg(long, allow_hyphen_values = true, value_parser = flags::finite)]
    pub dt: Option<f64>,
    /// Seed of the noise (trajectory or episode k uses ChaCha8 stream k) [default: 0].
    #[arg(long, allow_negative_numbers = true, value_parser = flags::whole::<u64>)]
    pub seed: Option<u64>,
    /// Integrator of the true state: euler, rouchon, sse (pure states, eta = 1) or sse-split
    /// (the sse with an exact unitary and measurement map, for the chain's diagonal measurement;
    /// far fewer steps for the same error) [default: rouchon; ising sse at eta = 1].
    #[arg(long)]
    pub scheme: Option<Scheme>,
    /// Initial state: qubit Bloch vector x,y,z (cavity in vacuum; every spin of a chain) or
    /// ground [default: the paper's sqrt(7/12)|0> + sqrt(5/12)|1>; ising ground of H(lambda_0)].
    #[arg(long, allow_hyphen_values = true)]
    pub init: Option<String>,
    /// Fidelity target: unit Bloch vector x,y,z or ground (ising: of H(lambda_T)) [default:
    /// 0,1,0; ising ground].
    #[arg(long, allow_hyphen_values = true)]
    pub target: Option<String>,
}

/// The episodes a simulator serves: the trajectories ([`TrajectoryArgs`], whose fields read
/// through this struct), their number and the control bounds.
#[derive(Args, Clone, Debug, Default, Serialize, Deserialize)]
pub struct EpisodeArgs {
    /// Model, steps, time step, seed, integrator and states.
    #[command(flatten)]
    #[serde(flatten)]
    pub trajectory: TrajectoryArgs,
    /// Number of episodes, 1..=4294967295 (episode k uses noise stream k of the seed).
    #[arg(long, allow_negative_numbers = true, value_parser = flags::whole::<u64>)]
    pub episodes: Option<u64>,
    /// Control bound L >= 0: controls lie in [-L, L] (every control, of a model file with
    /// several) [default: 4, the paper's code; ising max(|lambda_0|, |lambda_T|) + 6; a model
    /// file's min and max].
    #[arg(long = "lambda-max", allow_hyphen_values = true, value_parser = flags::finite)]
    pub lambda_max: Option<f64>,
    /// Control held over the first interval, within the bounds (every control, of a model
    /// file with several) [default: 0; ising lambda_0; a model file's initial].
    #[arg(long = "initial-control", allow_hyphen_values = true, value_parser = flags::finite)]
    pub initial_control: Option<f64>,
    /// Loop delay K in intervals, 0..=1048576: control k, computed from the record up to
    /// interval k, is held over interval k + 1 + K (intervals 0..=K hold the initial control);
    /// carried in the spec, so filters, replay and resim know it [default: 0].
    #[arg(long = "delay-steps", allow_negative_numbers = true, value_parser = flags::whole::<usize>)]
    pub delay_steps: Option<usize>,
    /// Bandwidth B of the simulated detector, >= 0 (an angular rate in the model's units): the
    /// published record is the true one through a one-pole low-pass, y_k = a y_(k-1) + (1 - a)
    /// dr_k with a = exp(-B dt); carried in the spec, so filters undo it [default: 0, an ideal
    /// detector].
    #[arg(long = "bandwidth", allow_hyphen_values = true, value_parser = flags::finite)]
    pub bandwidth: Option<f64>,
}

impl std::ops::Deref for EpisodeArgs {
    type Target = TrajectoryArgs;

    fn deref(&self) -> &TrajectoryArgs {
        &self.trajectory
    }
}

/// Steps and time step of a model's runs: the given values, else a model file's, else 100
/// steps of 0.03 (the paper's code), or for the chain 2000 steps over its duration `T`.
pub fn steps_and_dt(
    spec: &ModelSpec,
    file: Option<&ModelFile>,
    steps: Option<usize>,
    dt: Option<f64>,
) -> (usize, f64) {
    if let Some(f) = file {
        return (
            steps.or(f.steps).unwrap_or(presets::QUBIT_STEPS),
            dt.or(f.dt).unwrap_or(presets::QUBIT_DT),
        );
    }
    match spec {
        ModelSpec::Ising(p) => {
            let steps = steps.unwrap_or(presets::ISING_TABLE2.steps);
            (steps, dt.unwrap_or(p.duration / steps as f64))
        }
        _ => (
            steps.unwrap_or(presets::QUBIT_STEPS),
            dt.unwrap_or(presets::QUBIT_DT),
        ),
    }
}

/// The default scheme of a model: a model file's, SSE for a chain at unit efficiency, else
/// Rouchon.
pub fn default_scheme(spec: &ModelSpec, file: Option<&ModelFile>) -> Scheme {
    if let Some(s) = file.and_then(|f| f.scheme) {
        return s;
    }
    match spec {
        ModelSpec::Ising(p) if p.eta == 1.0 => Scheme::Sse,
        _ => Scheme::Rouchon,
    }
}

/// The episodes of [`EpisodeArgs`]: episode 0's spec (the others differ only in their
/// index, i.e. their noise stream) and how many there are, every flag checked.
#[derive(Clone, Debug)]
pub struct Episodes {
    /// Episode 0.
    pub first: EpisodeSpec,
    /// Number of episodes.
    pub count: u64,
    /// Record channels of the model (numbers per measurement).
    pub channels: usize,
    /// The model file the episodes come from, under `--model-file` (read once, here).
    pub file: Option<ModelFile>,
}

impl Episodes {
    /// Every episode's spec.
    pub fn specs(&self) -> Vec<EpisodeSpec> {
        (0..self.count)
            .map(|episode| EpisodeSpec {
                episode,
                ..self.first.clone()
            })
            .collect()
    }

    /// The memory `runs` simulators (or demo policies) serving these episodes keep: the
    /// specs (one more copy per run when there are several) and, per run, a report of
    /// every episode and the history of the one in progress.
    pub fn memory(&self, runs: u64) -> u128 {
        use crate::footprint;
        let spec_copies = if runs > 1 { runs + 1 } else { 1 };
        let per_run = footprint::episode_reports(&self.first, self.channels, self.count)
            .saturating_add(footprint::history(&self.first, self.channels));
        footprint::specs(&self.first, self.count)
            .saturating_mul(u128::from(spec_copies))
            .saturating_add(per_run.saturating_mul(u128::from(runs)))
    }

    /// Refuses episodes whose [`Episodes::memory`] for `runs` exceeds the machine's.
    pub fn check_memory(&self, runs: u64, what: &str) -> Result<()> {
        crate::limits::check_memory(
            self.memory(runs),
            &format!(
                "{what}: {} episode(s) x {} steps{}",
                self.count,
                self.first.steps,
                if runs > 1 {
                    format!(" x {runs} runs")
                } else {
                    String::new()
                }
            ),
            "--episodes or --steps",
        )
    }
}

/// Why step and episode counts stop at `u32::MAX`.
const UINT32_WIRE: &str = "the protocol carries it as a uint32";

impl EpisodeArgs {
    /// The episodes, `default_episodes` of them unless `--episodes` says otherwise; every
    /// number is checked (an error names the flag) before anything is built.
    pub fn episodes(&self, default_episodes: u64) -> Result<Episodes> {
        let count = self.episodes.unwrap_or(default_episodes);
        flags::count("episodes", count, 1, u64::from(u32::MAX), UINT32_WIRE)?;
        let (model_spec, file) = self.model.spec_and_file(self.model.single_n()?)?;
        let (steps, dt) = steps_and_dt(&model_spec, file.as_ref(), self.steps, self.dt);
        flags::count("steps", steps as u64, 1, MAX_STEPS as u64, UINT32_WIRE)?;
        flags::positive("dt", dt)?;
        flags::float(
            "dt",
            dt,
            (dt * steps as f64).is_finite(),
            "the episode's duration steps x dt must be finite",
        )?;
        let model = model_spec.build()?;
        let scheme = self
            .scheme
            .unwrap_or(default_scheme(&model_spec, file.as_ref()));
        // The chain's protocol runs from lambda_0 to lambda_T: its default bound covers both
        // with the decision transformer's margin, and interval 0 holds lambda_0.
        // A model file gives its own bounds and first control.
        let (default_bounds, default_initial) = match (&file, &model_spec) {
            (Some(f), _) => (
                (f.controls[0].min, f.controls[0].max),
                f.controls[0].initial_or_default(),
            ),
            (None, ModelSpec::Ising(p)) => {
                let l = p.lambda_0.abs().max(p.lambda_t.abs())
                    + learning::refine::IsingTask::default().margin;
                ((-l, l), p.lambda_0)
            }
            _ => ((-4.0, 4.0), 0.0),
        };
        if let Some(l) = self.lambda_max {
            flags::non_negative("lambda-max", l)?;
        }
        let (lambda_min, lambda_max) = self.lambda_max.map_or(default_bounds, |l| (-l, l));
        let initial_control = self.initial_control.unwrap_or(default_initial);
        flags::float(
            "initial-control",
            initial_control,
            (lambda_min..=lambda_max).contains(&initial_control),
            &format!(
                "must lie within the control bounds [{lambda_min}, {lambda_max}] (--lambda-max, or the model file's)"
            ),
        )?;
        let init = crate::states::initial_state(
            &model_spec,
            file.as_ref(),
            model.as_ref(),
            self.init.as_deref(),
            initial_control,
            scheme,
        )
        .with_context(|| state_flag("init", self.init.as_deref()))?;
        let target = match crate::states::target(
            &model_spec,
            file.as_ref(),
            model.as_ref(),
            self.target.as_deref(),
        )
        .with_context(|| state_flag("target", self.target.as_deref()))?
        {
            physics::ensemble::Target::Bloch(n) => TargetSpec::Bloch(n),
            physics::ensemble::Target::Pure(v) => TargetSpec::Pure {
                re: v.iter().map(|z| z.re).collect(),
                im: v.iter().map(|z| z.im).collect(),
            },
        };
        let first = EpisodeSpec {
            model: model_spec,
            scheme,
            dt,
            steps,
            seed: self.seed.unwrap_or(0),
            episode: 0,
            initial: StateData::from_state(&init),
            target,
            lambda_min,
            lambda_max,
            initial_control,
            delay_steps: self.delay_steps.unwrap_or(0),
            detector_bandwidth: self.bandwidth.unwrap_or(0.0),
            more_controls: self.more_controls(file.as_ref())?,
            target_follows_drift: file.as_ref().is_some_and(|f| f.target_follows_drift),
        };
        first.validate().map_err(flag_error)?;
        Ok(Episodes {
            first,
            count,
            channels: model.channels().len(),
            file,
        })
    }

    /// The bounds and initial values of controls 2.. of a model file with several: the file's,
    /// with `--lambda-max` and `--initial-control` applied to every control.
    fn more_controls(&self, file: Option<&ModelFile>) -> Result<Vec<ControlAxis>> {
        let Some(f) = file else {
            return Ok(Vec::new());
        };
        f.controls[1..]
            .iter()
            .enumerate()
            .map(|(k, c)| {
                let (min, max) = self.lambda_max.map_or((c.min, c.max), |l| (-l, l));
                let initial = self.initial_control.unwrap_or(c.initial_or_default());
                flags::float(
                    "initial-control",
                    initial,
                    (min..=max).contains(&initial),
                    &format!(
                        "must lie within control {}'s bounds [{min}, {max}] (--lambda-max, or the model file's)",
                        k + 2
                    ),
                )?;
                Ok(ControlAxis { min, max, initial })
            })
            .collect()
    }

    /// Every episode's spec (see [`EpisodeArgs::episodes`]), once they and one simulator's
    /// reports of them are known to fit in memory.
    pub fn specs(&self, default_episodes: u64) -> Result<Vec<EpisodeSpec>> {
        let episodes = self.episodes(default_episodes)?;
        episodes.check_memory(1, "the episodes")?;
        Ok(episodes.specs())
    }
}

/// The context of an error about state flag `--flag` (given `value`, or its default).
pub fn state_flag(flag: &str, value: Option<&str>) -> String {
    match value {
        Some(v) => format!("invalid value {v:?} for --{flag}"),
        None => format!("the default --{flag}"),
    }
}

#[cfg(test)]
mod tests;
