//! The learned half of the policy registry ([`policies::registry`]): [`Learned`] loads each
//! network's weights from a checkpoint folder written by `qloop train` or from a shipped model
//! ([`crate::shipped`]); [`policy_by_name`] and [`policy_factory`] build any policy, analytic
//! or learned, by name.

use crate::error::{LearningError, Result};
use crate::shipped::{DEFAULT_MODEL, SHIPPED, shipped};
use crate::{DecisionTransformerPolicy, RecurrentKind, RecurrentPolicy, TransformerPolicy};
use policies::registry::{Factory, LoadLearned, Network, PolicyName, Readout};
use policies::{Policy, PolicyError};
use std::path::Path;

/// The folder of a checkpoint given as the folder or as one of its files.
fn checkpoint_dir(path: &Path) -> &Path {
    if path.is_file() {
        path.parent().unwrap_or(Path::new("."))
    } else {
        path
    }
}

/// Where `name` is to be read from a folder: where it exists, unless it is also a shipped
/// model's name and the folder holds no checkpoint (`model.json`): a data folder called
/// `cavity` in the working directory does not hide the shipped `cavity`. A checkpoint folder
/// of a shipped model's name wins, with a warning.
fn local_checkpoint(name: &str) -> Option<&Path> {
    let path = Path::new(name);
    if !path.exists() {
        return None;
    }
    if shipped(name).is_none() {
        return Some(path);
    }
    if checkpoint_dir(path).join("model.json").is_file() {
        tracing::warn!(
            "the checkpoint folder {name:?} hides the shipped model of that name (give ./{name} to say you mean the folder)"
        );
        Some(path)
    } else {
        None
    }
}

/// The names of the shipped models of `policy` (`None`: all).
fn shipped_names(policy: Option<&str>) -> String {
    SHIPPED
        .iter()
        .filter(|m| policy.is_none_or(|p| m.policy == p))
        .map(|m| m.name)
        .collect::<Vec<_>>()
        .join(", ")
}

/// The transformer of `weights`: a checkpoint folder (or its `model.safetensors`'s folder), or
/// the name of a shipped model; `None` is the shipped default ([`DEFAULT_MODEL`]).
pub fn load_transformer(weights: Option<&str>) -> Result<TransformerPolicy> {
    let name = weights.unwrap_or(DEFAULT_MODEL);
    if let Some(path) = local_checkpoint(name) {
        let dir = checkpoint_dir(path);
        return TransformerPolicy::load(dir).map_err(|e| {
            e.loading(format!(
                "loading transformer weights from {}",
                dir.display()
            ))
        });
    }
    match shipped(name) {
        Some(m) => m.policy(),
        None => Err(LearningError::Weights(format!(
            "no checkpoint folder {name:?} and no shipped model of that name (shipped: {})",
            shipped_names(None)
        ))),
    }
}

/// The shipped recurrent models are `<this>-gru` and `<this>-rnn` (the cavity scenario's).
pub const DEFAULT_RECURRENT: &str = "cavity";

/// The recurrent policy `kind` from `weights`, a checkpoint folder written by `qloop train
/// --policy rnn|gru` (or its `model.safetensors`) or a shipped model's name (`None`:
/// `cavity-<kind>`); an error when the checkpoint holds another cell.
pub fn load_recurrent(kind: RecurrentKind, weights: Option<&str>) -> Result<RecurrentPolicy> {
    let default = format!("{DEFAULT_RECURRENT}-{kind}");
    let name = weights.unwrap_or(&default);
    let Some(path) = local_checkpoint(name) else {
        return match shipped(name) {
            Some(m) if m.policy == kind.name() => m.recurrent(),
            _ => Err(LearningError::Weights(format!(
                "no {kind} checkpoint folder {name:?} and no shipped {kind} model of that name (shipped: {})",
                shipped_names(Some(kind.name()))
            ))),
        };
    };
    let dir = checkpoint_dir(path);
    let p = RecurrentPolicy::load(dir)
        .map_err(|e| e.loading(format!("loading {kind} weights from {}", dir.display())))?;
    let held = p.net().config().kind;
    if held != kind {
        return Err(LearningError::Weights(format!(
            "{} holds a {held} checkpoint, not {kind}",
            dir.display()
        )));
    }
    Ok(p)
}

/// The decision transformer of `weights`, a folder written by
/// `qloop train --policy decision-transformer`, conditioned on its saved target return.
pub fn load_decision_transformer(weights: Option<&str>) -> Result<DecisionTransformerPolicy> {
    let Some(dir) = weights else {
        return Err(LearningError::Weights(
            "--policy decision-transformer needs --weights DIR (from `qloop train --policy decision-transformer`)".into(),
        ));
    };
    DecisionTransformerPolicy::load(dir)
        .map_err(|e| e.loading(format!("loading decision-transformer weights from {dir}")))
}

