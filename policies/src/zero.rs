//! Zero control, the open-loop baseline: `lambda = 0` (clipped to the bounds, so an episode whose
//! bounds exclude 0 gets the nearest allowed value), every control of a model with several.

use crate::{Observation, Policy, PolicyError, Result};
use physics::{Controls, EpisodeSpec};

/// Always `0`, clipped to the episode's bounds.
#[derive(Clone, Debug, Default)]
pub struct Zero {
    control: Option<Controls>,
}

impl Zero {
    /// The zero policy.
    pub fn new() -> Self {
        Self::default()
    }
}

impl Policy for Zero {
    fn name(&self) -> &str {
        "zero"
    }

    fn reset(&mut self, spec: &EpisodeSpec) -> Result<()> {
        self.control = None;
        spec.validate()?;
        self.control = Some(spec.clip_controls(Controls::splat(0.0, spec.controls())));
        Ok(())
    }

    fn act(&mut self, obs: &Observation<'_>) -> Result<f64> {
        self.act_controls(obs).map(|c| c.first())
    }

    fn act_controls(&mut self, _obs: &Observation<'_>) -> Result<Controls> {
        self.control
            .ok_or_else(|| PolicyError::NotReset(self.name().to_string()))
    }

    fn several_controls(&self) -> bool {
        true
    }

    fn lane_rule(&self, spec: &EpisodeSpec) -> Result<Option<crate::LaneRule>> {
        crate::LaneRule::fixed(self, spec)
    }
}

impl crate::registry::Analytic for Zero {
    type Config = ();
    const NAME: &'static str = "zero";
    fn parse(value: Option<&str>) -> std::result::Result<(), String> {
        crate::registry::no_value(Self::NAME, value)
    }
    fn value(_: &()) -> Option<String> {
        None
    }
    fn from_config(_: ()) -> Self {
        Zero::new()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use physics::models::{ModelSpec, QubitParams};
    use physics::{Scheme, State, StateData, TargetSpec};

    #[test]
    fn zero_is_clipped_to_the_bounds() {
        let mut spec = EpisodeSpec {
            model: ModelSpec::Qubit(QubitParams::default()),
            scheme: Scheme::Rouchon,
            dt: 0.03,
            steps: 3,
            seed: 0,
            episode: 0,
            initial: StateData::from_state(&State::from_bloch([0.0, 0.0, 1.0]).unwrap()),
            target: TargetSpec::Bloch([0.0, 1.0, 0.0]),
            lambda_min: -4.0,
            lambda_max: 4.0,
            initial_control: 0.0,
            delay_steps: 0,
            detector_bandwidth: 0.0,
            more_controls: Vec::new(),
            target_follows_drift: false,
        };
        let obs = Observation {
            step: 0,
            dr: &[0.1],
            applied: (0.0).into(),
        };
        let mut z = Zero::new();
        assert!(matches!(z.act(&obs), Err(PolicyError::NotReset(_))));
        z.reset(&spec).unwrap();
        assert_eq!(z.act(&obs).unwrap(), 0.0);
        spec.lambda_min = 1.0;
        spec.initial_control = 1.0;
        z.reset(&spec).unwrap();
        assert_eq!(z.act(&obs).unwrap(), 1.0);
    }
}
