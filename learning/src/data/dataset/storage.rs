//! The dataset in memory ([`Dataset`]: select, join, split) and on disk: safetensors shards
//! plus `metadata.json` ([`Metadata`], [`Dataset::save`], [`Dataset::load`]; the layout is in
//! the module documentation of [`super`]).

use super::config::DatasetConfig;
use crate::error::{LearningError, Result};
use rayon::prelude::*;
use safetensors::tensor::{Dtype, SafeTensors, TensorView};
use serde::{Deserialize, Serialize};
use std::path::Path;

/// The `format` string of [`Metadata`].
pub const FORMAT: &str = "qloop-teacher-v1";

/// Name of the metadata file in a dataset folder.
pub const METADATA_FILE: &str = "metadata.json";

/// One shard's entry in [`Metadata`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ShardInfo {
    /// File name within the dataset folder.
    pub file: String,
    /// Trajectories in the shard.
    pub trajectories: usize,
}

/// The contents of `metadata.json` (see the module documentation).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Metadata {
    /// Always [`FORMAT`].
    pub format: String,
    /// How the data were generated.
    pub config: DatasetConfig,
    /// Number of trajectories.
    pub trajectories: usize,
    /// Steps per trajectory.
    pub steps: usize,
    /// Shards in trajectory order.
    pub shards: Vec<ShardInfo>,
}

/// Teacher trajectories in memory, trajectory-major.
#[derive(Clone, Debug, PartialEq)]
pub struct Dataset {
    /// How the data were generated.
    pub config: DatasetConfig,
    /// Steps per trajectory.
    pub steps: usize,
    /// `[n * 8]`: the initial-state features ([`rho_features`](super::rho_features)).
    pub rho0: Vec<f32>,
    /// `[n * steps * channels]`: record increments (step-major: a step's channels together).
    pub dr: Vec<f32>,
    /// `[n * steps * controls]`: the teacher's controls (step-major).
    pub control: Vec<f32>,
    /// `[n * steps * controls]`: the teacher's bins, each control's by its own bins.
    pub bin: Vec<u32>,
    /// `[n]`: final fidelity of each trajectory under the policy that drove it.
    pub final_fidelity: Vec<f32>,
    /// `[n * steps * controls]`: the controls applied; the teacher's (equal to `control`)
    /// unless a driver drove the episodes.
    pub applied: Vec<f32>,
}

/// The shape of `m` trajectories' per-step values, on disk and in the training batches:
/// `[m, steps]` for one value per step, `[m, steps, per_step]` for several.
pub(crate) fn per_step_shape(m: usize, steps: usize, per_step: usize) -> Vec<usize> {
    if per_step == 1 {
        vec![m, steps]
    } else {
        vec![m, steps, per_step]
    }
}

impl Dataset {
    /// Number of trajectories.
    pub fn len(&self) -> usize {
        self.final_fidelity.len()
    }

    /// Whether there are no trajectories.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Record channels per step.
    pub fn channels(&self) -> usize {
        self.config.channels()
    }

    /// Controls per step.
    pub fn controls(&self) -> usize {
        self.config.controls()
    }

    /// The trajectories `idx` (in that order) as a new dataset.
    pub fn select(&self, idx: &[usize]) -> Dataset {
        let (r, u) = (self.steps * self.channels(), self.steps * self.controls());
        let mut out = Dataset {
            config: self.config.clone(),
            steps: self.steps,
            rho0: Vec::with_capacity(idx.len() * 8),
            dr: Vec::with_capacity(idx.len() * r),
            control: Vec::with_capacity(idx.len() * u),
            bin: Vec::with_capacity(idx.len() * u),
            final_fidelity: Vec::with_capacity(idx.len()),
            applied: Vec::with_capacity(idx.len() * u),
        };
        for &i in idx {
            out.rho0.extend_from_slice(&self.rho0[i * 8..(i + 1) * 8]);
            out.dr.extend_from_slice(&self.dr[i * r..(i + 1) * r]);
            out.control
                .extend_from_slice(&self.control[i * u..(i + 1) * u]);
            out.bin.extend_from_slice(&self.bin[i * u..(i + 1) * u]);
            out.final_fidelity.push(self.final_fidelity[i]);
            out.applied
                .extend_from_slice(&self.applied[i * u..(i + 1) * u]);
        }
        out
    }

