//! Checkpoints: the three files a training run writes and a policy loads, for every network.
//!
//! A checkpoint folder holds the network's configuration as JSON, its weights as safetensors
//! (the tensor names of the network's `names` table) and the training report as JSON; the
//! file names are a [`Layout`]. [`Checkpoint`] reads them from a folder or from bytes held in
//! memory (the shipped models embedded in the binary) and [`save`] writes them; the networks'
//! `load`, `from_bytes` and the training loops' savers go through these two. The report of a
//! supervised run is a [`TrainReport`] (whose `data` tells a served policy which episodes it
//! was trained for); the refinement loop of the decision transformer writes its own report.

use crate::DTYPE;
use crate::data::dataset::DatasetConfig;
use crate::error::{LearningError, Result};
use candle_core::{Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::path::Path;

/// The weight of a layer under its prefix (candle-nn's [`candle_nn::Linear`] and
/// [`candle_nn::Embedding`] name theirs so).
pub const WEIGHT: &str = "weight";
/// The bias of a layer under its prefix.
pub const BIAS: &str = "bias";

/// The tensor name `prefix.leaf`.
pub fn join(prefix: &str, leaf: &str) -> String {
    format!("{prefix}.{leaf}")
}

/// Named tensors, as read from a safetensors file.
pub type Tensors = HashMap<String, Tensor>;

/// Where the three files of a checkpoint folder are.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Layout {
    /// The network's configuration (JSON).
    pub config: &'static str,
    /// The weights (safetensors).
    pub weights: &'static str,
    /// The training report (JSON); optional when loading.
    pub report: &'static str,
}

impl Layout {
    /// The folders of the transformer and the recurrent networks (`qloop train`).
    pub const SUPERVISED: Layout = Layout {
        config: "model.json",
        weights: "model.safetensors",
        report: "train.json",
    };
    /// The folders of the decision transformer (`qloop train --policy decision-transformer`).
    pub const DECISION: Layout = Layout {
        config: "decision-transformer.json",
        weights: "model.safetensors",
        report: "train.json",
    };
}

/// A network configuration as a checkpoint stores it.
pub trait NetConfig: Serialize + DeserializeOwned {
    /// Checks that the values are consistent (a checkpoint is refused otherwise).
    fn check(&self) -> Result<()>;
}

/// A checkpoint in memory: the network's configuration (checked), its weights by name and the
/// training report's JSON when there is one.
#[derive(Clone, Debug)]
pub struct Checkpoint<C> {
    /// The network's configuration.
    pub config: C,
    /// The weights, on the CPU.
    pub tensors: Tensors,
    /// The training report as JSON text (`None` without a report file).
    pub report: Option<String>,
    /// Where the report was read from (its file, or `<embedded>`), for errors.
    report_origin: String,
}

/// The origin of checkpoints held in memory.
const EMBEDDED: &str = "<embedded>";

impl<C: NetConfig> Checkpoint<C> {
    /// Reads the folder `dir` laid out as `layout` (the report only if present).
    pub fn read(dir: &Path, layout: Layout) -> Result<Self> {
        let config: C = read_json(&dir.join(layout.config))?;
        config.check()?;
        let tensors = read_tensors(&dir.join(layout.weights))?;
        let path = dir.join(layout.report);
        let report = if path.exists() {
            Some(std::fs::read_to_string(&path).map_err(|e| LearningError::io(&path, e))?)
        } else {
            None
        };
        Ok(Self {
            config,
            tensors,
            report,
            report_origin: path.display().to_string(),
        })
    }

    /// A checkpoint held in memory: the three files' contents (e.g. embedded in a binary).
    pub fn from_bytes(
        config_json: &str,
        weights: &[u8],
        report_json: Option<&str>,
    ) -> Result<Self> {
        let config: C = parse_json(config_json, EMBEDDED)?;
        config.check()?;
        Ok(Self {
            config,
            tensors: parse_tensors(weights)?,
            report: report_json.map(str::to_string),
            report_origin: EMBEDDED.into(),
        })
    }

    /// How the training data were generated, from a [`TrainReport`] (`None` without a report
    /// or without the data's configuration in it).
    pub fn training_data(&self) -> Result<Option<DatasetConfig>> {
        match &self.report {
            None => Ok(None),
            Some(text) => Ok(parse_json::<TrainReport>(text, &self.report_origin)?.data),
        }
    }

    /// A [`VarBuilder`] over the weights (on the CPU, in [`DTYPE`]), for a candle network.
    pub fn var_builder(&self) -> VarBuilder<'static> {
        VarBuilder::from_tensors(self.tensors.clone(), DTYPE, &Device::Cpu)
    }
}

