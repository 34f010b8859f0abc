//! Conversions between the wire types and the `physics` types they carry.

use crate::v1;
use crate::{MessageError, Result};
use physics::episode::ControlAxis;
use physics::models::{
    ChannelData, CustomSpec, IsingParams, MeasurementNorm, ObservableData, OpData,
    QubitCavityParams, QubitParams,
};
use physics::{EpisodeSpec, ModelSpec, Scheme, StateData, TargetSpec};
use std::sync::Arc;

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
        ModelSpec::Custom(c) => Model::Custom(custom_to_wire(c)),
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
        Model::Custom(c) => ModelSpec::Custom(Arc::new(custom_from_wire(c)?)),
    })
}

fn op_to_wire(o: &OpData) -> v1::SparseOperator {
    v1::SparseOperator {
        rows: o.rows.clone(),
        cols: o.cols.clone(),
        re: o.re.clone(),
        im: o.im.clone(),
    }
}

fn op_from_wire(o: Option<&v1::SparseOperator>) -> OpData {
    o.map(|o| OpData {
        rows: o.rows.clone(),
        cols: o.cols.clone(),
        re: o.re.clone(),
        im: o.im.clone(),
    })
    .unwrap_or_default()
}

fn custom_to_wire(c: &CustomSpec) -> v1::CustomModel {
    v1::CustomModel {
        name: c.name.clone(),
        dim: c.dim as u32,
        h_drift: Some(op_to_wire(&c.h_drift)),
        h_control: Some(op_to_wire(&c.h_control)),
        channels: c
            .channels
            .iter()
            .map(|ch| v1::MeasuredChannel {
                op: Some(op_to_wire(&ch.op)),
                eta: ch.eta,
            })
            .collect(),
        observables: c
            .observables
            .iter()
            .map(|o| v1::NamedObservable {
                name: o.name.clone(),
                op: Some(op_to_wire(&o.op)),
            })
            .collect(),
        energy_control: c.energy_control,
        qubit: c.qubit,
        dissipators: c.dissipators.iter().map(op_to_wire).collect(),
        more_controls: c.more_controls.iter().map(op_to_wire).collect(),
    }
}

