//! Linear (proportional) record feedback, the Markovian Wiseman-Milburn form
//! `lambda = gain * dr / dt` of the newest record increment (first channel), clipped to the
//! bounds (Wiseman and Milburn, PRL 70, 548, 1993).

use crate::{Observation, Policy, PolicyError, Result};
use physics::{EpisodeSpec, PhysicsError};
use serde::{Deserialize, Serialize};

/// Configuration of the linear feedback policy.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LinearConfig {
    /// Feedback gain: `lambda = gain * dr[0] / dt`. Default 1.
    pub gain: f64,
}

impl Default for LinearConfig {
    fn default() -> Self {
        Self { gain: 1.0 }
    }
}

/// `lambda = gain * dr[0] / dt`, clipped.
#[derive(Clone, Debug)]
pub struct Linear {
    config: LinearConfig,
    name: String,
    episode: Option<(f64, f64, f64)>,
}

impl Linear {
    /// The linear policy of `config`.
    pub fn new(config: LinearConfig) -> Self {
        let name = if config.gain == 1.0 {
            "linear".to_string()
        } else {
            format!("linear={}", config.gain)
        };
        Self {
            config,
            name,
            episode: None,
        }
    }
}

impl Policy for Linear {
    fn name(&self) -> &str {
        &self.name
    }

    fn reset(&mut self, spec: &EpisodeSpec) -> Result<()> {
        self.episode = None;
        spec.validate()?;
        if !self.config.gain.is_finite() {
            return Err(PolicyError::InvalidName(
                self.name.clone(),
                "the gain must be finite".into(),
            ));
        }
        self.episode = Some((spec.dt, spec.lambda_min, spec.lambda_max));
        Ok(())
    }

    fn act(&mut self, obs: &Observation<'_>) -> Result<f64> {
        let (dt, lo, hi) = self
            .episode
            .ok_or_else(|| PolicyError::NotReset(self.name.clone()))?;
        let Some(&dr) = obs.dr.first() else {
            return Err(PhysicsError::RecordLength {
                expected: 1,
                got: 0,
            }
            .into());
        };
        let lambda = (self.config.gain * dr / dt).clamp(lo, hi);
        if lambda.is_finite() {
            Ok(lambda)
        } else {
            Err(PhysicsError::Numerical(format!("record increment {dr} is not finite")).into())
        }
    }
}

/// `linear[=<gain>]`.
impl crate::registry::Analytic for Linear {
    type Config = LinearConfig;
    const NAME: &'static str = "linear";
    fn parse(value: Option<&str>) -> std::result::Result<LinearConfig, String> {
        Ok(LinearConfig {
            gain: match value {
                None => LinearConfig::default().gain,
                Some(v) => crate::registry::finite("the gain", v)?,
            },
        })
    }
    fn value(config: &LinearConfig) -> Option<String> {
        (config.gain != LinearConfig::default().gain).then(|| config.gain.to_string())
    }
    fn from_config(config: LinearConfig) -> Self {
        Linear::new(config)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use physics::models::{ModelSpec, QubitParams};
    use physics::{Scheme, State, StateData, TargetSpec};

    #[test]
    fn proportional_and_clipped() {
        let spec = EpisodeSpec {
            model: ModelSpec::Qubit(QubitParams::default()),
            scheme: Scheme::Rouchon,
            dt: 0.02,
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
        let mut p = Linear::new(LinearConfig { gain: 2.0 });
        p.reset(&spec).unwrap();
        let act = |p: &mut Linear, dr: f64| {
            p.act(&Observation {
                step: 0,
                dr: &[dr],
                applied: (0.0).into(),
            })
        };
        assert!((act(&mut p, 0.01).unwrap() - 1.0).abs() < 1e-15);
        assert_eq!(act(&mut p, 1.0).unwrap(), 4.0);
        assert_eq!(act(&mut p, -1.0).unwrap(), -4.0);
        assert!(act(&mut p, f64::NAN).is_err());
        assert!(
            p.act(&Observation {
                step: 0,
                dr: &[],
                applied: (0.0).into()
            })
            .is_err()
        );
    }
}
