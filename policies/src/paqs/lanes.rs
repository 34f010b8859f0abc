//! The PaQS rule on blocks of [`LANES`] qubit trajectories ([`PaqsLanes`]): the module
//! above's angle, lane by lane, from the lanes' density matrices before the newest record.
//!
//! Where the filter's model, scheme, step and initial state are the simulator's (a teacher
//! dataset, an evaluation), the filter's state is the true state bit for bit (the same kernel,
//! the same record, the same held control), so a batched episode applies the rule to the
//! simulated lanes themselves, as [`super::super::GreedyLanes`] does. The expectations are the
//! one-trajectory filter's, operation for operation, and so is the rest of the rule (one
//! function computes both), so each lane's control is [`super::Paqs::act`]'s bit for bit
//! (tested below on random states, and on whole episodes by `learning`'s dataset tests).

use super::{Expectations, Paqs, PaqsConfig, Prepared};
use crate::common::{Observable, QubitObservable};
use crate::{Policy, Result};
use physics::{Detector, EpisodeSpec, LANES, QubitLanes};

/// The PaQS rule of one qubit setup (target, bounds, step, measurement) for [`LANES`]
/// trajectories.
#[derive(Debug)]
pub struct PaqsLanes {
    prepared: Prepared,
    /// The prepared observables on lanes, in [`Expectations`]' order.
    observables: [QubitObservable; 6],
    epsilon: f64,
    name: String,
}

impl PaqsLanes {
    /// The rule of `config` for the episodes of `spec`, where it serves them as the
    /// one-trajectory policy would: a qubit model with one channel and one control, no loop
    /// delay (whose prediction is the one-trajectory policy's), no detector filter, a fixed
    /// target (`None` otherwise: run the one-trajectory policy).
    pub fn of(config: &PaqsConfig, spec: &EpisodeSpec) -> Result<Option<Self>> {
        if spec.delay_steps > 0
            || spec.target_follows_drift
            || spec.controls() > 1
            || Detector::of(spec, 1).is_some()
        {
            return Ok(None);
        }
        // The policy's own checks, then its operators.
        let mut paqs = Paqs::new(config.clone());
        spec.validate()?;
        let model = spec.model.build()?;
        if model.dim() != 2 || model.channels().len() != 1 {
            return Ok(None);
        }
        paqs.reset(spec)?;
        let Some(prepared) = paqs.prepared.take() else {
            return Ok(None);
        };
        let Some(observables) = prepared
            .observables()
            .map(Observable::qubit)
            .into_iter()
            .collect::<Option<Vec<_>>>()
            .and_then(|v| <[QubitObservable; 6]>::try_from(v).ok())
        else {
            return Ok(None);
        };
        Ok(Some(Self {
            prepared,
            observables,
            epsilon: config.epsilon,
            name: paqs.name().to_string(),
        }))
    }

    /// The control of every lane: from `before`, the lanes' filter states before the newest
    /// records `dr`, under the controls `applied` over that interval (as [`super::Paqs::act`]
    /// computes it from its filter before it takes in the record).
    pub fn act(
        &self,
        before: &QubitLanes,
        applied: &[f64; LANES],
        dr: &[f64; LANES],
        out: &mut [f64; LANES],
    ) -> Result<()> {
        for (l, out) in out.iter_mut().enumerate() {
            let [g1, g2, record, j, k0, k1] = &self.observables;
            let e = Expectations {
                g1: g1.expect_lane(before, l),
                g2: g2.expect_lane(before, l),
                record: record.expect_lane(before, l),
                j: j.expect_lane(before, l),
                k0: k0.expect_lane(before, l),
                k1: k1.expect_lane(before, l),
            };
            let terms = self.prepared.terms_of(e, applied[l], dr[l], self.epsilon);
            *out = self.prepared.control(terms.theta, &self.name)?;
        }
        Ok(())
    }