/// The custom model of a wire message. Only the shape is taken here (an absent operator is
/// the zero operator); [`CustomSpec::validate`] checks the rest when the model is built.
fn custom_from_wire(c: &v1::CustomModel) -> Result<CustomSpec> {
    Ok(CustomSpec {
        name: c.name.clone(),
        dim: c.dim as usize,
        h_drift: op_from_wire(c.h_drift.as_ref()),
        h_control: op_from_wire(c.h_control.as_ref()),
        more_controls: c
            .more_controls
            .iter()
            .map(|h| op_from_wire(Some(h)))
            .collect(),
        channels: c
            .channels
            .iter()
            .map(|ch| {
                Ok(ChannelData {
                    op: op_from_wire(Some(
                        ch.op
                            .as_ref()
                            .ok_or_else(|| invalid("a channel without its operator"))?,
                    )),
                    eta: ch.eta,
                })
            })
            .collect::<Result<_>>()?,
        dissipators: c
            .dissipators
            .iter()
            .map(|d| op_from_wire(Some(d)))
            .collect(),
        observables: c
            .observables
            .iter()
            .map(|o| ObservableData {
                name: o.name.clone(),
                op: op_from_wire(o.op.as_ref()),
            })
            .collect(),
        energy_control: c.energy_control,
        qubit: c.qubit,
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
        delay_steps: spec.delay_steps as u32,
        detector_bandwidth: spec.detector_bandwidth,
        more_controls: spec
            .more_controls
            .iter()
            .map(|a| v1::ControlAxis {
                min: a.min,
                max: a.max,
                initial: a.initial,
            })
            .collect(),
        target_follows_drift: spec.target_follows_drift,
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
        delay_steps: w.delay_steps as usize,
        detector_bandwidth: w.detector_bandwidth,
        more_controls: w
            .more_controls
            .iter()
            .map(|a| ControlAxis {
                min: a.min,
                max: a.max,
                initial: a.initial,
            })
            .collect(),
        target_follows_drift: w.target_follows_drift,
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
            ModelSpec::Custom(Arc::new(physics::models::CustomModel::spec_of(
                &physics::models::IsingChain::new(IsingParams {
                    n: 2,
                    phi: 0.3,
                    eta: 0.6,
                    ..Default::default()
                })
                .unwrap(),
                "chain-as-data",
            ))),
            ModelSpec::Custom(Arc::new({
                let q = physics::models::Qubit::new(QubitParams::default()).unwrap();
                let mut c = physics::models::CustomModel::spec_of(&q, "qubit-with-t1");
                c.dissipators
                    .push(OpData::from_op(&physics::operators::sigma_minus()));
                c
            })),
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
                delay_steps: 3,
                detector_bandwidth: 25.0,
                more_controls: Vec::new(),
                target_follows_drift: false,
            };
            assert_eq!(episode_from_wire(&episode_to_wire(&spec)).unwrap(), spec);
        }
        // Two controls, and a target that follows the drift.
        let q = physics::models::Qubit::new(QubitParams::default()).unwrap();
        let mut c = physics::models::CustomModel::spec_of(&q, "qubit-xy");
        c.more_controls
            .push(OpData::from_op(&physics::operators::sigma_y()));
        let spec = EpisodeSpec {
            more_controls: vec![ControlAxis {
                min: -1.0,
                max: 2.0,
                initial: 0.25,
            }],
            target_follows_drift: true,
            ..small_spec(ModelSpec::Custom(Arc::new(c)))
        };
        assert_eq!(episode_from_wire(&episode_to_wire(&spec)).unwrap(), spec);
    }

    /// A valid 10-step qubit episode of `model`.
    fn small_spec(model: ModelSpec) -> EpisodeSpec {
        EpisodeSpec {
            model,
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
            delay_steps: 0,
            detector_bandwidth: 0.0,
            more_controls: Vec::new(),
            target_follows_drift: false,
        }
    }

    #[test]
    fn incomplete_or_invalid_specs_are_rejected() {
        assert!(episode_from_wire(&v1::EpisodeSpec::default()).is_err());
        let mut w = episode_to_wire(&small_spec(ModelSpec::Qubit(QubitParams::default())));
        assert!(episode_from_wire(&w).is_ok());
        w.dt = -1.0;
        assert!(episode_from_wire(&w).is_err());
        w.dt = 0.03;
        w.scheme = 42;
        assert!(episode_from_wire(&w).is_err());
    }

    /// A spec whose model is given by its operators is refused, with the reason, when an
    /// operator is damaged: a position outside the space, a non-Hermitian Hamiltonian, a
    /// non-finite entry, a channel without its operator.
    #[test]
    fn damaged_custom_models_are_rejected_with_the_reason() {
        let q = physics::models::Qubit::new(QubitParams::default()).unwrap();
        let spec = small_spec(ModelSpec::Custom(Arc::new(
            physics::models::CustomModel::spec_of(&q, "q"),
        )));
        let good = episode_to_wire(&spec);
        assert_eq!(episode_from_wire(&good).unwrap(), spec);
        fn custom(w: &mut v1::EpisodeSpec) -> &mut v1::CustomModel {
            match w.model.as_mut().and_then(|m| m.model.as_mut()) {
                Some(v1::model_spec::Model::Custom(c)) => c,
                _ => unreachable!("a custom model"),
            }
        }
        type Damage<'a> = (&'a dyn Fn(&mut v1::CustomModel), &'a str);
        let damages: [Damage<'_>; 5] = [
            (
                &|c| c.h_control.as_mut().unwrap().rows[0] = 9,
                "outside a 2x2",
            ),
            (
                &|c| c.h_control.as_mut().unwrap().im[0] = 1.0,
                "not Hermitian",
            ),
            (
                &|c| c.h_control.as_mut().unwrap().re[1] = f64::NAN,
                "not finite",
            ),
            (&|c| c.channels[0].op = None, "without its operator"),
            (&|c| c.dim = 1 << 20, "dimension"),
        ];
        for (damage, needle) in damages {
            let mut w = good.clone();
            damage(custom(&mut w));
            let err = episode_from_wire(&w).unwrap_err().to_string();
            assert!(err.contains(needle), "{needle}: {err}");
        }
    }
}
