//! Conversions between the wire types and the `physics` types they carry.

use crate::v1;
use crate::{MessageError, Result};
use physics::models::{IsingParams, MeasurementNorm, QubitCavityParams, QubitParams};
use physics::{EpisodeSpec, ModelSpec, Scheme, StateData, TargetSpec};

fn invalid(reason: impl Into<String>) -> MessageError {
    MessageError::Invalid {
        message: "qloop.v1.EpisodeSpec",
        reason: reason.into(),
    }
}

/// The wire form of a model spec.
pub fn model_to_wire(m: &ModelSpec) -> v1::ModelSpec {
    use v1::model_spec::Model;
    let model = match m {
        ModelSpec::Qubit(p) => Model::Qubit(v1::QubitParams {
            eps: p.eps,
            kappa: p.kappa,
            eta: p.eta,
            phi: p.phi,
        }),
        ModelSpec::QubitCavity(p) => Model::QubitCavity(v1::QubitCavityParams {
            eps: p.eps,
            kappa: p.kappa,
            eta: p.eta,
            phi: p.phi,
            omega: p.omega,
            g: p.g,
            d: p.d as u32,
        }),
        ModelSpec::Ising(p) => Model::Ising(v1::IsingParams {
            n: p.n as u32,
            g: p.g,
            h: p.h,
            kappa: p.kappa,
            eta: p.eta,
            phi: p.phi,
            norm: match p.norm {
                MeasurementNorm::Collective => v1::MeasurementNorm::Collective,
                MeasurementNorm::PerSpin => v1::MeasurementNorm::PerSpin,
                MeasurementNorm::Mean => v1::MeasurementNorm::Mean,
            } as i32,
            lambda_0: p.lambda_0,
            lambda_t: p.lambda_t,
            duration: p.duration,
        }),
    };
    v1::ModelSpec { model: Some(model) }
}

/// The model spec of a wire message (values are validated when the model is built).
pub fn model_from_wire(m: &v1::ModelSpec) -> Result<ModelSpec> {
    use v1::model_spec::Model;
    Ok(match m.model.as_ref().ok_or_else(|| invalid("no model"))? {
        Model::Qubit(p) => ModelSpec::Qubit(QubitParams {
            eps: p.eps,
            kappa: p.kappa,
            eta: p.eta,
            phi: p.phi,
        }),
        Model::QubitCavity(p) => ModelSpec::QubitCavity(QubitCavityParams {
            eps: p.eps,
            kappa: p.kappa,
            eta: p.eta,
            phi: p.phi,
            omega: p.omega,
            g: p.g,
            d: p.d as usize,
        }),
        Model::Ising(p) => ModelSpec::Ising(IsingParams {
            n: p.n as usize,
            g: p.g,
            h: p.h,
            kappa: p.kappa,
            eta: p.eta,
            phi: p.phi,
            norm: match v1::MeasurementNorm::try_from(p.norm)
                .map_err(|_| invalid(format!("unknown measurement norm {}", p.norm)))?
            {
                v1::MeasurementNorm::Collective => MeasurementNorm::Collective,
                v1::MeasurementNorm::PerSpin => MeasurementNorm::PerSpin,
                v1::MeasurementNorm::Mean => MeasurementNorm::Mean,
            },
            lambda_0: p.lambda_0,
            lambda_t: p.lambda_t,
            duration: p.duration,
        }),
    })
}

fn state_to_wire(s: &StateData) -> v1::StateData {
    v1::StateData {
        dim: s.dim as u32,
        pure: s.pure,
        re: s.re.clone(),
        im: s.im.clone(),
    }
}

fn state_from_wire(s: &v1::StateData) -> StateData {
    StateData {
        dim: s.dim as usize,
        pure: s.pure,
        re: s.re.clone(),
        im: s.im.clone(),
    }
}

/// The wire form of an episode spec; the network fields (`run`, clock, timeouts, episodes)
/// are left at their defaults for the caller to set.
pub fn episode_to_wire(spec: &EpisodeSpec) -> v1::EpisodeSpec {
    use v1::target::Target;
    v1::EpisodeSpec {
        episode: spec.episode,
        model: Some(model_to_wire(&spec.model)),
        scheme: match spec.scheme {
            Scheme::Rouchon => v1::Scheme::Rouchon,
            Scheme::Euler => v1::Scheme::Euler,
            Scheme::Sse => v1::Scheme::Sse,
            Scheme::SseSplit => v1::Scheme::SseSplit,
        } as i32,
        dt: spec.dt,
        steps: spec.steps as u32,
        seed: spec.seed,
        initial: Some(state_to_wire(&spec.initial)),
        target: Some(v1::Target {
            target: Some(match &spec.target {
                TargetSpec::Bloch([x, y, z]) => Target::Bloch(v1::BlochVector {
                    x: *x,
                    y: *y,
                    z: *z,
                }),
                TargetSpec::Pure { re, im } => Target::Pure(v1::StateData {
                    dim: re.len() as u32,
                    pure: true,
                    re: re.clone(),
                    im: im.clone(),
                }),
            }),
        }),
        lambda_min: spec.lambda_min,
        lambda_max: spec.lambda_max,
        initial_control: spec.initial_control,
        ..Default::default()
    }
}

