//! Argument groups shared by every subcommand that takes a model (zenoh examples'
//! `CommonArgs` pattern): one clap struct for the model and its parameters.

use crate::flags;
pub use crate::flags::parse_bloch;
use anyhow::{Context, Result, anyhow, bail};
use clap::{Args, ValueEnum};
use messages::keys::RunKeys;
use physics::models::{IsingParams, MeasurementNorm, QubitCavityParams, QubitParams};
use physics::{EpisodeSpec, MAX_STEPS, ModelSpec, PhysicsError, Scheme, StateData, TargetSpec};
use serde::{Deserialize, Serialize};
use std::path::PathBuf;
use transport::{DEFAULT_ENDPOINT, Mode, Role, Secure, ZenohOptions};

/// Which physical system.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum ModelKind {
    /// Driven qubit measured on its decay channel.
    #[default]
    Qubit,
    /// Qubit coupled to a damped, measured cavity mode.
    QubitCavity,
    /// Mixed-field Ising chain with a collective measurement.
    Ising,
}

impl ModelKind {
    /// Its `--model` name.
    pub fn name(self) -> &'static str {
        match self {
            ModelKind::Qubit => "qubit",
            ModelKind::QubitCavity => "qubit-cavity",
            ModelKind::Ising => "ising",
        }
    }
}

/// Parses a measurement normalisation: collective, per-spin or mean.
pub fn parse_norm(s: &str) -> Result<MeasurementNorm, String> {
    match s {
        "collective" => Ok(MeasurementNorm::Collective),
        "per-spin" => Ok(MeasurementNorm::PerSpin),
        "mean" => Ok(MeasurementNorm::Mean),
        other => Err(format!(
            "unknown normalisation {other:?} (expected collective, per-spin or mean)"
        )),
    }
}

/// The model and its parameters. Unset parameters take the model's documented defaults (the
/// source paper's scenarios, see docs/physics.md); a parameter that the model does not have is an
/// error.
#[derive(Args, Clone, Debug, Default, Serialize, Deserialize)]
pub struct ModelArgs {
    /// System: qubit, qubit-cavity or ising [default: qubit].
    #[arg(long, value_enum)]
    pub model: Option<ModelKind>,
    /// Detection efficiency in (0, 1] [default: 0.7; ising 1].
    #[arg(help_heading = "Measured channel (every model)", long, allow_hyphen_values = true, value_parser = flags::finite)]
    pub eta: Option<f64>,
    /// Measured decay rate, >= 0 [default: qubit 1, qubit-cavity 0.2, ising 0.148 g].
    #[arg(help_heading = "Measured channel (every model)", long, allow_hyphen_values = true, value_parser = flags::finite)]
    pub kappa: Option<f64>,
    /// Qubit detuning eps of eps/2 sz [default: 0].
    #[arg(help_heading = "Qubit (qubit, qubit-cavity)", long, allow_hyphen_values = true, value_parser = flags::finite)]
    pub eps: Option<f64>,
    /// Local-oscillator phase in radians (0: x quadrature, 1.5708: y quadrature) [default: 0].
    #[arg(help_heading = "Measured channel (every model)", long, allow_hyphen_values = true, value_parser = flags::finite)]
    pub phi: Option<f64>,
    /// Cavity mode frequency Omega (qubit-cavity) [default: 1].
    #[arg(help_heading = "Cavity mode (qubit-cavity)", long, allow_hyphen_values = true, value_parser = flags::finite)]
    pub omega: Option<f64>,
    /// Coupling: qubit-mode g (qubit-cavity, default 0.5) or sx sx coupling (ising, default 6.07).
    #[arg(help_heading = "Couplings (qubit-cavity, ising)", long, allow_hyphen_values = true, value_parser = flags::finite)]
    pub g: Option<f64>,
    /// Cavity Fock-space truncation in 2..=64 (qubit-cavity) [default: 6].
    #[arg(help_heading = "Cavity mode (qubit-cavity)", long, allow_negative_numbers = true, value_parser = flags::whole::<usize>)]
    pub d: Option<usize>,
    /// Chain length(s) in 1..=12 (ising), comma-separated where a command takes several [default: 4].
    #[arg(help_heading = "Ising chain (ising)", long, value_delimiter = ',', allow_negative_numbers = true, value_parser = flags::whole::<usize>)]
    #[serde(default)]
    pub n: Vec<usize>,
    /// Longitudinal field h (ising) [default: 1.19 g].
    #[arg(help_heading = "Ising chain (ising)", long, allow_hyphen_values = true, value_parser = flags::finite)]
    pub h: Option<f64>,
    /// Measurement normalisation (ising): collective, per-spin (1/sqrt N) or mean (1/N) [default: collective].
    #[arg(help_heading = "Ising chain (ising)", long, value_parser = parse_norm)]
    pub norm: Option<MeasurementNorm>,
    /// Initial control lambda_0 (ising) [default: -0.097 g].
    #[arg(help_heading = "Ising chain (ising)", long, allow_hyphen_values = true, value_parser = flags::finite)]
    pub lambda0: Option<f64>,
    /// Final control lambda_T (ising) [default: 1.27 g].
    #[arg(help_heading = "Ising chain (ising)", long = "lambda-t", allow_hyphen_values = true, value_parser = flags::finite)]
    pub lambda_t: Option<f64>,
}

