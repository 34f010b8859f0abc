//! Policies by name for the commands: every analytic policy of `controller-node` plus the
//! trained transformer (`transformer`, weights from a checkpoint folder).

use anyhow::{Context, Result, bail};
use controller_node::Policy;
use controller_node::policies::{PolicyConfig, build};
use learning::TransformerPolicy;
use std::path::Path;

/// Builds the policy named `name`; `transformer` loads `weights` (a folder written by
/// `qloop train`).
pub fn policy_by_name(name: &str, weights: Option<&Path>) -> Result<Box<dyn Policy>> {
    if name == "transformer" {
        let Some(dir) = weights else {
            bail!("--policy transformer needs --weights DIR (a folder written by `qloop train`)")
        };
        return Ok(Box::new(TransformerPolicy::load(dir).with_context(
            || format!("loading transformer weights from {}", dir.display()),
        )?));
    }
    let cfg: PolicyConfig = name.parse()?;
    Ok(build(&cfg))
}
