//! The acceptance rule of a control value ([`physics::EpisodeSpec::control_value`]) as the
//! simulator's rejection reasons: the simulator applies it to every control it receives, the
//! in-process episode loop (through the same physics rule) to every answer of a local policy,
//! and replay to every recorded control when it finds the one that was applied.

use crate::rejection::Rejection;
use physics::{BadControl, Controls, EpisodeSpec};

/// The values of a control carrying `lambda` for an episode of `spec`: exactly one value per
/// control Hamiltonian of the model, each finite, within its bounds (`[lambda_min,
/// lambda_max]` for the first). A control is never clipped: anything else is refused with its
/// reason.
pub fn control_value(spec: &EpisodeSpec, lambda: &[f64]) -> Result<Controls, Rejection> {
    spec.check_controls(lambda).map_err(|why| match why {
        BadControl::Arity => Rejection::Arity,
        BadControl::NonFinite => Rejection::NonFinite,
        BadControl::OutOfBounds => Rejection::OutOfBounds,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use physics::models::QubitParams;
    use physics::{ModelSpec, Scheme, State, StateData, TargetSpec};

    fn spec() -> EpisodeSpec {
        EpisodeSpec {
            model: ModelSpec::Qubit(QubitParams::default()),
            scheme: Scheme::Rouchon,
            dt: 0.03,
            steps: 10,
            seed: 0,
            episode: 0,
            initial: StateData::from_state(&State::from_bloch([0.0, 0.0, 1.0]).unwrap()),
            target: TargetSpec::Bloch([0.0, 1.0, 0.0]),
            lambda_min: -1.0,
            lambda_max: 2.0,
            initial_control: 0.0,
            delay_steps: 0,
            detector_bandwidth: 0.0,
            more_controls: Vec::new(),
            target_follows_drift: false,
        }
    }

    #[test]
    fn accepts_one_finite_value_within_the_bounds_inclusive() {
        let s = spec();
        assert_eq!(control_value(&s, &[-1.0]), Ok(Controls::one(-1.0)));
        assert_eq!(control_value(&s, &[2.0]), Ok(Controls::one(2.0)));
        assert_eq!(control_value(&s, &[0.5]), Ok(Controls::one(0.5)));
    }

    #[test]
    fn refuses_each_bad_value_with_its_reason() {
        let s = spec();
        let cases: [(&[f64], Rejection); 7] = [
            (&[], Rejection::Arity),
            (&[0.0, 0.0], Rejection::Arity),
            (&[f64::NAN], Rejection::NonFinite),
            (&[f64::INFINITY], Rejection::NonFinite),
            (&[f64::NEG_INFINITY], Rejection::NonFinite),
            (&[2.0 + 1e-12], Rejection::OutOfBounds),
            (&[-1.5], Rejection::OutOfBounds),
        ];
        for (lambda, why) in cases {
            assert_eq!(control_value(&s, lambda), Err(why), "{lambda:?}");
            let name = s.control_value(lambda).unwrap_err().name();
            assert_eq!(name, why.name(), "{lambda:?}");
        }
    }
}
