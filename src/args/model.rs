//! The model argument groups: `--model` and one group of flags per model, each under its help
//! heading, with the one table of which group applies to which model ([`ModelArgs::groups`]).

use crate::flags;
use anyhow::{Result, anyhow, bail};
use clap::{Args, ValueEnum};
use physics::model_file::{ModelFile, parse_override};
use physics::models::{IsingParams, MeasurementNorm, QubitCavityParams, QubitParams};
use physics::{ModelSpec, PhysicsError};
use serde::{Deserialize, Serialize};
use std::path::PathBuf;
use std::sync::Arc;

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

/// The model and its parameters, one argument group per model (each under its own help
/// heading). Unset parameters take the model's documented defaults (the source paper's
/// scenarios, see docs/physics.md); a parameter that the model does not have is an error.
#[derive(Args, Clone, Debug, Default, Serialize, Deserialize)]
pub struct ModelArgs {
    /// System: qubit, qubit-cavity or ising [default: qubit].
    #[arg(long, value_enum)]
    pub model: Option<ModelKind>,
    /// A model file (TOML, docs/models.md) instead of --model: your own system as data.
    /// systems/ holds the three built-in models and two lab-shaped ones as files.
    #[arg(long = "model-file", value_name = "FILE", conflicts_with = "model")]
    #[serde(default)]
    pub model_file: Option<PathBuf>,
    /// Set a model file's parameter, NAME=VALUE (repeatable; --model-file only).
    #[arg(long = "param", value_name = "NAME=VALUE", value_parser = parse_override)]
    #[serde(default)]
    pub params: Vec<(String, f64)>,
    /// The measured channel, every model's.
    #[command(flatten)]
    #[serde(flatten)]
    pub channel: ChannelArgs,
    /// The qubit's (qubit, qubit-cavity).
    #[command(flatten)]
    #[serde(flatten)]
    pub qubit: QubitArgs,
    /// The coupling (qubit-cavity, ising).
    #[command(flatten)]
    #[serde(flatten)]
    pub coupling: CouplingArgs,
    /// The cavity mode's (qubit-cavity).
    #[command(flatten)]
    #[serde(flatten)]
    pub cavity: CavityArgs,
    /// The chain's (ising).
    #[command(flatten)]
    #[serde(flatten)]
    pub ising: IsingArgs,
}

/// The measured channel's parameters (every model).
#[derive(Args, Clone, Debug, Default, Serialize, Deserialize)]
pub struct ChannelArgs {
    /// Detection efficiency in (0, 1] [default: 0.7; ising 1].
    #[arg(help_heading = "Measured channel (every model)", long, allow_hyphen_values = true, value_parser = flags::finite)]
    pub eta: Option<f64>,
    /// Measured decay rate, >= 0 [default: qubit 1, qubit-cavity 0.2, ising 0.148 g].
    #[arg(help_heading = "Measured channel (every model)", long, allow_hyphen_values = true, value_parser = flags::finite)]
    pub kappa: Option<f64>,
    /// Local-oscillator phase in radians (0: x quadrature, 1.5708: y quadrature) [default: 0].
    #[arg(help_heading = "Measured channel (every model)", long, allow_hyphen_values = true, value_parser = flags::finite)]
    pub phi: Option<f64>,
}

/// The qubit's parameters (qubit, qubit-cavity).
#[derive(Args, Clone, Debug, Default, Serialize, Deserialize)]
pub struct QubitArgs {
    /// Qubit detuning eps of eps/2 sz [default: 0].
    #[arg(help_heading = "Qubit (qubit, qubit-cavity)", long, allow_hyphen_values = true, value_parser = flags::finite)]
    pub eps: Option<f64>,
}

/// The coupling of the models that have one (qubit-cavity, ising).
#[derive(Args, Clone, Debug, Default, Serialize, Deserialize)]
pub struct CouplingArgs {
    /// Coupling: qubit-mode g (qubit-cavity, default 0.5) or sx sx coupling (ising, default 6.07).
    #[arg(help_heading = "Couplings (qubit-cavity, ising)", long, allow_hyphen_values = true, value_parser = flags::finite)]
    pub g: Option<f64>,
}

/// The cavity mode's parameters (qubit-cavity).
#[derive(Args, Clone, Debug, Default, Serialize, Deserialize)]
pub struct CavityArgs {
    /// Cavity mode frequency Omega (qubit-cavity) [default: 1].
    #[arg(help_heading = "Cavity mode (qubit-cavity)", long, allow_hyphen_values = true, value_parser = flags::finite)]
    pub omega: Option<f64>,
    /// Cavity Fock-space truncation in 2..=64 (qubit-cavity) [default: 6].
    #[arg(help_heading = "Cavity mode (qubit-cavity)", long, allow_negative_numbers = true, value_parser = flags::whole::<usize>)]
    pub d: Option<usize>,
}

