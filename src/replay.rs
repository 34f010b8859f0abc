//! Replay and resim with every policy the registry knows, learned ones included:
//! [`recordings::replay`] with [`learning::policy_by_name`] as the policy builder.

use recordings::Recording;
pub use recordings::replay::{
    Comparison, Divergence, RecordedEpisode, RecordedRun, ReplayError, ShadowDisagreement,
    episodes, read_run, resim, shadow_disagreement,
};

/// Replays every episode of `rec` through the policy named `policy` (default: the recorded
/// controller's id) with `weights` for a learned one, and compares its controls with the
/// applied ones: equal bits when `tolerance` is 0, else `|diff| <= tolerance`.
pub fn replay(
    rec: &Recording,
    policy: Option<&str>,
    weights: Option<&str>,
    tolerance: f64,
) -> Result<Comparison, ReplayError> {
    recordings::replay::replay(
        rec,
        policy,
        &|name| learning::policy_by_name(name, weights),
        tolerance,
    )
}
