//! JSON files of configs and reports, with errors that name the file.

use crate::error::{LearningError, Result};
use serde::Serialize;
use serde::de::DeserializeOwned;
use std::path::Path;

/// Reads and parses the JSON file `path`.
pub fn read<T: DeserializeOwned>(path: &Path) -> Result<T> {
    let text = std::fs::read_to_string(path).map_err(|e| LearningError::io(path, e))?;
    serde_json::from_str(&text).map_err(|e| LearningError::json(path, e))
}

/// Writes `value` as pretty JSON to `path`.
pub fn write<T: Serialize>(path: &Path, value: &T) -> Result<()> {
    let text = serde_json::to_string_pretty(value).map_err(|e| LearningError::json(path, e))?;
    std::fs::write(path, text).map_err(|e| LearningError::io(path, e))
}

/// Parses JSON held in memory; `origin` names it in errors (e.g. `<embedded>`).
pub fn parse<T: DeserializeOwned>(text: &str, origin: &str) -> Result<T> {
    serde_json::from_str(text).map_err(|e| LearningError::json(Path::new(origin), e))
}

/// The configuration of the data a checkpoint was trained on, from its training report: the
/// file [`crate::train::REPORT_FILE`] in `dir` (`None` without one).
pub fn training_data_in(dir: &Path) -> Result<Option<crate::DatasetConfig>> {
    let path = dir.join(crate::train::REPORT_FILE);
    if !path.exists() {
        return Ok(None);
    }
    Ok(read::<crate::TrainReport>(&path)?.data)
}

/// The same from a report held in memory (`None` without one).
pub fn training_data_of(report_json: Option<&str>) -> Result<Option<crate::DatasetConfig>> {
    report_json
        .map(|text| Ok(parse::<crate::TrainReport>(text, "<embedded>")?.data))
        .transpose()
        .map(Option::flatten)
}