/// The shipped weights of learned policy `name` (a readout suffix allowed) for the system
/// whose shipped transformer is `model` (e.g. `cavity`): `model` itself for the transformer,
/// `<model>-gru` and `<model>-rnn` for the recurrent networks; `None` where none is shipped
/// or `name` is not a learned policy. A network does not see the target, so a model serves
/// only the system it was trained for.
pub fn shipped_weights(name: &str, model: &str) -> Option<String> {
    let candidate = match name.parse::<PolicyName>().ok()? {
        PolicyName::Learned {
            network: Network::Transformer,
            ..
        } => model.to_string(),
        PolicyName::Learned {
            network: network @ (Network::Gru | Network::Rnn),
            ..
        } => format!("{model}-{network}"),
        _ => return None,
    };
    shipped(&candidate).map(|m| m.name.to_string())
}

/// Loads the learned policies for [`policies::registry`].
#[derive(Clone, Copy, Debug, Default)]
pub struct Learned;

impl LoadLearned for Learned {
    fn load(
        &self,
        network: Network,
        readout: Option<Readout>,
        weights: Option<&str>,
    ) -> std::result::Result<Factory, PolicyError> {
        let failed = |e: LearningError| PolicyError::Load {
            policy: network.name().to_string(),
            reason: e.to_string(),
        };
        Ok(match network {
            Network::Transformer => {
                let mut p = load_transformer(weights).map_err(failed)?;
                if let Some(r) = readout {
                    p = p.with_readout(r);
                }
                Box::new(move || Box::new(p.clone()))
            }
            Network::Rnn | Network::Gru => {
                let kind = if network == Network::Rnn {
                    RecurrentKind::Rnn
                } else {
                    RecurrentKind::Gru
                };
                let mut p = load_recurrent(kind, weights).map_err(failed)?;
                if let Some(r) = readout {
                    p = p.with_readout(r);
                }
                Box::new(move || Box::new(p.clone()))
            }
            Network::DecisionTransformer => {
                let p = load_decision_transformer(weights).map_err(failed)?;
                Box::new(move || Box::new(p.clone()))
            }
        })
    }
}

/// A factory of fresh copies of policy `name`, analytic or learned, whose weights are loaded
/// once ([`policies::registry::factory`] with [`Learned`]).
pub fn policy_factory(
    name: &str,
    weights: Option<&str>,
) -> std::result::Result<Factory, PolicyError> {
    policies::registry::factory(name, weights, &Learned)
}

/// The policy `name`, analytic or learned ([`policy_factory`]).
pub fn policy_by_name(
    name: &str,
    weights: Option<&str>,
) -> std::result::Result<Box<dyn Policy>, PolicyError> {
    policies::registry::by_name(name, weights, &Learned)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::DatasetConfig;
    use policies::episode::run_episode;
    use policies::{GreedyConfig, PolicyConfig};

    #[test]
    fn readout_suffixes_apply_to_learned_names_only() {
        let learned = |network, readout| PolicyName::Learned { network, readout };
        assert_eq!(
            "transformer=mean".parse::<PolicyName>().unwrap(),
            learned(Network::Transformer, Some(Readout::Mean))
        );
        assert_eq!(
            "gru=argmax".parse::<PolicyName>().unwrap(),
            learned(Network::Gru, Some(Readout::Argmax))
        );
        assert_eq!(
            "greedy=joint".parse::<PolicyName>().unwrap(),
            PolicyName::Analytic(PolicyConfig::Greedy(GreedyConfig {
                reduced: false,
                ..GreedyConfig::default()
            }))
        );
        assert_eq!(
            "transformer".parse::<PolicyName>().unwrap(),
            learned(Network::Transformer, None)
        );
        assert!("rnn=median".parse::<PolicyName>().is_err());
        assert!("decision-transformer=mean".parse::<PolicyName>().is_err());
    }

    #[test]
    fn the_mean_readout_applies_controls_between_the_bin_centres() {
        // The shipped default model (softmax-mean readout in its model.json) on an episode of
        // its own training distribution, read both ways.
        let data = DatasetConfig {
            steps: 40,
            ..DatasetConfig::default()
        };
        let spec = data.spec(3, data.initial_bloch(3)).unwrap();
        let bins = data.bins;
        let on_grid = |u: f64| (0..bins.count).any(|k| (bins.centre(k) - u).abs() < 1e-9);
        let mut argmax = policy_by_name("transformer=argmax", None).unwrap();
        let a = run_episode(&spec, argmax.as_mut()).unwrap();
        assert!(
            a.controls
                .iter()
                .all(|&u| on_grid(u.clamp(bins.min, bins.max)))
        );
        let mut mean = policy_by_name("transformer=mean", None).unwrap();
        let m = run_episode(&spec, mean.as_mut()).unwrap();
        assert!(m.controls.iter().any(|&u| !on_grid(u)), "{:?}", m.controls);
    }

    #[test]
    fn every_shipped_model_loads_as_its_network() {
        for m in SHIPPED {
            let network: PolicyName = m.policy.parse().unwrap();
            let PolicyName::Learned { network, .. } = network else {
                panic!("{} is not a learned policy", m.policy)
            };
            let p = Learned.load(network, None, Some(m.name)).unwrap()();
            assert_eq!(p.name(), m.policy, "{}", m.name);
        }
    }
}
