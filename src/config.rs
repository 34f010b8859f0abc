//! Optional TOML configs under command-line flags.
//!
//! Every subcommand's options are one serde struct whose fields are `Option`s (defaults are
//! applied after merging, so a default never hides a value from the file). A flag given on the
//! command line wins over the file; the file wins over the built-in default.

use anyhow::{Context, Result, bail};
use serde::Serialize;
use serde::de::DeserializeOwned;
use serde_json::Value;
use std::path::Path;

/// Merges the TOML file at `path` (if any) under the flags in `cli`.
pub fn merge_with_file<T: Serialize + DeserializeOwned>(cli: &T, path: Option<&Path>) -> Result<T> {
    let Some(path) = path else {
        return Ok(serde_json::from_value(serde_json::to_value(cli)?)?);
    };
    let text = std::fs::read_to_string(path)
        .with_context(|| format!("reading config {}", path.display()))?;
    let file: toml::Table =
        toml::from_str(&text).with_context(|| format!("parsing config {}", path.display()))?;
    let mut merged = serde_json::to_value(file)?;
    let Value::Object(flags) = serde_json::to_value(cli)? else {
        bail!("options do not serialise to a table");
    };
    let Value::Object(target) = &mut merged else {
        bail!("config {} is not a table", path.display());
    };
    if let Some(unknown) = target.keys().find(|k| !flags.contains_key(*k)) {
        let known: Vec<&String> = flags.keys().collect();
        bail!(
            "unknown option {unknown:?} in config {} (known: {known:?})",
            path.display()
        );
    }
    for (key, value) in flags {
        let given = match &value {
            Value::Null | Value::Bool(false) => false,
            Value::Array(a) => !a.is_empty(),
            _ => true,
        };
        if given || !target.contains_key(&key) {
            target.insert(key, value);
        }
    }
    serde_json::from_value(merged)
        .with_context(|| format!("invalid option in config {}", path.display()))
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde::Deserialize;

    #[derive(Serialize, Deserialize, Debug, PartialEq)]
    struct Opts {
        steps: Option<usize>,
        eta: Option<f64>,
        json: bool,
        n: Vec<usize>,
    }

    #[test]
    fn flags_override_file_and_file_fills_the_rest() {
        let dir = std::env::temp_dir().join(format!("qloop-config-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let f = dir.join("c.toml");
        std::fs::write(&f, "steps = 10\neta = 0.5\nn = [4, 6]\n").unwrap();
        let cli = Opts {
            steps: Some(20),
            eta: None,
            json: true,
            n: vec![],
        };
        let got = merge_with_file(&cli, Some(&f)).unwrap();
        assert_eq!(
            got,
            Opts {
                steps: Some(20),
                eta: Some(0.5),
                json: true,
                n: vec![4, 6]
            }
        );
        std::fs::write(&f, "stepz = 10\n").unwrap();
        let err = merge_with_file(&cli, Some(&f)).unwrap_err();
        assert!(format!("{err:#}").contains("stepz"), "{err:#}");
        std::fs::remove_dir_all(&dir).ok();
    }
}
