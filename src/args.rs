//! Argument groups shared by every subcommand that takes a model (zenoh examples'
//! `CommonArgs` pattern): one clap struct for the model and its parameters.

use anyhow::{Result, bail};
use clap::{Args, ValueEnum};
use physics::ModelSpec;
use physics::models::{IsingParams, MeasurementNorm, QubitCavityParams, QubitParams};
use serde::{Deserialize, Serialize};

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

fn parse_norm(s: &str) -> Result<MeasurementNorm, String> {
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
/// source paper's scenarios, see PHYSICS.md); a parameter that the model does not have is an
/// error.
#[derive(Args, Clone, Debug, Default, Serialize, Deserialize)]
pub struct ModelArgs {
    /// System: qubit, qubit-cavity or ising [default: qubit].
    #[arg(long, value_enum)]
    pub model: Option<ModelKind>,
    /// Detection efficiency in (0, 1] [default: 0.7; ising 1].
    #[arg(long, allow_negative_numbers = true)]
    pub eta: Option<f64>,
    /// Measured decay rate [default: qubit 1, qubit-cavity 0.2, ising 0.148 g].
    #[arg(long, allow_negative_numbers = true)]
    pub kappa: Option<f64>,
    /// Qubit detuning eps of eps/2 sz [default: 0].
    #[arg(long, allow_negative_numbers = true)]
    pub eps: Option<f64>,
    /// Local-oscillator phase in radians (0: x quadrature, 1.5708: y quadrature) [default: 0].
    #[arg(long, allow_negative_numbers = true)]
    pub phi: Option<f64>,
    /// Cavity mode frequency Omega (qubit-cavity) [default: 1].
    #[arg(long, allow_negative_numbers = true)]
    pub omega: Option<f64>,
    /// Coupling: qubit-mode g (qubit-cavity, default 0.5) or sx sx coupling (ising, default 6.07).
    #[arg(long, allow_negative_numbers = true)]
    pub g: Option<f64>,
    /// Cavity Fock-space truncation (qubit-cavity) [default: 6].
    #[arg(long)]
    pub d: Option<usize>,
    /// Chain length(s) in 1..=12 (ising), comma-separated where a command takes several [default: 4].
    #[arg(long, value_delimiter = ',')]
    #[serde(default)]
    pub n: Vec<usize>,
    /// Longitudinal field h (ising) [default: 1.19 g].
    #[arg(long, allow_negative_numbers = true)]
    pub h: Option<f64>,
    /// Measurement normalisation (ising): collective, per-spin (1/sqrt N) or mean (1/N) [default: collective].
    #[arg(long, value_parser = parse_norm)]
    pub norm: Option<MeasurementNorm>,
    /// Initial control lambda_0 (ising) [default: -0.097 g].
    #[arg(long, allow_negative_numbers = true)]
    pub lambda0: Option<f64>,
    /// Final control lambda_T (ising) [default: 1.27 g].
    #[arg(long = "lambda-t", allow_negative_numbers = true)]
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

    fn reject(&self, model: &str, flags: &[(&str, bool)]) -> Result<()> {
        for (name, given) in flags {
            if *given {
                bail!("--{name} does not apply to --model {model}");
            }
        }
        Ok(())
    }

    /// The validated-on-build model spec, with chain length `n` for the Ising chain.
    pub fn spec(&self, n: usize) -> Result<ModelSpec> {
        Ok(match self.kind() {
            ModelKind::Qubit => {
                self.reject(
                    "qubit",
                    &[
                        ("omega", self.omega.is_some()),
                        ("g", self.g.is_some()),
                        ("d", self.d.is_some()),
                        ("n", !self.n.is_empty()),
                        ("h", self.h.is_some()),
                        ("norm", self.norm.is_some()),
                        ("lambda0", self.lambda0.is_some()),
                        ("lambda-t", self.lambda_t.is_some()),
                    ],
                )?;
                let d = QubitParams::default();
                ModelSpec::Qubit(QubitParams {
                    eps: self.eps.unwrap_or(d.eps),
                    kappa: self.kappa.unwrap_or(d.kappa),
                    eta: self.eta.unwrap_or(d.eta),
                    phi: self.phi.unwrap_or(d.phi),
                })
            }
            ModelKind::QubitCavity => {
                self.reject(
                    "qubit-cavity",
                    &[
                        ("n", !self.n.is_empty()),
                        ("h", self.h.is_some()),
                        ("norm", self.norm.is_some()),
                        ("lambda0", self.lambda0.is_some()),
                        ("lambda-t", self.lambda_t.is_some()),
                    ],
                )?;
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
                self.reject(
                    "ising",
                    &[
                        ("eps", self.eps.is_some()),
                        ("omega", self.omega.is_some()),
                        ("d", self.d.is_some()),
                    ],
                )?;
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

/// Parses a comma-separated Bloch vector `x,y,z`.
pub fn parse_bloch(s: &str) -> Result<[f64; 3]> {
    let parts: Vec<&str> = s.split(',').map(str::trim).collect();
    let [x, y, z] = parts.as_slice() else {
        bail!("expected a Bloch vector x,y,z, got {s:?}");
    };
    let p = |v: &str| {
        v.parse::<f64>()
            .map_err(|e| anyhow::anyhow!("bad number {v:?} in {s:?}: {e}"))
    };
    Ok([p(x)?, p(y)?, p(z)?])
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_are_the_paper_scenarios_and_foreign_flags_are_rejected() {
        let a = ModelArgs::default();
        assert_eq!(a.spec(4).unwrap(), ModelSpec::Qubit(QubitParams::default()));
        let a = ModelArgs {
            model: Some(ModelKind::Qubit),
            omega: Some(1.0),
            ..Default::default()
        };
        assert!(a.spec(4).unwrap_err().to_string().contains("--omega"));
        let a = ModelArgs {
            model: Some(ModelKind::Ising),
            n: vec![4, 6],
            ..Default::default()
        };
        assert!(a.single_n().is_err());
        assert!(matches!(
            a.spec(6).unwrap(),
            ModelSpec::Ising(IsingParams { n: 6, .. })
        ));
        assert!(parse_bloch("0, 1,0").unwrap() == [0.0, 1.0, 0.0]);
        assert!(parse_bloch("0,1").is_err());
    }
}
