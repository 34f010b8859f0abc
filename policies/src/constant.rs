//! Constant control, the open-loop drive `lambda(t) = lambda_c` (clipped to the bounds; every
//! control of a model with several holds `lambda_c`, each clipped to its own bounds).

use crate::{Observation, Policy, PolicyError, Result};
use physics::{Controls, EpisodeSpec};
use serde::{Deserialize, Serialize};

/// Configuration of the constant policy.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, Default)]
#[serde(default, deny_unknown_fields)]
pub struct ConstantConfig {
    /// The control held at every step (clipped to the episode's bounds). Default 0.
    pub lambda: f64,
}

/// Always `lambda_c`, clipped to the episode's bounds.
#[derive(Clone, Debug)]
pub struct Constant {
    config: ConstantConfig,
    name: String,
    control: Option<Controls>,
}

impl Constant {
    /// The constant policy of `config`.
    pub fn new(config: ConstantConfig) -> Self {
        Self {
            name: format!("constant={}", config.lambda),
            config,
            control: None,
        }
    }
}

impl Policy for Constant {
    fn name(&self) -> &str {
        &self.name
    }

    fn reset(&mut self, spec: &EpisodeSpec) -> Result<()> {
        self.control = None;
        spec.validate()?;
        if !self.config.lambda.is_finite() {
            return Err(PolicyError::InvalidName(
                self.name.clone(),
                "the constant control must be finite".into(),
            ));
        }
        self.control =
            Some(spec.clip_controls(Controls::splat(self.config.lambda, spec.controls())));
        Ok(())
    }

    fn act(&mut self, obs: &Observation<'_>) -> Result<f64> {
        self.act_controls(obs).map(|c| c.first())
    }

    fn act_controls(&mut self, _obs: &Observation<'_>) -> Result<Controls> {
        self.control
            .ok_or_else(|| PolicyError::NotReset(self.name.clone()))
    }

    fn several_controls(&self) -> bool {
        true
    }

    fn lane_rule(&self, spec: &EpisodeSpec) -> Result<Option<crate::LaneRule>> {
        crate::LaneRule::fixed(self, spec)
    }
}

/// `constant=<lambda>`.
impl crate::registry::Analytic for Constant {
    type Config = ConstantConfig;
    const NAME: &'static str = "constant";
    fn parse(value: Option<&str>) -> std::result::Result<ConstantConfig, String> {
        match value {
            Some(v) => Ok(ConstantConfig {
                lambda: crate::registry::finite("the constant control", v)?,
            }),
            None => Err("constant needs a value: constant=<lambda>".into()),
        }
    }
    fn value(config: &ConstantConfig) -> Option<String> {
        Some(config.lambda.to_string())
    }
    fn from_config(config: ConstantConfig) -> Self {
        Constant::new(config)
    }
}
