//! Every policy by name, in one place.
//!
//! - Analytic policies ([`PolicyConfig`], [`build`]): each module implements [`Analytic`] (its
//!   name, the form of its command-line value, its config) and is registered by one line in
//!   the [`analytic_policies!`] list below. Names ([`NAMES`]): `zero`, `constant=<lambda>`,
//!   `random` / `random=<seed>`, `linear` / `linear=<gain>`, `greedy` / `greedy=joint` /
//!   `greedy=eps:<eps>`, `optimal` / `optimal=final`, `park`, `paqs` /
//!   `paqs=<epsilon>`, `sweep` (the Ising chain's linear sweep).
//! - Learned policies ([`Network`]): `transformer`, `rnn`, `gru`, `decision-transformer`, with an
//!   optional readout suffix (`transformer=mean`, [`Readout`]). Their weights are loaded by a
//!   [`LoadLearned`] (the `learning` crate's), which this crate does not depend on.
//! - [`PolicyName`] parses every name; [`factory`] and [`by_name`] build any policy.

use crate::{Policy, PolicyError};
use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};
use std::fmt;
use std::str::FromStr;

/// An analytic policy as the registry knows it.
pub trait Analytic: Policy + Sized + 'static {
    /// Its options (the serde form: the fields beside `policy = "<name>"`).
    type Config: Clone + fmt::Debug + Default + PartialEq + Serialize + DeserializeOwned;
    /// Its name, before any `=<value>` (the kebab-case of its [`PolicyConfig`] variant).
    const NAME: &'static str;
    /// Parses the value after `=` (`None`: no value given); the error says what is expected.
    fn parse(value: Option<&str>) -> Result<Self::Config, String>;
    /// The value its command-line form shows after `=` (`None`: the bare name).
    fn value(config: &Self::Config) -> Option<String>;
    /// The policy of `config` (its options are validated by [`Policy::reset`]).
    fn from_config(config: Self::Config) -> Self;
}

/// For an [`Analytic::parse`] of a policy that takes no value.
pub fn no_value(name: &str, value: Option<&str>) -> Result<(), String> {
    match value {
        None => Ok(()),
        Some(v) => Err(format!("{name} takes no value, got {v:?}")),
    }
}

/// A finite number for an [`Analytic::parse`]; the error names `what`.
pub fn finite(what: &str, v: &str) -> Result<f64, String> {
    match v.parse::<f64>() {
        Ok(x) if x.is_finite() => Ok(x),
        _ => Err(format!("{what} must be a finite number, got {v:?}")),
    }
}

