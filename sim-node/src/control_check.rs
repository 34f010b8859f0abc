//! Validation of incoming controls: bad input never changes the physics; it is rejected with
//! a reason, logged and counted.

use messages::Wire;
use messages::v1::Control;
use physics::EpisodeSpec;

/// Why a control message was rejected.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Rejection {
    /// The payload is not a `qloop.v1.Control`.
    Malformed,
    /// It names another episode.
    WrongEpisode,
    /// Its step was already answered (a repeat) or is in the past.
    RepeatedStep,
    /// Its step is in the future.
    FutureStep,
    /// It does not carry exactly one control value.
    Arity,
    /// NaN or infinite.
    NonFinite,
    /// Outside `[lambda_min, lambda_max]`.
    OutOfBounds,
    /// Sent by a controller that is not the active one.
    InactiveController,
}

impl Rejection {
    /// Stable name used in logs and `Outcome.rejections`.
    pub fn name(self) -> &'static str {
        match self {
            Rejection::Malformed => "malformed",
            Rejection::WrongEpisode => "wrong-episode",
            Rejection::RepeatedStep => "repeated-step",
            Rejection::FutureStep => "future-step",
            Rejection::Arity => "arity",
            Rejection::NonFinite => "non-finite",
            Rejection::OutOfBounds => "out-of-bounds",
            Rejection::InactiveController => "inactive-controller",
        }
    }
}

/// What the simulator expects next.
#[derive(Clone, Copy, Debug)]
pub struct ControlCheck<'a> {
    /// The episode being served.
    pub episode: u64,
    /// The step whose control is awaited.
    pub step: u64,
    /// The episode's spec (bounds).
    pub spec: &'a EpisodeSpec,
    /// The active controller, if one is set.
    pub active: Option<&'a str>,
}

impl ControlCheck<'_> {
    /// Decodes and checks a control payload; on success the control value and its sender.
    pub fn check(&self, payload: &[u8]) -> Result<(f64, String), Rejection> {
        let c = Control::decode_bytes(payload).map_err(|_| Rejection::Malformed)?;
        if let Some(active) = self.active
            && c.controller != active
        {
            return Err(Rejection::InactiveController);
        }
        if c.episode != self.episode {
            return Err(Rejection::WrongEpisode);
        }
        if c.step < self.step {
            return Err(Rejection::RepeatedStep);
        }
        if c.step > self.step {
            return Err(Rejection::FutureStep);
        }
        let [lambda] = c.lambda.as_slice() else {
            return Err(Rejection::Arity);
        };
        if !lambda.is_finite() {
            return Err(Rejection::NonFinite);
        }
        if !self.spec.in_bounds(*lambda) {
            return Err(Rejection::OutOfBounds);
        }
        Ok((*lambda, c.controller))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use physics::models::QubitParams;
    use physics::{ModelSpec, Scheme, State, StateData, TargetSpec};
    use prost::Message;

    fn spec() -> EpisodeSpec {
        EpisodeSpec {
            model: ModelSpec::Qubit(QubitParams::default()),
            scheme: Scheme::Rouchon,
            dt: 0.03,
            steps: 10,
            seed: 0,
            episode: 2,
            initial: StateData::from_state(&State::from_bloch([0.0, 0.0, 1.0]).unwrap()),
            target: TargetSpec::Bloch([0.0, 1.0, 0.0]),
            lambda_min: -4.0,
            lambda_max: 4.0,
            initial_control: 0.0,
        }
    }

    #[test]
    fn every_kind_of_bad_control_is_named() {
        let s = spec();
        let check = ControlCheck {
            episode: 2,
            step: 5,
            spec: &s,
            active: Some("greedy"),
        };
        let ok = Control {
            episode: 2,
            step: 5,
            lambda: vec![1.0],
            controller: "greedy".into(),
        };
        assert_eq!(check.check(&ok.encode_to_vec()), Ok((1.0, "greedy".into())));
        let cases = [
            (
                Control {
                    controller: "other".into(),
                    ..ok.clone()
                },
                Rejection::InactiveController,
            ),
            (
                Control {
                    episode: 3,
                    ..ok.clone()
                },
                Rejection::WrongEpisode,
            ),
            (
                Control {
                    step: 4,
                    ..ok.clone()
                },
                Rejection::RepeatedStep,
            ),
            (
                Control {
                    step: 6,
                    ..ok.clone()
                },
                Rejection::FutureStep,
            ),
            (
                Control {
                    lambda: vec![],
                    ..ok.clone()
                },
                Rejection::Arity,
            ),
            (
                Control {
                    lambda: vec![f64::NAN],
                    ..ok.clone()
                },
                Rejection::NonFinite,
            ),
            (
                Control {
                    lambda: vec![f64::INFINITY],
                    ..ok.clone()
                },
                Rejection::NonFinite,
            ),
            (
                Control {
                    lambda: vec![4.5],
                    ..ok.clone()
                },
                Rejection::OutOfBounds,
            ),
        ];
        for (c, want) in cases {
            assert_eq!(check.check(&c.encode_to_vec()), Err(want), "{c:?}");
        }
        assert_eq!(check.check(&[0xff, 0xff, 0xff]), Err(Rejection::Malformed));
        let open = ControlCheck {
            active: None,
            ..check
        };
        assert!(
            open.check(
                &Control {
                    controller: "anyone".into(),
                    ..ok
                }
                .encode_to_vec()
            )
            .is_ok()
        );
    }
}