    /// The policy's name (`paqs`, or `paqs=<epsilon>`).
    pub fn name(&self) -> &str {
        &self.name
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::Observation;
    use physics::models::{ModelSpec, QubitParams};
    use physics::{Controls, State, StateData, presets};
    use rand::{RngExt, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn spec(eps: f64, phi: f64, eta: f64, target: [f64; 3], lo: f64, hi: f64) -> EpisodeSpec {
        EpisodeSpec {
            model: ModelSpec::Qubit(QubitParams {
                eps,
                phi,
                eta,
                ..Default::default()
            }),
            lambda_min: lo,
            lambda_max: hi,
            initial_control: lo.max(0.0),
            target: physics::TargetSpec::Bloch(target),
            ..presets::FIG2.spec()
        }
    }

    /// A random qubit density matrix (a Bloch vector inside the ball).
    fn random_state(rng: &mut ChaCha8Rng) -> State {
        loop {
            let r: [f64; 3] = std::array::from_fn(|_| 2.0 * rng.random::<f64>() - 1.0);
            if r.iter().map(|x| x * x).sum::<f64>() <= 1.0 {
                return State::from_bloch(r).unwrap().into_density();
            }
        }
    }

    /// Each lane's control is the one-trajectory policy's, bit for bit: random states, records
    /// and applied controls (bounds taken and not), on the paper's qubit, a biased one with a
    /// measurement phase and an inefficient detector, and a non-default epsilon.
    #[test]
    fn the_lane_rule_is_the_one_trajectory_policy_bit_for_bit() {
        let mut rng = ChaCha8Rng::seed_from_u64(23);
        let mut clipped = 0;
        for (config, spec) in [
            (
                PaqsConfig::default(),
                spec(0.0, 0.0, 1.0, [0.0, 1.0, 0.0], -4.0, 4.0),
            ),
            (
                PaqsConfig::default(),
                spec(0.5, 0.7, 0.6, [0.0, 0.6, 0.8], -1.0, 3.0),
            ),
            (
                PaqsConfig {
                    epsilon: 0.2,
                    ..Default::default()
                },
                spec(-0.3, 0.0, 0.9, [1.0, 0.0, 0.0], -200.0, 200.0),
            ),
        ] {
            let lanes = PaqsLanes::of(&config, &spec).unwrap().unwrap();
            for _ in 0..500 {
                let mut before = QubitLanes::default();
                let mut states = Vec::new();
                for l in 0..LANES {
                    let s = random_state(&mut rng);
                    before.set(l, &s).unwrap();
                    states.push(s);
                }
                let applied: [f64; LANES] = std::array::from_fn(|_| {
                    spec.lambda_min + (spec.lambda_max - spec.lambda_min) * rng.random::<f64>()
                });
                let dr: [f64; LANES] = std::array::from_fn(|_| 0.5 * (rng.random::<f64>() - 0.5));
                let mut got = [0.0; LANES];
                lanes.act(&before, &applied, &dr, &mut got).unwrap();
                for l in 0..LANES {
                    let mut one = Paqs::new(config.clone());
                    let mut s = spec.clone();
                    s.initial = StateData::from_state(&states[l]);
                    one.reset(&s).unwrap();
                    let want = one
                        .act_controls(&Observation {
                            step: 0,
                            dr: &[dr[l]],
                            applied: Controls::one(applied[l]),
                        })
                        .unwrap()
                        .first();
                    assert_eq!(
                        got[l].to_bits(),
                        want.to_bits(),
                        "lane {l}: {:?}",
                        states[l]
                    );
                    if want == spec.lambda_min || want == spec.lambda_max {
                        clipped += 1;
                    }
                }
            }
        }
        assert!(
            clipped > 1000 && clipped < 3 * 500 * LANES,
            "clipped {clipped}"
        );
    }

    /// A NaN record is refused as the one-trajectory policy refuses it; a delayed loop and a
    /// detector's filter are left to the one-trajectory policy.
    #[test]
    fn what_the_lanes_do_not_serve() {
        let base = spec(0.0, 0.0, 1.0, [0.0, 1.0, 0.0], -4.0, 4.0);
        let lanes = PaqsLanes::of(&PaqsConfig::default(), &base)
            .unwrap()
            .unwrap();
        let before =
            QubitLanes::of_state(&random_state(&mut ChaCha8Rng::seed_from_u64(1))).unwrap();
        let mut dr = [0.0; LANES];
        dr[3] = f64::NAN;
        let err = lanes
            .act(&before, &[0.0; LANES], &dr, &mut [0.0; LANES])
            .unwrap_err();
        assert!(err.to_string().contains("NaN angle"), "{err}");
        let delayed = EpisodeSpec {
            delay_steps: 2,
            ..base.clone()
        };
        let detector = EpisodeSpec {
            detector_bandwidth: 20.0,
            ..base.clone()
        };
        for s in [delayed, detector] {
            assert!(PaqsLanes::of(&PaqsConfig::default(), &s).unwrap().is_none());
        }
    }
}
