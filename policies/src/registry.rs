//! Every analytic policy by name: [`PolicyConfig`], their serde / command-line form, and
//! [`build`].
//!
//! Names ([`NAMES`]): `zero`, `constant=<lambda>`, `random` / `random=<seed>`, `linear` /
//! `linear=<gain>`, `greedy` / `greedy=joint`, `paqs` / `paqs=<epsilon>`, `sweep` (the Ising
//! chain's linear sweep); [`build`] turns a config into a boxed [`Policy`].

use crate::{
    Constant, ConstantConfig, Greedy, GreedyConfig, Linear, LinearConfig, Paqs, PaqsConfig, Random,
    RandomConfig, Sweep, Zero,
};
use crate::{Policy, PolicyError};
use serde::{Deserialize, Serialize};
use std::fmt;
use std::str::FromStr;

/// The policy names [`PolicyConfig::from_str`] accepts (before any `=<value>`).
pub const NAMES: &[&str] = &[
    "zero", "constant", "random", "linear", "greedy", "paqs", "sweep",
];

/// A policy chosen by name with its options (the serde form: `policy = "greedy"` plus the
/// variant's fields).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, Default)]
#[serde(tag = "policy", rename_all = "kebab-case")]
pub enum PolicyConfig {
    /// `lambda = 0`: the open-loop baseline, and the default (a controller that was not told
    /// which policy to run leaves the system alone).
    #[default]
    Zero,
    /// A constant control.
    Constant(ConstantConfig),
    /// Uniform random controls in the bounds.
    Random(RandomConfig),
    /// `lambda = gain * dr / dt`.
    Linear(LinearConfig),
    /// The locally optimal rotation of the filter state.
    Greedy(GreedyConfig),
    /// PaQS, `theta = A0 + A1 dW + A2 dt`.
    Paqs(PaqsConfig),
    /// The Ising chain's linear sweep `lambda_0 -> lambda_T`.
    Sweep,
}

/// Builds the policy of `cfg` (options are validated by [`Policy::reset`]).
pub fn build(cfg: &PolicyConfig) -> Box<dyn Policy> {
    match cfg {
        PolicyConfig::Zero => Box::new(Zero::new()),
        PolicyConfig::Constant(c) => Box::new(Constant::new(c.clone())),
        PolicyConfig::Random(c) => Box::new(Random::new(c.clone())),
        PolicyConfig::Linear(c) => Box::new(Linear::new(c.clone())),
        PolicyConfig::Greedy(c) => Box::new(Greedy::new(c.clone())),
        PolicyConfig::Paqs(c) => Box::new(Paqs::new(c.clone())),
        PolicyConfig::Sweep => Box::new(Sweep::new()),
    }
}

impl PolicyConfig {
    /// The base name (one of [`NAMES`]).
    pub fn name(&self) -> &'static str {
        match self {
            PolicyConfig::Zero => "zero",
            PolicyConfig::Constant(_) => "constant",
            PolicyConfig::Random(_) => "random",
            PolicyConfig::Linear(_) => "linear",
            PolicyConfig::Greedy(_) => "greedy",
            PolicyConfig::Paqs(_) => "paqs",
            PolicyConfig::Sweep => "sweep",
        }
    }
}

/// The command-line form, which [`PolicyConfig::from_str`] parses back (options without a
/// command-line form, such as greedy's, are not shown).
impl fmt::Display for PolicyConfig {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            PolicyConfig::Constant(c) => write!(f, "constant={}", c.lambda),
            PolicyConfig::Random(c) if c.seed != RandomConfig::default().seed => {
                write!(f, "random={}", c.seed)
            }
            PolicyConfig::Linear(c) if c.gain != LinearConfig::default().gain => {
                write!(f, "linear={}", c.gain)
            }
            PolicyConfig::Greedy(c) if !c.reduced => f.write_str("greedy=joint"),
            PolicyConfig::Paqs(c) if c.epsilon != PaqsConfig::default().epsilon => {
                write!(f, "paqs={}", c.epsilon)
            }
            other => f.write_str(other.name()),
        }
    }
}

impl FromStr for PolicyConfig {
    type Err = PolicyError;