/// The chain's parameters (ising).
#[derive(Args, Clone, Debug, Default, Serialize, Deserialize)]
pub struct IsingArgs {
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

/// A group's flags: each flag's name and whether it is given.
type Given = Vec<(&'static str, bool)>;

impl ChannelArgs {
    fn given(&self) -> Given {
        vec![
            ("eta", self.eta.is_some()),
            ("kappa", self.kappa.is_some()),
            ("phi", self.phi.is_some()),
        ]
    }
}

impl QubitArgs {
    fn given(&self) -> Given {
        vec![("eps", self.eps.is_some())]
    }
}

impl CouplingArgs {
    fn given(&self) -> Given {
        vec![("g", self.g.is_some())]
    }
}

impl CavityArgs {
    fn given(&self) -> Given {
        vec![("omega", self.omega.is_some()), ("d", self.d.is_some())]
    }
}

impl IsingArgs {
    fn given(&self) -> Given {
        vec![
            ("n", !self.n.is_empty()),
            ("h", self.h.is_some()),
            ("norm", self.norm.is_some()),
            ("lambda0", self.lambda0.is_some()),
            ("lambda-t", self.lambda_t.is_some()),
        ]
    }
}

impl ModelArgs {
    /// The chain of length `n` with normalisation `norm`, every other parameter unset.
    pub fn ising(n: usize, norm: Option<MeasurementNorm>) -> Self {
        Self {
            model: Some(ModelKind::Ising),
            ising: IsingArgs {
                n: vec![n],
                norm,
                ..IsingArgs::default()
            },
            ..Self::default()
        }
    }

    /// The chosen model kind.
    pub fn kind(&self) -> ModelKind {
        self.model.unwrap_or_default()
    }

    /// The one chain length of a command that takes a single model (default 4).
    pub fn single_n(&self) -> Result<usize> {
        match self.ising.n.as_slice() {
            [] => Ok(IsingParams::default().n),
            [n] => Ok(*n),
            many => bail!("this command takes one chain length, got --n {many:?}"),
        }
    }

    /// Every group's flags and the models the group applies to: the one place that says
    /// which flag belongs to which model (a group's help heading says it too).
    fn groups(&self) -> [(Given, &'static [ModelKind]); 5] {
        use ModelKind::{Ising, Qubit, QubitCavity};
        [
            (self.channel.given(), &[Qubit, QubitCavity, Ising]),
            (self.qubit.given(), &[Qubit, QubitCavity]),
            (self.coupling.given(), &[QubitCavity, Ising]),
            (self.cavity.given(), &[QubitCavity]),
            (self.ising.given(), &[Ising]),
        ]
    }

    /// Refuses a given flag that does not apply to `kind`.
    fn reject_foreign(&self, kind: ModelKind) -> Result<()> {
        for (flags, models) in self.groups() {
            if models.contains(&kind) {
                continue;
            }
            if let Some((name, _)) = flags.iter().find(|(_, given)| *given) {
                let owners: Vec<&str> = models.iter().map(|m| m.name()).collect();
                bail!(
                    "--{name} applies to --model {} only, not to --model {}",
                    owners.join(", "),
                    kind.name()
                );
            }
        }
        Ok(())
    }

    /// The model file of `--model-file`, read and evaluated with the `--param`s (`None`
    /// without one). The built-in models' flags are refused beside it.
    pub fn file(&self) -> Result<Option<ModelFile>> {
        let Some(path) = &self.model_file else {
            if let Some((k, _)) = self.params.first() {
                bail!("--param {k}=... sets a model file's parameter: give --model-file");
            }
            return Ok(None);
        };
        for (flags, _) in self.groups() {
            if let Some((name, _)) = flags.iter().find(|(_, given)| *given) {
                bail!(
                    "--{name} is a parameter of the built-in models; set a model file's parameters with --param NAME=VALUE"
                );
            }
        }
        Ok(Some(ModelFile::read(path, &self.params)?))
    }

    /// The model spec and, under `--model-file`, the file it comes from.
    pub fn spec_and_file(&self, n: usize) -> Result<(ModelSpec, Option<ModelFile>)> {
        match self.file()? {
            Some(f) => Ok((ModelSpec::Custom(Arc::new(f.spec.clone())), Some(f))),
            None => Ok((self.spec(n)?, None)),
        }
    }

    /// The model spec, with chain length `n` for the Ising chain, every parameter checked
    /// (an error names the flag); a model file's under `--model-file`.
    pub fn spec(&self, n: usize) -> Result<ModelSpec> {
        if self.model_file.is_some() {
            return Ok(self.spec_and_file(n)?.0);
        }
        self.reject_foreign(self.kind())?;
        let spec = self.unchecked_spec(n);
        spec.validate().map_err(flag_error)?;
        Ok(spec)
    }

    fn unchecked_spec(&self, n: usize) -> ModelSpec {
        let (c, g) = (&self.channel, self.coupling.g);
        match self.kind() {
            ModelKind::Qubit => {
                let d = QubitParams::default();
                ModelSpec::Qubit(QubitParams {
                    eps: self.qubit.eps.unwrap_or(d.eps),
                    kappa: c.kappa.unwrap_or(d.kappa),
                    eta: c.eta.unwrap_or(d.eta),
                    phi: c.phi.unwrap_or(d.phi),
                })
            }
            ModelKind::QubitCavity => {
                let d = QubitCavityParams::default();
                ModelSpec::QubitCavity(QubitCavityParams {
                    eps: self.qubit.eps.unwrap_or(d.eps),
                    kappa: c.kappa.unwrap_or(d.kappa),
                    eta: c.eta.unwrap_or(d.eta),
                    phi: c.phi.unwrap_or(d.phi),
                    omega: self.cavity.omega.unwrap_or(d.omega),
                    g: g.unwrap_or(d.g),
                    d: self.cavity.d.unwrap_or(d.d),
                })
            }
            ModelKind::Ising => {
                let d = IsingParams::default();
                let i = &self.ising;
                ModelSpec::Ising(IsingParams {
                    n,
                    g: g.unwrap_or(d.g),
                    h: i.h.unwrap_or(d.h),
                    kappa: c.kappa.unwrap_or(d.kappa),
                    eta: c.eta.unwrap_or(d.eta),
                    phi: c.phi.unwrap_or(d.phi),
                    norm: i.norm.unwrap_or(d.norm),
                    lambda_0: i.lambda0.unwrap_or(d.lambda_0),
                    lambda_t: i.lambda_t.unwrap_or(d.lambda_t),
                    duration: d.duration,
                })
            }
        }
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