impl ModelArgs {
    /// The chosen model kind.
    pub fn kind(&self) -> ModelKind {
        self.model.unwrap_or_default()
    }

    /// The one chain length of a command that takes a single model (default 4).
    pub fn single_n(&self) -> Result<usize> {
        match self.n.as_slice() {
            [] => Ok(IsingParams::default().n),
            [n] => Ok(*n),
            many => bail!("this command takes one chain length, got --n {many:?}"),
        }
    }

    /// Every model parameter flag, whether it is given, and the models it applies to: the one
    /// place that says which flag belongs to which model (a model's help heading says it too).
    fn parameter_flags(&self) -> [(&'static str, bool, &'static [ModelKind]); 12] {
        use ModelKind::{Ising, Qubit, QubitCavity};
        const ALL: &[ModelKind] = &[Qubit, QubitCavity, Ising];
        const QUBITS: &[ModelKind] = &[Qubit, QubitCavity];
        [
            ("eta", self.eta.is_some(), ALL),
            ("kappa", self.kappa.is_some(), ALL),
            ("phi", self.phi.is_some(), ALL),
            ("eps", self.eps.is_some(), QUBITS),
            ("omega", self.omega.is_some(), &[QubitCavity]),
            ("d", self.d.is_some(), &[QubitCavity]),
            ("g", self.g.is_some(), &[QubitCavity, Ising]),
            ("n", !self.n.is_empty(), &[Ising]),
            ("h", self.h.is_some(), &[Ising]),
            ("norm", self.norm.is_some(), &[Ising]),
            ("lambda0", self.lambda0.is_some(), &[Ising]),
            ("lambda-t", self.lambda_t.is_some(), &[Ising]),
        ]
    }

    /// Refuses a given flag that does not apply to `kind`.
    fn reject_foreign(&self, kind: ModelKind, model: &str) -> Result<()> {
        for (name, given, models) in self.parameter_flags() {
            if given && !models.contains(&kind) {
                let owners: Vec<&str> = models.iter().map(|m| m.name()).collect();
                bail!(
                    "--{name} applies to --model {} only, not to --model {model}",
                    owners.join(", ")
                );
            }
        }
        Ok(())
    }

    /// The model spec, with chain length `n` for the Ising chain, every parameter checked
    /// (an error names the flag).
    pub fn spec(&self, n: usize) -> Result<ModelSpec> {
        let spec = self.unchecked_spec(n)?;
        spec.validate().map_err(flag_error)?;
        Ok(spec)
    }

    fn unchecked_spec(&self, n: usize) -> Result<ModelSpec> {
        Ok(match self.kind() {
            ModelKind::Qubit => {
                self.reject_foreign(ModelKind::Qubit, "qubit")?;
                let d = QubitParams::default();
                ModelSpec::Qubit(QubitParams {
                    eps: self.eps.unwrap_or(d.eps),
                    kappa: self.kappa.unwrap_or(d.kappa),
                    eta: self.eta.unwrap_or(d.eta),
                    phi: self.phi.unwrap_or(d.phi),
                })
            }
            ModelKind::QubitCavity => {
                self.reject_foreign(ModelKind::QubitCavity, "qubit-cavity")?;
                let d = QubitCavityParams::default();
                ModelSpec::QubitCavity(QubitCavityParams {
                    eps: self.eps.unwrap_or(d.eps),
                    kappa: self.kappa.unwrap_or(d.kappa),
                    eta: self.eta.unwrap_or(d.eta),
                    phi: self.phi.unwrap_or(d.phi),
                    omega: self.omega.unwrap_or(d.omega),
                    g: self.g.unwrap_or(d.g),
                    d: self.d.unwrap_or(d.d),
                })
            }
            ModelKind::Ising => {
                self.reject_foreign(ModelKind::Ising, "ising")?;
                let d = IsingParams::default();
                ModelSpec::Ising(IsingParams {
                    n,
                    g: self.g.unwrap_or(d.g),
                    h: self.h.unwrap_or(d.h),
                    kappa: self.kappa.unwrap_or(d.kappa),
                    eta: self.eta.unwrap_or(d.eta),
                    phi: self.phi.unwrap_or(d.phi),
                    norm: self.norm.unwrap_or(d.norm),
                    lambda_0: self.lambda0.unwrap_or(d.lambda_0),
                    lambda_t: self.lambda_t.unwrap_or(d.lambda_t),
                    duration: d.duration,
                })
            }
        })
    }
}

