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

/// Merges the TOML file at `path` (if any) under the flags in `cli`. A value in the file
/// that is not a finite number where a number belongs (TOML has `nan` and `inf`), or that does
/// not fit its option, is an error naming the option and the file. Float flags are parsed
/// with [`crate::flags::finite`], so `cli` holds no NaN (which JSON would turn into "unset").
pub fn merge_with_file<T: Serialize + DeserializeOwned>(cli: &T, path: Option<&Path>) -> Result<T> {
    let Some(path) = path else {
        return Ok(serde_json::from_value(serde_json::to_value(cli)?)?);
    };
    let text = std::fs::read_to_string(path)
        .with_context(|| format!("reading config {}", path.display()))?;
    let file: toml::Table =
        toml::from_str(&text).with_context(|| format!("parsing config {}", path.display()))?;
    if let Some((key, v)) = file.iter().find_map(|(k, v)| non_finite(v).map(|x| (k, x))) {
        bail!(
            "invalid value {v} for {key} in config {}: must be a finite number",
            path.display()
        );
    }
    let mut merged = serde_json::to_value(&file)?;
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
    let mut from_file = Vec::new();
    for (key, value) in &flags {
        let given = match value {
            Value::Null | Value::Bool(false) => false,
            Value::Array(a) => !a.is_empty(),
            _ => true,
        };
        if given || !target.contains_key(key) {
            target.insert(key.clone(), value.clone());
        } else {
            from_file.push(key.clone());
        }
    }
    serde_json::from_value::<T>(merged.clone()).map_err(|e| {
        // Name the first option of the file that does not fit on its own.
        let culprit = from_file.iter().find_map(|key| {
            let mut one = flags.clone();
            one.insert(key.clone(), merged[key].clone());
            serde_json::from_value::<T>(Value::Object(one))
                .err()
                .map(|e| (key, e))
        });
        match culprit {
            Some((key, e)) => anyhow::anyhow!(
                "invalid value {} for {key} in config {}: {e}",
                merged[key],
                path.display()
            ),
            None => anyhow::anyhow!("invalid option in config {}: {e}", path.display()),
        }
    })
}

/// The first non-finite float in a TOML value (nested arrays and tables included).
fn non_finite(v: &toml::Value) -> Option<f64> {
    match v {
        toml::Value::Float(f) if !f.is_finite() => Some(*f),
        toml::Value::Array(a) => a.iter().find_map(non_finite),
        toml::Value::Table(t) => t.values().find_map(non_finite),
        _ => None,
    }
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

    #[test]
    fn non_finite_and_ill_typed_file_values_are_refused_by_name() {
        let dir = std::env::temp_dir().join(format!("qloop-config-bad-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let f = dir.join("c.toml");
        let cli = Opts {
            steps: None,
            eta: None,
            json: false,
            n: vec![],
        };
        for (text, key, what) in [
            ("eta = nan\n", "eta", "finite"),
            ("eta = -inf\n", "eta", "finite"),
            ("steps = 1e9\n", "steps", "1000000000"),
            ("eta = 0.5\nsteps = -3\n", "steps", "-3"),
            ("n = [4, nan]\n", "n", "finite"),
        ] {
            std::fs::write(&f, text).unwrap();
            let err = format!("{:#}", merge_with_file(&cli, Some(&f)).unwrap_err());
            assert!(err.contains(key) && err.contains(what), "{text}: {err}");
            assert!(err.contains("c.toml"), "{err}");
        }
        std::fs::remove_dir_all(&dir).ok();
    }
}
