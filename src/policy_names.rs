//! Policies by name for the commands: every analytic policy of `controller-node` plus the
//! trained transformer (`transformer`: the shipped default model, another shipped model, or a
//! checkpoint folder written by `qloop train`), the recurrent baselines (`rnn`, `gru`: a
//! checkpoint folder written by `qloop train --policy rnn|gru`, or the shipped cavity models)
//! and the Ising chain's decision transformer (`decision-transformer`, a folder written by
//! `qloop train --policy decision-transformer`). A learned policy's name may end in `=mean` or
//! `=argmax` to read its controls that way ([`learning::bins::Readout`]) instead of as its
//! config says: `transformer=mean`, `gru=mean`.

use crate::shipped::{DEFAULT_MODEL, SHIPPED, shipped};
use anyhow::{Context, Result, bail};
use learning::bins::Readout;
use learning::{DecisionTransformerPolicy, RecurrentKind, RecurrentPolicy, TransformerPolicy};
use policies::Policy;
use policies::{PolicyConfig, build};
use std::path::Path;

/// The transformer of `weights`: a checkpoint folder (or its `model.safetensors`'s folder), or
/// the name of a shipped model; `None` is the shipped default ([`DEFAULT_MODEL`]).
pub fn load_transformer(weights: Option<&str>) -> Result<TransformerPolicy> {
    let name = weights.unwrap_or(DEFAULT_MODEL);
    let path = Path::new(name);
    if path.exists() {
        let dir = if path.is_file() {
            path.parent().unwrap_or(Path::new("."))
        } else {
            path
        };
        return TransformerPolicy::load(dir)
            .with_context(|| format!("loading transformer weights from {}", dir.display()));
    }
    match shipped(name) {
        Some(m) => m.policy(),
        None => bail!(
            "no checkpoint folder {name:?} and no shipped model of that name (shipped: {})",
            SHIPPED
                .iter()
                .map(|m| m.name)
                .collect::<Vec<_>>()
                .join(", ")
        ),
    }
}

/// The shipped recurrent models are `<this>-gru` and `<this>-rnn` (the cavity scenario's).
pub const DEFAULT_RECURRENT: &str = "cavity";

/// The cell of a recurrent policy name (`rnn`, `gru`), `None` for any other name.
pub fn recurrent_kind(name: &str) -> Option<RecurrentKind> {
    name.parse().ok()
}

/// The recurrent policy `kind` from `weights`, a checkpoint folder written by `qloop train
/// --policy rnn|gru` (or its `model.safetensors`); an error without one (no recurrent weights
/// are shipped) or when the checkpoint holds another cell.
pub fn load_recurrent(kind: RecurrentKind, weights: Option<&str>) -> Result<RecurrentPolicy> {
    let default = format!("{DEFAULT_RECURRENT}-{kind}");
    let name = weights.unwrap_or(&default);
    let path = Path::new(name);
    if !path.exists() {
        return match shipped(name) {
            Some(m) if m.policy == kind.name() => m.recurrent(),
            _ => bail!(
                "no {kind} checkpoint folder {name:?} and no shipped {kind} model of that name (shipped: {})",
                SHIPPED
                    .iter()
                    .filter(|m| m.policy == kind.name())
                    .map(|m| m.name)
                    .collect::<Vec<_>>()
                    .join(", ")
            ),
        };
    }
    let dir = if path.is_file() {
        path.parent().unwrap_or(Path::new("."))
    } else {
        path
    };
    let p = RecurrentPolicy::load(dir)
        .with_context(|| format!("loading {kind} weights from {}", dir.display()))?;
    let held = p.net().config().kind;
    if held != kind {
        bail!("{} holds a {held} checkpoint, not {kind}", dir.display());
    }
    Ok(p)
}

/// The decision transformer of `weights`, a folder written by
/// `qloop train --policy decision-transformer`, conditioned on its saved target return.
pub fn load_decision_transformer(weights: Option<&str>) -> Result<DecisionTransformerPolicy> {
    let Some(dir) = weights else {
        bail!(
            "--policy decision-transformer needs --weights DIR (from `qloop train --policy decision-transformer`)"
        );
    };
    DecisionTransformerPolicy::load(dir)
        .with_context(|| format!("loading decision-transformer weights from {dir}"))
}