/// The flag of a physics parameter (`lambda_0` is `--lambda0`).
fn flag_of(name: &str) -> &str {
    match name {
        "lambda_0" => "lambda0",
        "lambda_t" => "lambda-t",
        "lambda_max" => "lambda-max",
        "initial_control" => "initial-control",
        other => other,
    }
}

/// A physics error as a flag error: an invalid parameter names its flag, value and range.
pub fn flag_error(e: PhysicsError) -> anyhow::Error {
    match e {
        PhysicsError::InvalidParameter {
            name,
            value,
            reason,
        } => anyhow!(
            "invalid value {} for --{}: {reason}",
            flags::show(value),
            flag_of(name)
        ),
        other => other.into(),
    }
}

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
            self.run.as_deref().unwrap_or("r0"),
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
    /// Integrator of the true state: euler, rouchon or sse (pure states, eta = 1) [default:
    /// rouchon; ising sse at eta = 1].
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
    /// Control bound L >= 0: controls lie in [-L, L] [default: 4, the paper's code; ising
    /// max(|lambda_0|, |lambda_T|) + 6].
    #[arg(long = "lambda-max", allow_hyphen_values = true, value_parser = flags::finite)]
    pub lambda_max: Option<f64>,
    /// Control held over the first interval, in [-L, L] [default: 0; ising lambda_0].
    #[arg(long = "initial-control", allow_hyphen_values = true, value_parser = flags::finite)]
    pub initial_control: Option<f64>,
}

impl std::ops::Deref for EpisodeArgs {
    type Target = TrajectoryArgs;

    fn deref(&self) -> &TrajectoryArgs {
        &self.trajectory
    }
}

/// Steps and time step of a model's runs: the given values, else 100 steps of 0.03 (the paper's
/// code), or for the chain 2000 steps over its duration `T`.
pub fn steps_and_dt(spec: &ModelSpec, steps: Option<usize>, dt: Option<f64>) -> (usize, f64) {
    match spec {
        ModelSpec::Ising(p) => {
            let steps = steps.unwrap_or(2000);
            (steps, dt.unwrap_or(p.duration / steps as f64))
        }
        _ => (steps.unwrap_or(100), dt.unwrap_or(0.03)),
    }
}

/// The default scheme of a model: SSE for a chain at unit efficiency, else Rouchon.
pub fn default_scheme(spec: &ModelSpec) -> Scheme {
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
        let model_spec = self.model.spec(self.model.single_n()?)?;
        let (steps, dt) = steps_and_dt(&model_spec, self.steps, self.dt);
        flags::count("steps", steps as u64, 1, MAX_STEPS as u64, UINT32_WIRE)?;
        flags::positive("dt", dt)?;
        flags::float(
            "dt",
            dt,
            (dt * steps as f64).is_finite(),
            "the episode's duration steps x dt must be finite",
        )?;
        let model = model_spec.build()?;
        let scheme = self.scheme.unwrap_or(default_scheme(&model_spec));
        // The chain's protocol runs from lambda_0 to lambda_T: its default bound covers both
        // with the decision transformer's margin, and interval 0 holds lambda_0.
        let (default_l, default_initial) = match &model_spec {
            ModelSpec::Ising(p) => (
                p.lambda_0.abs().max(p.lambda_t.abs())
                    + learning::refine::IsingTask::default().margin,
                p.lambda_0,
            ),
            _ => (4.0, 0.0),
        };
        let l = self.lambda_max.unwrap_or(default_l);
        flags::non_negative("lambda-max", l)?;
        let initial_control = self.initial_control.unwrap_or(default_initial);
        flags::float(
            "initial-control",
            initial_control,
            initial_control.abs() <= l,
            &format!(
                "must lie within [-L, L] = [{}, {l}] (L from --lambda-max)",
                -l
            ),
        )?;
        let init = crate::states::initial_state(
            &model_spec,
            model.as_ref(),
            self.init.as_deref(),
            initial_control,
            scheme,
        )
        .with_context(|| state_flag("init", self.init.as_deref()))?;
        let target =
            match crate::states::target(&model_spec, model.as_ref(), self.target.as_deref())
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
            lambda_min: -l,
            lambda_max: l,
            initial_control,
        };
        first.validate().map_err(flag_error)?;
        Ok(Episodes {
            first,
            count,
            channels: model.channels().len(),
        })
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