    /// The trajectories of `parts` one after another, as one dataset with the first part's
    /// configuration (its `trajectories` the total, its `driver` and `explore` the first among the
    /// parts). An error unless every part has the same system, teacher, time step, steps,
    /// bounds, target and bins: their labels must mean the same thing.
    pub fn concat(parts: &[Dataset]) -> Result<Dataset> {
        let Some(first) = parts.first() else {
            return Err(LearningError::Dataset("no datasets to join".into()));
        };
        let same = |c: &DatasetConfig| DatasetConfig {
            trajectories: 0,
            seed: 0,
            mixed_fraction: 0.0,
            shard_size: 0,
            driver: None,
            explore: None,
            ..c.clone()
        };
        let mut out = first.clone();
        for (k, part) in parts.iter().enumerate().skip(1) {
            if part.steps != first.steps || same(&part.config) != same(&first.config) {
                return Err(LearningError::Dataset(format!(
                    "dataset {} does not match the first one: every part needs the same system, \
                     teacher, dt, steps, bounds, target and bins ({})",
                    k + 1,
                    differences(first, part, &same)
                )));
            }
            out.rho0.extend_from_slice(&part.rho0);
            out.dr.extend_from_slice(&part.dr);
            out.control.extend_from_slice(&part.control);
            out.bin.extend_from_slice(&part.bin);
            out.final_fidelity.extend_from_slice(&part.final_fidelity);
            out.applied.extend_from_slice(&part.applied);
            if out.config.driver.is_none() {
                out.config.driver = part.config.driver.clone();
            }
            if out.config.explore.is_none() {
                out.config.explore = part.config.explore;
            }
        }
        out.config.trajectories = out.len();
        Ok(out)
    }

    /// Splits off the last `ceil(fraction * n)` trajectories (at least one when `fraction > 0`
    /// and `n >= 2`) as a validation set: `(train, validation)`.
    pub fn split(&self, fraction: f64) -> (Dataset, Dataset) {
        let n = self.len();
        let mut v = ((fraction.clamp(0.0, 1.0)) * n as f64).ceil() as usize;
        if n >= 2 {
            v = v.min(n - 1);
        }
        let idx: Vec<usize> = (0..n).collect();
        (self.select(&idx[..n - v]), self.select(&idx[n - v..]))
    }

    /// Mean final fidelity of the teacher over the trajectories.
    pub fn mean_final_fidelity(&self) -> f64 {
        self.final_fidelity.iter().map(|&f| f as f64).sum::<f64>() / self.len().max(1) as f64
    }

    /// Writes `metadata.json` and the shards into `dir` (created if missing).
    pub fn save(&self, dir: impl AsRef<Path>) -> Result<Metadata> {
        let dir = dir.as_ref();
        std::fs::create_dir_all(dir).map_err(|e| LearningError::io(dir, e))?;
        let (n, t) = (self.len(), self.steps);
        let size = self.config.shard_size.max(1);
        // Shards are independent files: written in parallel.
        let shards = (0..n.div_ceil(size))
            .into_par_iter()
            .map(|j| self.write_shard(dir, j, j * size, ((j + 1) * size).min(n)))
            .collect::<Result<Vec<_>>>()?;
        let meta = Metadata {
            format: FORMAT.to_string(),
            config: self.config.clone(),
            trajectories: n,
            steps: t,
            shards,
        };
        let path = dir.join(METADATA_FILE);
        let text =
            serde_json::to_string_pretty(&meta).map_err(|e| LearningError::json(&path, e))?;
        std::fs::write(&path, text).map_err(|e| LearningError::io(&path, e))?;
        Ok(meta)
    }