/// The physics episode spec of a wire message (validated with `EpisodeSpec::validate`).
pub fn episode_from_wire(w: &v1::EpisodeSpec) -> Result<EpisodeSpec> {
    use v1::target::Target;
    let target = match w
        .target
        .as_ref()
        .and_then(|t| t.target.as_ref())
        .ok_or_else(|| invalid("no target"))?
    {
        Target::Bloch(b) => TargetSpec::Bloch([b.x, b.y, b.z]),
        Target::Pure(s) => TargetSpec::Pure {
            re: s.re.clone(),
            im: s.im.clone(),
        },
    };
    let spec = EpisodeSpec {
        model: model_from_wire(w.model.as_ref().ok_or_else(|| invalid("no model"))?)?,
        scheme: match v1::Scheme::try_from(w.scheme)
            .map_err(|_| invalid(format!("unknown scheme {}", w.scheme)))?
        {
            v1::Scheme::Rouchon => Scheme::Rouchon,
            v1::Scheme::Euler => Scheme::Euler,
            v1::Scheme::Sse => Scheme::Sse,
            v1::Scheme::SseSplit => Scheme::SseSplit,
        },
        dt: w.dt,
        steps: w.steps as usize,
        seed: w.seed,
        episode: w.episode,
        initial: state_from_wire(
            w.initial
                .as_ref()
                .ok_or_else(|| invalid("no initial state"))?,
        ),
        target,
        lambda_min: w.lambda_min,
        lambda_max: w.lambda_max,
        initial_control: w.initial_control,
    };
    spec.validate().map_err(|e| invalid(e.to_string()))?;
    Ok(spec)
}

#[cfg(test)]
mod tests {
    use super::*;
    use physics::State;

    #[test]
    fn episode_specs_round_trip_for_every_model_and_scheme() {
        let models = [
            ModelSpec::Qubit(QubitParams {
                eps: 0.5,
                ..Default::default()
            }),
            ModelSpec::QubitCavity(QubitCavityParams {
                d: 4,
                ..Default::default()
            }),
            ModelSpec::Ising(IsingParams {
                n: 3,
                norm: MeasurementNorm::Mean,
                ..Default::default()
            }),
        ];
        let schemes = [
            Scheme::Euler,
            Scheme::Rouchon,
            Scheme::Sse,
            Scheme::SseSplit,
        ];
        for (model, scheme) in models
            .into_iter()
            .flat_map(|m| schemes.map(|s| (m.clone(), s)))
        {
            let spec = EpisodeSpec {
                model,
                scheme,
                dt: 0.01,
                steps: 20,
                seed: 9,
                episode: 4,
                initial: StateData::from_state(&State::from_bloch([0.1, 0.2, 0.3]).unwrap()),
                target: TargetSpec::Pure {
                    re: vec![0.6, 0.8],
                    im: vec![0.0, 0.0],
                },
                lambda_min: -2.0,
                lambda_max: 3.0,
                initial_control: 0.5,
            };
            assert_eq!(episode_from_wire(&episode_to_wire(&spec)).unwrap(), spec);
        }
    }

    #[test]
    fn incomplete_or_invalid_specs_are_rejected() {
        assert!(episode_from_wire(&v1::EpisodeSpec::default()).is_err());
        let mut w = episode_to_wire(&EpisodeSpec {
            model: ModelSpec::Qubit(QubitParams::default()),
            scheme: Scheme::Rouchon,
            dt: 0.03,
            steps: 10,
            seed: 1,
            episode: 0,
            initial: StateData::from_state(&State::from_bloch([0.0, 0.0, 1.0]).unwrap()),
            target: TargetSpec::Bloch([0.0, 1.0, 0.0]),
            lambda_min: -4.0,
            lambda_max: 4.0,
            initial_control: 0.0,
        });
        assert!(episode_from_wire(&w).is_ok());
        w.dt = -1.0;
        assert!(episode_from_wire(&w).is_err());
        w.dt = 0.03;
        w.scheme = 42;
        assert!(episode_from_wire(&w).is_err());
    }
}
