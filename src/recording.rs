//! MCAP recordings in the commands: opening and closing a node's own recording with its
//! metadata, and reading one for `inspect`, `replay`, `resim` and `play`, which refuse a
//! damaged or truncated file unless given `--allow-damaged`.

use anyhow::{Context, Result, anyhow};
use clap::Args;
use physics::EpisodeSpec;
use recordings::{CODE_VERSION, Damage, McapLog, Recording, SharedLog, read_recording};
use serde::{Deserialize, Serialize};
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

/// `--allow-damaged`, the same on every command that reads a recording.
#[derive(Args, Clone, Copy, Debug, Default, Serialize, Deserialize)]
pub struct DamageArgs {
    /// Use a damaged or truncated recording up to its first damage (the chunks before the
    /// first one that fails its CRC or is cut off, the records before the first that does not
    /// parse; every message when only the summary is damaged), still reporting the damage.
    /// Without it such a file makes the command exit 1 naming the damage (inspect first
    /// prints its summary of what precedes it). Input that is not MCAP is an error either way.
    #[arg(long = "allow-damaged")]
    #[serde(default)]
    pub allow_damaged: bool,
}

/// Reads `file` and refuses it if it is damaged, unless `allow.allow_damaged`: then the
/// messages before the damage are used and the damage is logged as a warning.
pub fn read_checked(file: &Path, allow: DamageArgs) -> Result<Recording> {
    let rec = read_recording(file)?;
    match &rec.damage {
        Some(d) if !allow.allow_damaged => Err(damaged(file, d, rec.messages.len())),
        Some(d) => {
            tracing::warn!(
                file = %file.display(),
                used = rec.messages.len(),
                damage = %d,
                "damaged recording: using the messages before the damage (--allow-damaged)"
            );
            Ok(rec)
        }
        None => Ok(rec),
    }
}

/// The error for a damaged `file` whose first `readable` messages precede `damage`.
pub fn damaged(file: &Path, damage: &Damage, readable: usize) -> anyhow::Error {
    let what = if damage.in_summary {
        format!("its {readable} messages are intact")
    } else {
        format!("{readable} messages precede the damage")
    };
    anyhow!(
        "{}: damaged recording, {damage}; {what}: --allow-damaged uses them, `qloop inspect --recover {}` writes a repaired copy",
        file.display(),
        file.display()
    )
}