    /// Writes trajectories `start..end` as shard `j` into `dir`.
    fn write_shard(&self, dir: &Path, j: usize, start: usize, end: usize) -> Result<ShardInfo> {
        let t = self.steps;
        let (c, k) = (self.channels(), self.controls());
        let (r, u) = (t * c, t * k);
        let m = end - start;
        let file = format!("shard-{j:05}.safetensors");
        let path = dir.join(&file);
        let rho0 = f32_bytes(&self.rho0[start * 8..end * 8]);
        let dr = f32_bytes(&self.dr[start * r..end * r]);
        let control = f32_bytes(&self.control[start * u..end * u]);
        let bin: Vec<u8> = self.bin[start * u..end * u]
            .iter()
            .flat_map(|b| b.to_le_bytes())
            .collect();
        let fid = f32_bytes(&self.final_fidelity[start..end]);
        let st = |e: safetensors::SafeTensorError| LearningError::Safetensors {
            path: path.display().to_string(),
            reason: e.to_string(),
        };
        let mut views = vec![
            (
                "rho0",
                TensorView::new(Dtype::F32, vec![m, 8], &rho0).map_err(st)?,
            ),
            (
                "dr",
                TensorView::new(Dtype::F32, per_step_shape(m, t, c), &dr).map_err(st)?,
            ),
            (
                "control",
                TensorView::new(Dtype::F32, per_step_shape(m, t, k), &control).map_err(st)?,
            ),
            (
                "bin",
                TensorView::new(Dtype::U32, per_step_shape(m, t, k), &bin).map_err(st)?,
            ),
            (
                "final_fidelity",
                TensorView::new(Dtype::F32, vec![m], &fid).map_err(st)?,
            ),
        ];
        let applied;
        if self.config.driven() {
            applied = f32_bytes(&self.applied[start * u..end * u]);
            views.push((
                "applied",
                TensorView::new(Dtype::F32, per_step_shape(m, t, k), &applied).map_err(st)?,
            ));
        }
        safetensors::tensor::serialize_to_file(views, None, &path).map_err(st)?;
        Ok(ShardInfo {
            file,
            trajectories: m,
        })
    }