    /// Parses `zero`, `constant=<lambda>`, `random[=<seed>]`, `linear[=<gain>]`,
    /// `greedy[=reduced|joint]`, `paqs[=<epsilon>]` and `sweep`.
    fn from_str(s: &str) -> Result<Self, PolicyError> {
        let text = s.trim();
        let (name, value) = match text.split_once('=') {
            Some((n, v)) => (n.trim(), Some(v.trim())),
            None => (text, None),
        };
        let bad = |why: String| PolicyError::InvalidName(s.to_string(), why);
        let real = |what: &str, v: &str| -> Result<f64, PolicyError> {
            match v.parse::<f64>() {
                Ok(x) if x.is_finite() => Ok(x),
                _ => Err(bad(format!("{what} must be a finite number, got {v:?}"))),
            }
        };
        let none = |cfg: PolicyConfig| match value {
            None => Ok(cfg),
            Some(v) => Err(bad(format!("{name} takes no value, got {v:?}"))),
        };
        match name {
            "zero" => none(PolicyConfig::Zero),
            "sweep" => none(PolicyConfig::Sweep),
            "greedy" => Ok(PolicyConfig::Greedy(GreedyConfig {
                reduced: match value {
                    None | Some("reduced") => true,
                    Some("joint") => false,
                    Some(v) => {
                        return Err(bad(format!(
                            "greedy takes reduced (the qubit's reduced fidelity, the default) or joint (the overlap with the target times the mode's vacuum), got {v:?}"
                        )));
                    }
                },
                ..GreedyConfig::default()
            })),
            "constant" => match value {
                Some(v) => Ok(PolicyConfig::Constant(ConstantConfig {
                    lambda: real("the constant control", v)?,
                })),
                None => Err(bad("constant needs a value: constant=<lambda>".into())),
            },
            "random" => Ok(PolicyConfig::Random(RandomConfig {
                seed: match value {
                    None => RandomConfig::default().seed,
                    Some(v) => v.parse().map_err(|_| {
                        bad(format!("the seed must be an unsigned integer, got {v:?}"))
                    })?,
                },
            })),
            "linear" => Ok(PolicyConfig::Linear(LinearConfig {
                gain: match value {
                    None => LinearConfig::default().gain,
                    Some(v) => real("the gain", v)?,
                },
            })),
            "paqs" => Ok(PolicyConfig::Paqs(PaqsConfig {
                epsilon: match value {
                    None => PaqsConfig::default().epsilon,
                    Some(v) => {
                        let e = real("epsilon", v)?;
                        if e <= 0.0 {
                            return Err(bad(format!("epsilon must be positive, got {e}")));
                        }
                        e
                    }
                },
                ..PaqsConfig::default()
            })),
            other => Err(bad(format!(
                "unknown policy {other:?}; expected one of {}",
                NAMES.join(", ")
            ))),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_parse_and_round_trip() {
        let cases = [
            ("zero", PolicyConfig::Zero),
            (
                "constant=0.5",
                PolicyConfig::Constant(ConstantConfig { lambda: 0.5 }),
            ),
            ("random", PolicyConfig::Random(RandomConfig { seed: 0 })),
            ("random=42", PolicyConfig::Random(RandomConfig { seed: 42 })),
            ("linear", PolicyConfig::Linear(LinearConfig { gain: 1.0 })),
            (
                "linear=-2.5",
                PolicyConfig::Linear(LinearConfig { gain: -2.5 }),
            ),
            ("greedy", PolicyConfig::Greedy(GreedyConfig::default())),
            (
                "greedy=joint",
                PolicyConfig::Greedy(GreedyConfig {
                    reduced: false,
                    ..Default::default()
                }),
            ),
            ("sweep", PolicyConfig::Sweep),
            ("paqs", PolicyConfig::Paqs(PaqsConfig::default())),
            (
                "paqs=0.01",
                PolicyConfig::Paqs(PaqsConfig {
                    epsilon: 0.01,
                    ..Default::default()
                }),
            ),
        ];
        for (text, cfg) in cases {
            let parsed: PolicyConfig = text.parse().unwrap();
            assert_eq!(parsed, cfg, "{text}");
            assert_eq!(parsed.to_string(), text);
            assert_eq!(build(&parsed).name(), text);
            assert!(NAMES.contains(&parsed.name()));
        }
        assert_eq!(
            " greedy ".parse::<PolicyConfig>().unwrap(),
            PolicyConfig::Greedy(GreedyConfig::default())
        );
    }

    #[test]
    fn bad_names_are_clear_errors() {
        for text in [
            "transformer",
            "",
            "constant",
            "constant=abc",
            "constant=inf",
            "random=-1",
            "linear=nan",
            "paqs=0",
            "paqs=-1e-3",
            "zero=1",
            "greedy=2",
        ] {
            let err = text.parse::<PolicyConfig>().unwrap_err();
            assert!(matches!(err, PolicyError::InvalidName(..)), "{text}: {err}");
        }
        let msg = "gredy".parse::<PolicyConfig>().unwrap_err().to_string();
        assert!(
            msg.contains("gredy") && msg.contains("greedy, paqs"),
            "{msg}"
        );
    }
}