/// Writes a checkpoint into `dir` (created if needed) laid out as `layout`: the variables of
/// `varmap`, `config` and `report` as pretty JSON.
pub fn save<C: Serialize, R: Serialize>(
    dir: &Path,
    layout: Layout,
    varmap: &VarMap,
    config: &C,
    report: &R,
) -> Result<()> {
    std::fs::create_dir_all(dir).map_err(|e| LearningError::io(dir, e))?;
    varmap.save(dir.join(layout.weights))?;
    write_json(&dir.join(layout.config), config)?;
    write_json(&dir.join(layout.report), report)
}

/// One evaluation point of a supervised training run.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EvalPoint {
    /// Optimiser steps so far.
    pub step: u64,
    /// Epochs started so far (1 in the first epoch).
    pub epoch: usize,
    /// Mean training loss of the steps since the previous point.
    pub train_loss: f64,
    /// Validation loss (mean cross-entropy per control).
    pub val_loss: f64,
    /// Seconds since training began.
    pub seconds: f64,
}

/// What a supervised training run did: the report file of its checkpoints.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TrainReport {
    /// Validation loss of the initial weights.
    pub initial_val_loss: f64,
    /// The evaluation points, in order.
    pub curve: Vec<EvalPoint>,
    /// Index into `curve` of the best validation loss (whose weights were kept).
    pub best: Option<usize>,
    /// Optimiser steps taken.
    pub steps: u64,
    /// Mean wall time of one optimiser step (forward, backward, clip, update), ms.
    pub step_ms: f64,
    /// Why training stopped: `epochs`, `patience`, `time` (`max_seconds`) or `steps`
    /// (`max_steps`).
    pub stopped: String,
    /// Threads of the training pool.
    pub threads: usize,
    /// How the training data were generated (teacher, eta, eps, dt, target, ...); serving
    /// checks an episode's target and time step against it.
    #[serde(default)]
    pub data: Option<DatasetConfig>,
}

impl TrainReport {
    /// The best validation loss reached (the initial one if no point improved on it).
    pub fn best_val_loss(&self) -> f64 {
        match self.best {
            Some(i) => self.curve[i].val_loss,
            None => self.initial_val_loss,
        }
    }
}

/// Reads and parses the JSON file `path`.
pub(crate) fn read_json<T: DeserializeOwned>(path: &Path) -> Result<T> {
    let text = std::fs::read_to_string(path).map_err(|e| LearningError::io(path, e))?;
    serde_json::from_str(&text).map_err(|e| LearningError::json(path, e))
}

/// Writes `value` as pretty JSON to `path`.
pub(crate) fn write_json<T: Serialize>(path: &Path, value: &T) -> Result<()> {
    let text = serde_json::to_string_pretty(value).map_err(|e| LearningError::json(path, e))?;
    std::fs::write(path, text).map_err(|e| LearningError::io(path, e))
}

/// Parses JSON held in memory; `origin` names it in errors (e.g. `<embedded>`).
pub(crate) fn parse_json<T: DeserializeOwned>(text: &str, origin: &str) -> Result<T> {
    serde_json::from_str(text).map_err(|e| LearningError::json(Path::new(origin), e))
}

/// The tensors of the safetensors file `path`, on the CPU.
pub fn read_tensors(path: &Path) -> Result<Tensors> {
    if !path.is_file() {
        return Err(LearningError::io(
            path,
            std::io::Error::new(std::io::ErrorKind::NotFound, "no weights file"),
        ));
    }
    Ok(candle_core::safetensors::load(path, &Device::Cpu)?)
}

/// The tensors of safetensors bytes, on the CPU.
pub fn parse_tensors(bytes: &[u8]) -> Result<Tensors> {
    Ok(candle_core::safetensors::load_buffer(bytes, &Device::Cpu)?)
}

/// The variables of `varmap` by name.
pub fn tensors_of_varmap(varmap: &VarMap) -> Result<Tensors> {
    Ok(varmap
        .data()
        .lock()
        .map_err(|_| LearningError::Config("the VarMap lock is poisoned".into()))?
        .iter()
        .map(|(k, v)| (k.clone(), v.as_tensor().clone()))
        .collect())
}

/// The weight `name` of `map` as f32 values (row-major), checked to have `shape`.
pub fn f32_weights(map: &Tensors, name: &str, shape: &[usize]) -> Result<Vec<f32>> {
    let t = map
        .get(name)
        .ok_or_else(|| LearningError::Config(format!("weight {name} is missing")))?;
    if t.dims() != shape {
        return Err(LearningError::Config(format!(
            "weight {name} has shape {:?}, expected {shape:?}",
            t.dims()
        )));
    }
    Ok(t.flatten_all()?
        .to_dtype(candle_core::DType::F32)?
        .to_vec1::<f32>()?)
}
