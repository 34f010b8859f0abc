//! Generation: each trajectory run under the teacher, or under a driver (or the explored
//! teacher) while the teacher labels it ([`generate`], [`generate_driven`]), on rayon's pool.

use super::config::{DatasetConfig, DriverFactory};
use super::features::rho_features;
use super::storage::Dataset;
use crate::error::{LearningError, Result};
use indicatif::{ProgressBar, ProgressStyle};
use physics::Controls;
use physics::{EpisodeSpec, State};
use policies::build;
use policies::episode::run_episode;
use policies::{Explored, Observation, Policy, PolicyError};
use rayon::prelude::*;

/// One generated trajectory.
struct Trajectory {
    rho0: [f32; 8],
    dr: Vec<f32>,
    control: Vec<f32>,
    bin: Vec<u32>,
    final_fidelity: f32,
    applied: Vec<f32>,
}

/// A driven episode's policy: the driver's controls are applied, the teacher (fed the same
/// record and the applied controls, so its filter tracks the driven state) labels each step.
struct Labelled {
    driver: Box<dyn Policy>,
    teacher: Box<dyn Policy>,
    /// The teacher's answers, row-major (one value per control).
    labels: Vec<f64>,
}

impl Policy for Labelled {
    fn name(&self) -> &str {
        self.driver.name()
    }

    fn reset(&mut self, spec: &EpisodeSpec) -> std::result::Result<(), PolicyError> {
        self.labels.clear();
        self.teacher.reset(spec)?;
        self.driver.reset(spec)
    }

    fn act(&mut self, obs: &Observation<'_>) -> std::result::Result<f64, PolicyError> {
        self.act_controls(obs).map(|c| c.first())
    }

    fn act_controls(
        &mut self,
        obs: &Observation<'_>,
    ) -> std::result::Result<Controls, PolicyError> {
        self.labels
            .extend_from_slice(&self.teacher.act_controls(obs)?);
        self.driver.act_controls(obs)
    }

    fn several_controls(&self) -> bool {
        self.driver.several_controls() && self.teacher.several_controls()
    }
}

fn trajectory(
    cfg: &DatasetConfig,
    driver: Option<&DriverFactory<'_>>,
    i: usize,
) -> Result<Trajectory> {
    let r = cfg.initial_bloch(i as u64);
    let spec = cfg.spec(i as u64, r)?;
    let rho0 = rho_features(&State::from_bloch(r)?)?;
    let mut teacher = build(&cfg.teacher);
    let driver = match (driver, &cfg.explore) {
        (None, None) => None,
        (Some(make), None) => Some(make()),
        (make, Some(explore)) => {
            let inner = make.map_or_else(|| build(&cfg.teacher), |make| make());
            Some(Box::new(Explored::new(inner, *explore)?) as Box<dyn Policy>)
        }
    };
    let (run, labels) = match driver {
        None => {
            let run = run_episode(&spec, teacher.as_mut())?;
            let labels = run.controls.clone();
            (run, labels)
        }
        Some(driver) => {
            let mut both = Labelled {
                driver,
                teacher,
                labels: Vec::with_capacity(cfg.steps * cfg.controls()),
            };
            let run = run_episode(&spec, &mut both)?;
            (run, both.labels)
        }
    };
    let grid = cfg.control_bins();
    let k = grid.controls();
    Ok(Trajectory {
        rho0,
        dr: run.dr.iter().flatten().map(|&d| d as f32).collect(),
        control: labels.iter().map(|&c| c as f32).collect(),
        // Value j of a row-major step is control j % k's.
        bin: labels
            .iter()
            .enumerate()
            .map(|(j, &c)| grid.of(j % k).index(c) as u32)
            .collect(),
        final_fidelity: run.final_fidelity() as f32,
        applied: run.controls.iter().map(|&c| c as f32).collect(),
    })
}