/// Splits a readout suffix off a learned policy's name: `transformer=mean` is
/// (`transformer`, mean). Other names come back whole (`greedy=joint` is a teacher's name).
pub fn split_readout(name: &str) -> Result<(&str, Option<Readout>)> {
    match name.split_once('=') {
        Some((base, r)) if base == "transformer" || recurrent_kind(base).is_some() => {
            Ok((base, Some(r.parse()?)))
        }
        _ => Ok((name, None)),
    }
}

/// The shipped weights of learned policy `name` (a readout suffix allowed) for the system
/// whose shipped transformer is `model` (e.g. `cavity`): `model` itself for the transformer,
/// `<model>-gru` and `<model>-rnn` for the recurrent networks; `None` where none is shipped
/// or `name` is not a learned policy. A network does not see the target, so a model serves
/// only the system it was trained for.
pub fn shipped_weights(name: &str, model: &str) -> Option<String> {
    let base = split_readout(name).map_or(name, |(b, _)| b);
    let shipped = match base {
        "transformer" => model.to_string(),
        "gru" | "rnn" => format!("{model}-{base}"),
        _ => return None,
    };
    crate::shipped::shipped(&shipped).map(|m| m.name.to_string())
}

/// Builds the policy named `name`; `transformer` loads `weights` ([`load_transformer`]), `rnn`
/// and `gru` load them too ([`load_recurrent`]), and `decision-transformer`
/// ([`load_decision_transformer`]).
pub fn policy_by_name(name: &str, weights: Option<&str>) -> Result<Box<dyn Policy>> {
    let (base, _) = split_readout(name)?;
    if base == "transformer" || recurrent_kind(base).is_some() {
        return Ok(policy_factory(name, weights)?());
    }
    if name == "decision-transformer" {
        return Ok(Box::new(load_decision_transformer(weights)?));
    }
    if weights.is_some() {
        bail!(
            "--weights applies to --policy transformer, rnn, gru and decision-transformer only, not {name:?}"
        );
    }
    let cfg: PolicyConfig = name.parse()?;
    Ok(build(&cfg))
}

/// A factory of fresh copies of policy `name` whose weights (learned policies) are loaded
/// once; see [`policy_by_name`] for the names.
pub fn policy_factory(
    name: &str,
    weights: Option<&str>,
) -> Result<Box<dyn Fn() -> Box<dyn Policy> + Sync>> {
    let (name, readout) = split_readout(name)?;
    if name == "transformer" {
        let mut p = load_transformer(weights)?;
        if let Some(r) = readout {
            p = p.with_readout(r);
        }
        return Ok(Box::new(move || Box::new(p.clone())));
    }
    if let Some(kind) = recurrent_kind(name) {
        let mut p = load_recurrent(kind, weights)?;
        if let Some(r) = readout {
            p = p.with_readout(r);
        }
        return Ok(Box::new(move || Box::new(p.clone())));
    }
    if weights.is_some() {
        bail!("weights apply to learned policies (transformer, rnn, gru), not {name:?}");
    }
    let cfg: PolicyConfig = name.parse()?;
    Ok(Box::new(move || build(&cfg)))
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
    use learning::DatasetConfig;
    use policies::episode::run_episode;

    #[test]
    fn readout_suffixes_split_off_learned_names_only() {
        assert_eq!(
            split_readout("transformer=mean").unwrap(),
            ("transformer", Some(Readout::Mean))
        );
        assert_eq!(
            split_readout("gru=argmax").unwrap(),
            ("gru", Some(Readout::Argmax))
        );
        assert_eq!(
            split_readout("greedy=joint").unwrap(),
            ("greedy=joint", None)
        );
        assert_eq!(split_readout("transformer").unwrap(), ("transformer", None));
        assert!(split_readout("rnn=median").is_err());
    }

    #[test]
    fn the_mean_readout_applies_controls_between_the_bin_centres() {
        // The shipped default model on an episode of its own training distribution.
        let data = DatasetConfig {
            steps: 40,
            ..DatasetConfig::default()
        };
        let spec = data.spec(3, data.initial_bloch(3)).unwrap();
        let bins = data.bins;
        let on_grid = |u: f64| (0..bins.count).any(|k| (bins.centre(k) - u).abs() < 1e-9);
        let mut argmax = policy_by_name("transformer", None).unwrap();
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
}
