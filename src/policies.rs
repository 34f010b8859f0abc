//! Policies by name for the commands: every analytic policy of `controller-node` plus the
//! trained transformer (`transformer`: the shipped default model, another shipped model, or a
//! checkpoint folder written by `qloop train`) and the Ising chain's decision transformer
//! (`decision-transformer`, a folder written by `qloop train --policy decision-transformer`).

use crate::shipped::{DEFAULT_MODEL, SHIPPED, shipped};
use anyhow::{Context, Result, bail};
use controller_node::Policy;
use controller_node::policies::{PolicyConfig, build};
use learning::{DecisionTransformerPolicy, TransformerPolicy};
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

/// Builds the policy named `name`; `transformer` loads `weights` ([`load_transformer`]),
/// `decision-transformer` too ([`load_decision_transformer`]).
pub fn policy_by_name(name: &str, weights: Option<&str>) -> Result<Box<dyn Policy>> {
    if name == "transformer" {
        return Ok(Box::new(load_transformer(weights)?));
    }
    if name == "decision-transformer" {
        return Ok(Box::new(load_decision_transformer(weights)?));
    }
    if weights.is_some() {
        bail!(
            "--weights applies to --policy transformer or decision-transformer only, not {name:?}"
        );
    }
    let cfg: PolicyConfig = name.parse()?;
    Ok(build(&cfg))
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