/// Generates the dataset of `cfg` on rayon's pool (all cores unless configured otherwise),
/// with a progress bar on stderr when `progress` is set. The result does not depend on the
/// number of threads.
pub fn generate(cfg: &DatasetConfig, progress: bool) -> Result<Dataset> {
    generate_driven(cfg, None, progress)
}

/// [`generate_driven`] with every trajectory stepped alone, never on the batched path (which
/// gives the same data, faster, where it serves: the bare qubit or the cavity under the greedy
/// teacher).
pub fn generate_one_by_one(
    cfg: &DatasetConfig,
    driver: Option<&DriverFactory<'_>>,
    progress: bool,
) -> Result<Dataset> {
    generate_with(cfg, driver, progress, false)
}

/// [`generate`], with the episodes driven by a policy from `driver` (one per trajectory)
/// while the teacher labels them (the module documentation's driven datasets). `driver` must
/// be given exactly when `cfg.driver` names one. Deterministic when the driver is.
pub fn generate_driven(
    cfg: &DatasetConfig,
    driver: Option<&DriverFactory<'_>>,
    progress: bool,
) -> Result<Dataset> {
    generate_with(cfg, driver, progress, true)
}

fn generate_with(
    cfg: &DatasetConfig,
    driver: Option<&DriverFactory<'_>>,
    progress: bool,
    batched: bool,
) -> Result<Dataset> {
    cfg.validate()?;
    if driver.is_some() != cfg.driver.is_some() {
        return Err(LearningError::Config(
            "a driven dataset needs both the driver policy and its name in the config".into(),
        ));
    }
    // The teacher serves the setup (or says why not) before any work starts, and a teacher
    // that solves a table per setup (optimal) solves it once, here, not on every thread.
    build(&cfg.teacher)
        .reset(&cfg.spec(0, cfg.initial_bloch(0))?)
        .map_err(|e| LearningError::Config(format!("teacher {}: {e}", cfg.teacher)))?;
    let n = cfg.trajectories;
    let bar = if progress {
        let bar = ProgressBar::new(n as u64);
        if let Ok(style) = ProgressStyle::with_template(
            "{msg} [{elapsed_precise}] {wide_bar} {pos}/{len} ({per_sec}, eta {eta})",
        ) {
            bar.set_style(style);
        }
        let explore = cfg
            .explore
            .map(|e| {
                format!(
                    ", exploring {} per {} steps ({:?})",
                    e.probability, e.every, e.draw
                )
            })
            .unwrap_or_default();
        bar.set_message(match &cfg.driver {
            None => format!("teacher {}{explore}", cfg.teacher),
            Some(d) => format!("driver {}{explore}, teacher {}", d.policy, cfg.teacher),
        });
        bar
    } else {
        ProgressBar::hidden()
    };
    if batched {
        let data = match super::batched::dataset(cfg, &bar)? {
            Some(data) => Some(data),
            None => super::batched::sparse_dataset(cfg, &bar)?,
        };
        if let Some(data) = data {
            bar.finish_and_clear();
            return Ok(data);
        }
    }
    let trajs: Vec<Trajectory> = (0..n)
        .into_par_iter()
        .map(|i| {
            let t = trajectory(cfg, driver, i);
            bar.inc(1);
            t
        })
        .collect::<Result<_>>()?;
    bar.finish_and_clear();
    let t = cfg.steps;
    let (r, u) = (t * cfg.channels(), t * cfg.controls());
    let mut out = Dataset {
        config: cfg.clone(),
        steps: t,
        rho0: Vec::with_capacity(n * 8),
        dr: Vec::with_capacity(n * r),
        control: Vec::with_capacity(n * u),
        bin: Vec::with_capacity(n * u),
        final_fidelity: Vec::with_capacity(n),
        applied: Vec::with_capacity(n * u),
    };
    for tr in trajs {
        out.rho0.extend_from_slice(&tr.rho0);
        out.dr.extend(tr.dr);
        out.control.extend(tr.control);
        out.bin.extend(tr.bin);
        out.final_fidelity.push(tr.final_fidelity);
        out.applied.extend(tr.applied);
    }
    Ok(out)
}
