//! Opening and closing a node's own MCAP recording with its metadata.

use anyhow::{Context, Result};
use physics::EpisodeSpec;
use recordings::{CODE_VERSION, McapLog, SharedLog};
use std::collections::BTreeMap;
use std::path::Path;

/// Creates `path` and writes the metadata of a run: code version, run id, seed and every
/// episode's spec (as JSON).
pub fn open_log(path: &Path, specs: &[EpisodeSpec], run: &str) -> Result<SharedLog> {
    let mut log =
        McapLog::create(path).with_context(|| format!("creating recording {}", path.display()))?;
    let mut meta = BTreeMap::new();
    meta.insert("code_version".to_string(), CODE_VERSION.to_string());
    meta.insert("run".to_string(), run.to_string());
    if let Some(first) = specs.first() {
        meta.insert("seed".to_string(), first.seed.to_string());
        meta.insert("model".to_string(), first.model.name().to_string());
    }
    meta.insert("episodes".to_string(), specs.len().to_string());
    log.metadata("qloop", meta)?;
    for spec in specs {
        let mut m = BTreeMap::new();
        m.insert("spec".to_string(), serde_json::to_string(spec)?);
        log.metadata(&format!("episode-{}", spec.episode), m)?;
    }
    Ok(log.shared())
}

/// Writes the summary of a shared log (later writes by other holders fail and are logged).
pub fn finish_log(log: SharedLog) -> Result<()> {
    log.finish()?;
    Ok(())
}