/// Generates [`PolicyConfig`], [`NAMES`] and [`build`] from one line per analytic policy:
/// `Variant => Type` for a policy without options, `Variant(Config) => Type` for one with.
macro_rules! analytic_policies {
    (
        plain: [$($(#[$um:meta])* $u:ident => $ut:ty),* $(,)?],
        configured: [$($(#[$cm:meta])* $c:ident($cc:ty) => $ct:ty),* $(,)?] $(,)?
    ) => {
        /// An analytic policy chosen by name with its options (the serde form: `policy =
        /// "greedy"` plus the variant's fields).
        #[derive(Clone, Debug, PartialEq, Serialize, Deserialize, Default)]
        #[serde(tag = "policy", rename_all = "kebab-case")]
        pub enum PolicyConfig {
            $($(#[$um])* $u,)*
            $($(#[$cm])* $c($cc),)*
        }

        /// The analytic policy names [`PolicyConfig::from_str`] accepts (before any `=<value>`).
        pub const NAMES: &[&str] = &[$(<$ut as Analytic>::NAME,)* $(<$ct as Analytic>::NAME,)*];

        /// Builds the policy of `cfg` (options are validated by [`Policy::reset`]).
        pub fn build(cfg: &PolicyConfig) -> Box<dyn Policy> {
            match cfg {
                $(PolicyConfig::$u => Box::new(<$ut>::from_config(Default::default())),)*
                $(PolicyConfig::$c(c) => Box::new(<$ct>::from_config(c.clone())),)*
            }
        }

        impl PolicyConfig {
            /// The base name (one of [`NAMES`]).
            pub fn name(&self) -> &'static str {
                match self {
                    $(PolicyConfig::$u => <$ut as Analytic>::NAME,)*
                    $(PolicyConfig::$c(_) => <$ct as Analytic>::NAME,)*
                }
            }

            /// The value its command-line form shows after `=`, if any.
            fn value(&self) -> Option<String> {
                match self {
                    $(PolicyConfig::$u => None,)*
                    $(PolicyConfig::$c(c) => <$ct as Analytic>::value(c),)*
                }
            }

            /// The config of policy `name` with `value`; `None` for an unknown name.
            fn parse_named(name: &str, value: Option<&str>) -> Option<Result<Self, String>> {
                $(if name == <$ut as Analytic>::NAME {
                    return Some(<$ut as Analytic>::parse(value).map(|_| PolicyConfig::$u));
                })*
                $(if name == <$ct as Analytic>::NAME {
                    return Some(<$ct as Analytic>::parse(value).map(PolicyConfig::$c));
                })*
                None
            }
        }
    };
}

analytic_policies! {
    plain: [
        /// `lambda = 0`: the open-loop baseline, and the default (a controller that was not
        /// told which policy to run leaves the system alone).
        #[default]
        Zero => crate::Zero,
        /// The Ising chain's linear sweep `lambda_0 -> lambda_T`.
        Sweep => crate::Sweep,
        /// Open loop: park in the dark state, rotate onto the target at the end.
        Park => crate::Park,
    ],
    configured: [
        /// A constant control.
        Constant(crate::ConstantConfig) => crate::Constant,
        /// Uniform random controls in the bounds.
        Random(crate::RandomConfig) => crate::Random,
        /// `lambda = gain * dr / dt`.
        Linear(crate::LinearConfig) => crate::Linear,
        /// The locally optimal rotation of the filter state.
        Greedy(crate::GreedyConfig) => crate::Greedy,
        /// PaQS, `theta = A0 + A1 dW + A2 dt`.
        Paqs(crate::PaqsConfig) => crate::Paqs,
        /// The dynamic-programming optimum of the qubit (time-averaged or final fidelity).
        Optimal(crate::OptimalConfig) => crate::Optimal,
    ],
}

/// The command-line form, which [`PolicyConfig::from_str`] parses back (options without a
/// command-line form, such as greedy's search settings, are not shown).
impl fmt::Display for PolicyConfig {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self.value() {
            Some(v) => write!(f, "{}={v}", self.name()),
            None => f.write_str(self.name()),
        }
    }
}

/// Splits `name[=value]`, trimming both.
fn split_value(text: &str) -> (&str, Option<&str>) {
    let text = text.trim();
    match text.split_once('=') {
        Some((n, v)) => (n.trim(), Some(v.trim())),
        None => (text, None),
    }
}

impl FromStr for PolicyConfig {
    type Err = PolicyError;

    /// Parses `zero`, `constant=<lambda>`, `random[=<seed>]`, `linear[=<gain>]`,
    /// `greedy[=reduced|joint|eps:<eps>]`, `paqs[=<epsilon>]`, `optimal[=average|final]`,
    /// `park` and `sweep`.
    fn from_str(s: &str) -> Result<Self, PolicyError> {
        let (name, value) = split_value(s);
        match PolicyConfig::parse_named(name, value) {
            Some(parsed) => parsed.map_err(|why| PolicyError::InvalidName(s.to_string(), why)),
            None => Err(PolicyError::InvalidName(
                s.to_string(),
                format!(
                    "unknown policy {name:?}; expected one of {}",
                    NAMES.join(", ")
                ),
            )),
        }
    }
}

/// A learned policy's network.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Network {
    /// The encoder-decoder transformer trained on a teacher (the qubit and the cavity).
    Transformer,
    /// The vanilla recurrent baseline.
    Rnn,
    /// The GRU baseline.
    Gru,
    /// The return-conditioned decision transformer (the Ising chain).
    DecisionTransformer,
}

impl Network {
    /// Every network, in the order of [`Network::name`]s in help texts.
    pub const ALL: [Network; 4] = [
        Network::Transformer,
        Network::Rnn,
        Network::Gru,
        Network::DecisionTransformer,
    ];

    /// Its policy name.
    pub fn name(self) -> &'static str {
        match self {
            Network::Transformer => "transformer",
            Network::Rnn => "rnn",
            Network::Gru => "gru",
            Network::DecisionTransformer => "decision-transformer",
        }
    }

    /// Whether its controls can be read out another way (`=mean`, `=argmax`).
    pub fn has_readout(self) -> bool {
        !matches!(self, Network::DecisionTransformer)
    }

    fn named(name: &str) -> Option<Network> {
        Network::ALL.into_iter().find(|n| n.name() == name)
    }
}

impl fmt::Display for Network {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// How a network's control is read off its softmax over the control bins.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Readout {
    /// The centre of the most likely bin (the source paper's choice).
    #[default]
    Argmax,
    /// The mean centre under the softmax of the logits. Where the teacher's control is
    /// bimodal (bang-bang at +-L) and the network cannot tell the modes apart, this applies the
    /// expected control instead of committing to one extreme.
    Mean,
}

impl FromStr for Readout {
    type Err = PolicyError;

    fn from_str(s: &str) -> Result<Self, PolicyError> {
        match s {
            "argmax" => Ok(Readout::Argmax),
            "mean" => Ok(Readout::Mean),
            other => Err(PolicyError::InvalidName(
                other.to_string(),
                format!("unknown readout {other:?} (expected argmax or mean)"),
            )),
        }
    }
}

/// Any policy name: an analytic policy with its options, or a learned network with an
/// optional readout.
#[derive(Clone, Debug, PartialEq)]
pub enum PolicyName {
    /// An analytic policy.
    Analytic(PolicyConfig),
    /// A learned policy (its weights come from `--weights` or a shipped model).
    Learned {
        /// The network.
        network: Network,
        /// The readout, when the name gives one (`transformer=mean`).
        readout: Option<Readout>,
    },
}

impl PolicyName {
    /// The base name: `greedy`, `transformer`, ...
    pub fn base(&self) -> &'static str {
        match self {
            PolicyName::Analytic(c) => c.name(),
            PolicyName::Learned { network, .. } => network.name(),
        }
    }
}

impl FromStr for PolicyName {
    type Err = PolicyError;

    /// Every analytic name ([`PolicyConfig::from_str`]), and `transformer`, `rnn`, `gru`,
    /// `decision-transformer`, the first three with an optional `=mean` or `=argmax`.
    fn from_str(s: &str) -> Result<Self, PolicyError> {
        let (name, value) = split_value(s);
        let Some(network) = Network::named(name) else {
            return match s.parse::<PolicyConfig>() {
                Ok(c) => Ok(PolicyName::Analytic(c)),
                Err(PolicyError::InvalidName(_, why))
                    if PolicyConfig::parse_named(name, value).is_none() =>
                {
                    Err(PolicyError::InvalidName(
                        s.to_string(),
                        format!(
                            "{why}, or a learned policy: {}",
                            Network::ALL.map(Network::name).join(", ")
                        ),
                    ))
                }
                Err(e) => Err(e),
            };
        };
        let readout = match value {
            None => None,
            Some(_) if !network.has_readout() => {
                return Err(PolicyError::InvalidName(
                    s.to_string(),
                    format!("{network} takes no value"),
                ));
            }
            Some(r) => Some(r.parse().map_err(|_| {
                PolicyError::InvalidName(
                    s.to_string(),
                    format!("unknown readout {r:?} (expected argmax or mean)"),
                )
            })?),
        };
        Ok(PolicyName::Learned { network, readout })
    }
}

impl fmt::Display for PolicyName {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            PolicyName::Analytic(c) => c.fmt(f),
            PolicyName::Learned {
                network,
                readout: None,
            } => network.fmt(f),
            PolicyName::Learned {
                network,
                readout: Some(r),
            } => write!(
                f,
                "{network}={}",
                match r {
                    Readout::Argmax => "argmax",
                    Readout::Mean => "mean",
                }
            ),
        }
    }
}

/// Fresh copies of one policy (weights loaded once).
pub type Factory = Box<dyn Fn() -> Box<dyn Policy> + Sync>;

/// Loads learned policies: implemented by the `learning` crate (checkpoint folders and the
/// shipped models).
pub trait LoadLearned: Sync {
    /// A factory of `network` with `readout` (`None`: its config's) from `weights`, a
    /// checkpoint folder or a shipped model's name (`None`: the network's shipped default).
    fn load(
        &self,
        network: Network,
        readout: Option<Readout>,
        weights: Option<&str>,
    ) -> Result<Factory, PolicyError>;
}

/// A factory of fresh copies of policy `name` ([`PolicyName`]); learned policies load
/// `weights` through `learned`; analytic ones refuse weights.
pub fn factory(
    name: &str,
    weights: Option<&str>,
    learned: &dyn LoadLearned,
) -> Result<Factory, PolicyError> {
    match name.parse::<PolicyName>()? {
        PolicyName::Learned { network, readout } => learned.load(network, readout, weights),
        PolicyName::Analytic(cfg) => match weights {
            Some(_) => Err(PolicyError::InvalidName(
                name.to_string(),
                format!(
                    "weights apply to the learned policies ({}), not {name:?}",
                    Network::ALL.map(Network::name).join(", ")
                ),
            )),
            None => Ok(Box::new(move || build(&cfg))),
        },
    }
}

/// The policy `name` ([`factory`]).
pub fn by_name(
    name: &str,
    weights: Option<&str>,
    learned: &dyn LoadLearned,
) -> Result<Box<dyn Policy>, PolicyError> {
    Ok(factory(name, weights, learned)?())
}

/// The policies `qloop demo` and `qloop eval` compare unless told otherwise: the shipped
/// transformer, its teacher, PaQS, and the random and zero baselines.
pub const COMPARED: [&str; 5] = ["transformer", "greedy", "paqs", "random", "zero"];

/// `names`, or [`COMPARED`] when empty.
pub fn or_compared(names: &[String]) -> Vec<String> {
    if names.is_empty() {
        COMPARED.map(String::from).to_vec()
    } else {
        names.to_vec()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{
        ConstantConfig, GreedyConfig, LinearConfig, OptimalConfig, PaqsConfig, RandomConfig,
    };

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
            (
                "greedy=eps:0.5",
                PolicyConfig::Greedy(GreedyConfig {
                    assume_eps: Some(0.5),
                    ..Default::default()
                }),
            ),
            ("sweep", PolicyConfig::Sweep),
            ("park", PolicyConfig::Park),
            ("optimal", PolicyConfig::Optimal(OptimalConfig::default())),
            (
                "optimal=final",
                PolicyConfig::Optimal(OptimalConfig {
                    objective: crate::optimal::bellman::Objective::Final,
                    ..Default::default()
                }),
            ),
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

    #[test]
    fn serde_tags_are_the_registered_names() {
        for name in NAMES {
            let cfg: PolicyConfig = name
                .parse()
                .or_else(|_| format!("{name}=1").parse())
                .unwrap();
            let text = serde_json::to_string(&cfg).unwrap();
            assert!(text.contains(&format!("\"policy\":\"{name}\"")), "{text}");
            assert_eq!(serde_json::from_str::<PolicyConfig>(&text).unwrap(), cfg);
        }
    }

    #[test]
    fn every_name_is_a_policy_name_and_unknown_names_list_both_kinds() {
        for name in NAMES
            .iter()
            .chain(&["transformer", "rnn", "gru", "decision-transformer"])
        {
            let parsed = name
                .parse::<PolicyName>()
                .or_else(|_| format!("{name}=1").parse());
            assert_eq!(parsed.unwrap().base(), *name);
        }
        let msg = "gredy".parse::<PolicyName>().unwrap_err().to_string();
        assert!(
            msg.contains("greedy, paqs") && msg.contains("transformer, rnn, gru"),
            "{msg}"
        );
        assert!(
            "greedy=2"
                .parse::<PolicyName>()
                .unwrap_err()
                .to_string()
                .contains("joint")
        );
    }

    struct NoNetworks;

    impl LoadLearned for NoNetworks {
        fn load(
            &self,
            network: Network,
            _: Option<Readout>,
            _: Option<&str>,
        ) -> Result<Factory, PolicyError> {
            Err(PolicyError::Load {
                policy: network.name().into(),
                reason: "no networks here".into(),
            })
        }
    }

    #[test]
    fn factories_build_analytic_policies_and_refuse_weights_for_them() {
        let f = factory("paqs=0.01", None, &NoNetworks).unwrap();
        assert_eq!(f().name(), "paqs=0.01");
        assert!(factory("greedy", Some("qubit-fig2"), &NoNetworks).is_err());
        let e = by_name("gru", None, &NoNetworks).err().unwrap();
        assert!(matches!(e, PolicyError::Load { .. }), "{e}");
    }
}