    /// Reads a dataset folder written by [`Dataset::save`], checking shapes and dtypes.
    pub fn load(dir: impl AsRef<Path>) -> Result<Dataset> {
        let dir = dir.as_ref();
        let path = dir.join(METADATA_FILE);
        let text = std::fs::read_to_string(&path).map_err(|e| LearningError::io(&path, e))?;
        let meta: Metadata =
            serde_json::from_str(&text).map_err(|e| LearningError::json(&path, e))?;
        if meta.format != FORMAT {
            return Err(LearningError::Dataset(format!(
                "{} has format {:?}, expected {FORMAT:?}",
                path.display(),
                meta.format
            )));
        }
        let t = meta.steps;
        meta.config.control_bins().validate()?;
        let (c, k) = (meta.config.channels(), meta.config.controls());
        let mut out = Dataset {
            config: meta.config.clone(),
            steps: t,
            rho0: Vec::new(),
            dr: Vec::new(),
            control: Vec::new(),
            bin: Vec::new(),
            final_fidelity: Vec::new(),
            applied: Vec::new(),
        };
        for shard in &meta.shards {
            let path = dir.join(&shard.file);
            let bytes = std::fs::read(&path).map_err(|e| LearningError::io(&path, e))?;
            let st = SafeTensors::deserialize(&bytes).map_err(|e| LearningError::Safetensors {
                path: path.display().to_string(),
                reason: e.to_string(),
            })?;
            let m = shard.trajectories;
            let get = |name: &str, dtype: Dtype, shape: Vec<usize>| -> Result<&[u8]> {
                let view = st.tensor(name).map_err(|e| LearningError::Safetensors {
                    path: path.display().to_string(),
                    reason: e.to_string(),
                })?;
                if view.dtype() != dtype || view.shape() != shape.as_slice() {
                    return Err(LearningError::Dataset(format!(
                        "{}: tensor {name} is {:?} {:?}, expected {dtype:?} {shape:?}",
                        path.display(),
                        view.dtype(),
                        view.shape()
                    )));
                }
                Ok(view.data())
            };
            out.rho0
                .extend(f32_from(get("rho0", Dtype::F32, vec![m, 8])?));
            out.dr
                .extend(f32_from(get("dr", Dtype::F32, per_step_shape(m, t, c))?));
            out.control.extend(f32_from(get(
                "control",
                Dtype::F32,
                per_step_shape(m, t, k),
            )?));
            out.bin.extend(
                get("bin", Dtype::U32, per_step_shape(m, t, k))?
                    .chunks_exact(4)
                    .map(|c| u32::from_le_bytes([c[0], c[1], c[2], c[3]])),
            );
            out.final_fidelity
                .extend(f32_from(get("final_fidelity", Dtype::F32, vec![m])?));
            if meta.config.driven() {
                out.applied.extend(f32_from(get(
                    "applied",
                    Dtype::F32,
                    per_step_shape(m, t, k),
                )?));
            } else {
                let start = out.control.len() - m * t * k;
                out.applied.extend_from_slice(&out.control[start..]);
            }
        }
        if out.len() != meta.trajectories {
            return Err(LearningError::Dataset(format!(
                "metadata announces {} trajectories, shards hold {}",
                meta.trajectories,
                out.len()
            )));
        }
        if let Some(&b) = out
            .bin
            .iter()
            .find(|&&b| b as usize >= out.config.bins.count)
        {
            // Every control has as many bins as the first (`ControlBins::validate`).
            return Err(LearningError::Dataset(format!(
                "bin {b} out of range for {} bins",
                out.config.bins.count
            )));
        }
        Ok(out)
    }
}

/// What differs between two datasets' configurations (as `same` compares them) and steps, one
/// `field: first vs this one` each; a model file's system by its name.
fn differences(
    first: &Dataset,
    part: &Dataset,
    same: &dyn Fn(&DatasetConfig) -> DatasetConfig,
) -> String {
    let mut out = Vec::new();
    // The configurations' steps are listed below with the rest.
    if first.steps != part.steps && first.config.steps == part.config.steps {
        out.push(format!("steps: {} vs {}", first.steps, part.steps));
    }
    let value = |c: &DatasetConfig| {
        let mut v = serde_json::to_value(same(c)).unwrap_or_default();
        // A model file's system: its name, not its operators.
        if let Some(custom) = v.get_mut("custom")
            && let Some(name) = custom.get("name").cloned()
        {
            *custom = name;
        }
        v
    };
    let (a, b) = (value(&first.config), value(&part.config));
    if let (Some(a), Some(b)) = (a.as_object(), b.as_object()) {
        for (key, x) in a {
            let y = b.get(key).unwrap_or(&serde_json::Value::Null);
            if x != y {
                out.push(format!("{key}: {x} vs {y}"));
            }
        }
        for (key, y) in b.iter().filter(|(key, _)| !a.contains_key(*key)) {
            out.push(format!("{key}: null vs {y}"));
        }
    }
    if out.is_empty() {
        // Equal as JSON yet not equal: the operators of two model files of one name.
        out.push("the model files' operators".into());
    }
    out.join("; ")
}

fn f32_bytes(x: &[f32]) -> Vec<u8> {
    x.iter().flat_map(|v| v.to_le_bytes()).collect()
}

fn f32_from(bytes: &[u8]) -> impl Iterator<Item = f32> + '_ {
    bytes
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
}
