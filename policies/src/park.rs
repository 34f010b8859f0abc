//! Open loop, park and rotate (`--policy park`): hold zero control while the decay drives the
//! qubit to its dark state `|0>` (which stays pure under the measurement), then, over the last
//! intervals, rotate `|0>` about `x` onto the target as far as the bounds allow, arriving at
//! the final time. It never reads the record. On the paper's Fig. 2 it reaches a final fidelity
//! of about 0.953, far above every feedback policy's: a final fidelity at a fixed, known time
//! rewards this schedule, not feedback, so `qloop eval` shows it as a reference row.
//!
//! Holding `lambda` over `dt` rotates the Bloch vector by `lambda dt` about `x`, taking `|0>`,
//! `(0, 0, 1)`, to `(0, -sin theta, cos theta)`; the best angle for a target `n` is
//! `theta* = atan2(-n_y, n_z)`. The schedule takes the fewest intervals `m` that the bound
//! allows, each holding `theta* / (m dt)`.

use crate::{Observation, Policy, PolicyError, Result};
use physics::{EpisodeSpec, ModelSpec, TargetSpec};

/// The park-and-rotate schedule.
#[derive(Clone, Debug, Default)]
pub struct Park {
    /// The control of interval `k` (index `k`), once reset.
    schedule: Option<Vec<f64>>,
}

impl Park {
    /// The schedule policy.
    pub fn new() -> Self {
        Self::default()
    }
}

/// The controls of intervals `0..steps` of `spec` (interval 0 holds the initial control).
fn schedule(spec: &EpisodeSpec) -> Result<Vec<f64>> {
    let unsupported = |reason: &str| PolicyError::Unsupported {
        policy: "park".into(),
        reason: reason.into(),
    };
    if !matches!(spec.model, ModelSpec::Qubit(_)) {
        return Err(unsupported("it parks the bare qubit in |0>"));
    }
    let TargetSpec::Bloch(n) = spec.target else {
        return Err(unsupported("it needs a Bloch-vector target"));
    };
    let theta = (-n[1]).atan2(n[2]);
    let bound = if theta >= 0.0 {
        spec.lambda_max
    } else {
        -spec.lambda_min
    };
    let controllable = spec.steps.saturating_sub(1);
    let park = spec.clip(0.0);
    let mut out = vec![park; spec.steps];
    if let Some(first) = out.first_mut() {
        *first = spec.initial_control;
    }
    if theta == 0.0 || bound <= 0.0 || controllable == 0 {
        return Ok(out);
    }
    let needed = (theta.abs() / (bound * spec.dt) - 1e-12).ceil().max(1.0) as usize;
    let m = needed.min(controllable);
    let lambda = spec.clip(theta / (m as f64 * spec.dt));
    for c in &mut out[spec.steps - m..] {
        *c = lambda;
    }
    Ok(out)
}

impl Policy for Park {
    fn name(&self) -> &str {
        "park"
    }

    fn reset(&mut self, spec: &EpisodeSpec) -> Result<()> {
        self.schedule = None;
        spec.validate()?;
        self.schedule = Some(schedule(spec)?);
        Ok(())
    }

    fn act(&mut self, obs: &Observation<'_>) -> Result<f64> {
        let s = self
            .schedule
            .as_ref()
            .ok_or_else(|| PolicyError::NotReset("park".into()))?;
        // Control k is held over interval k + 1; after the last interval, any valid value.
        let next = (obs.step + 1) as usize;
        Ok(s.get(next).copied().unwrap_or(s[s.len() - 1]))
    }
}

impl crate::registry::Analytic for Park {
    type Config = ();
    const NAME: &'static str = "park";
    fn parse(value: Option<&str>) -> std::result::Result<(), String> {
        crate::registry::no_value(Self::NAME, value)
    }
    fn value(_: &()) -> Option<String> {
        None
    }
    fn from_config(_: ()) -> Self {
        Park::new()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::episode::run_ensemble;
    use physics::presets::FIG2;

    #[test]
    fn the_schedule_parks_then_turns_dark_state_onto_the_target_at_the_end() {
        let spec = FIG2.spec();
        let s = schedule(&spec).unwrap();
        // +y needs theta = -pi/2: 13 intervals of -4 x 0.03 = -0.12 rad cover only 1.56 rad,
        // so the last 14 intervals hold -pi/2 / (14 x 0.03) = -3.74.
        let turning: Vec<usize> = (0..s.len()).filter(|&k| s[k] != 0.0).collect();
        assert_eq!(turning, (86..100).collect::<Vec<_>>());
        let angle: f64 = s.iter().map(|l| l * spec.dt).sum();
        assert!(
            (angle + std::f64::consts::FRAC_PI_2).abs() < 1e-12,
            "{angle}"
        );
        assert!(s.iter().all(|&l| spec.in_bounds(l)));
        // Its final fidelity on Fig. 2 beats every feedback rule's (about 0.80) by far.
        let make = || Box::new(Park::new()) as Box<dyn Policy>;
        let summary = run_ensemble(
            |k| EpisodeSpec {
                episode: k,
                ..spec.clone()
            },
            400,
            make,
            1,
        )
        .unwrap();
        let last = summary.final_fidelity();
        assert!(
            last.mean > 0.93 && last.mean < 0.98 && last.sem < 0.01,
            "{last:?}"
        );
    }
}
