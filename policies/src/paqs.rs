//! PaQS feedback in the infinitesimal form `theta = A0 + A1 dW + A2 dt` (Zhang, Martin, Whaley,
//! PRA 102, 062418, 2020), derived from the stationarity condition `dF/dtheta = 0` (docs/physics.md
//! "Feedback"), not from the paper's printed closed forms, which set the change of fidelity to
//! zero and so freeze `F`.
//!
//! # Derivation
//!
//! With the control Hamiltonian `H_F = H_c` and the target projector `P` (see
//! [`super::greedy`] for the reduced-qubit projector of a Bloch target), the fidelity after the
//! rotation `U = exp(-i theta H_F)` expands as
//!
//! ```text
//! F(theta) = Tr[P U rho U^dag] = F(rho) + theta F1(rho) + theta^2 / 2 F2(rho) + O(theta^3),
//! F1(rho) = Tr[P (-i[H_F, rho])]       = Tr[G1 rho],  G1 = -i[P, H_F],
//! F2(rho) = Tr[P (-[H_F, [H_F, rho]])] = Tr[G2 rho],  G2 = -[[P, H_F], H_F],
//! ```
//!
//! (using `Tr[P [H, X]] = Tr[[P, H] X]`). Stationarity `F1 + theta F2 = 0` gives
//! `theta* = -F1 / F2`, a maximum when `F2 < 0`. The rule is linearised around the filter state
//! before the newest record, `rho_prev`: over the interval the filter moves by
//!
//! ```text
//! rho_k = rho_prev + L(rho_prev) dt + sqrt(eta) H[c] rho_prev dW,
//! L rho = -i[H(lambda_applied), rho] + D[c] rho,
//! H[c] rho = c rho + rho c^dag - Tr[(c + c^dag) rho] rho,
//! dW = sqrt(eta) (dr - Tr[(c + c^dag) rho_prev] dt)       (the innovation),
//! ```
//!
//! and `F1` is linear, so with `F2` taken at `rho_prev`
//!
//! ```text
//! theta = A0 + A1 dW + A2 dt,
//! A0 = -F1(rho_prev) / F2,  A1 = -sqrt(eta) F1(H[c] rho_prev) / F2,  A2 = -F1(L rho_prev) / F2.
//! ```
//!
//! The paper's form has no `A0` (it assumes the previous step reached stationarity); keeping it
//! corrects what clipping left over. The terms are expectations of fixed operators, so each step
//! costs a handful of traces: `F1(L rho) = Tr[(K0 + lambda K1) rho]` with the adjoint generator
//! `K0 = i[H_drift, G1] + c^dag G1 c - {c^dag c, G1}/2`, `K1 = i[H_F, G1]`, and
//! `F1(H[c] rho) = Tr[(G1 c + c^dag G1) rho] - Tr[(c + c^dag) rho] F1(rho)`.
//!
//! # Regularisation
//!
//! `F2` vanishes where the filter state is orthogonal in the rotation plane (e.g. the qubit's
//! `A = n_y y + n_z z = 0`, where `F2 = -A/2`), and is positive at a minimum. The denominator is
//! replaced by `F2_reg = -max(-F2, epsilon)` ([`PaqsConfig::epsilon`]): with the wrong curvature
//! the rule becomes a large step along the gradient `F1`, which the bounds then clip. Finally
//! `theta` is clipped to `[lambda_min dt, lambda_max dt]` and `lambda = theta / dt`, and the
//! filter incorporates `dr`. One measurement channel is supported.

mod lanes;
pub use lanes::PaqsLanes;

use super::common::{
    Bounds, C, DelayPredictor, Observable, Setup, commutator, delay_predictor, new_filter,
    restart_filter, target_projector,
};
use crate::{Observation, Policy, PolicyError, Result};
use physics::{DelayLine, EpisodeSpec, Filter, State};
use serde::{Deserialize, Serialize};

/// Configuration of the PaQS policy.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PaqsConfig {
    /// Regularisation of the curvature: the denominator is `-max(-F2, epsilon)`, finite and
    /// positive. Default `1e-3`.
    pub epsilon: f64,
    /// For a Bloch-vector target on a composite model: use the reduced-qubit projector
    /// `|psi_T><psi_T| (x) I` (else `|psi_T, 0><psi_T, 0|`). Default `true`.
    pub reduced: bool,
}

impl Default for PaqsConfig {
    fn default() -> Self {
        Self {
            epsilon: 1e-3,
            reduced: true,
        }
    }
}

/// The PaQS policy: see the module documentation.
#[derive(Debug)]
pub struct Paqs {
    config: PaqsConfig,
    name: String,
    prepared: Option<Prepared>,
    ready: bool,
    /// Its answers still on their way to the system under a loop delay.
    line: Option<DelayLine>,
}

/// The operators one setup fixes, as observables: `F1 = <G1>`, `F2 = <G2>`,
/// `F1(L rho) = <K0> + lambda <K1>`, `F1(H[c] rho) = <J> - <R> <G1>`, `R = c + c^dag`.
#[derive(Debug)]
struct Prepared {
    setup: Setup,
    bounds: Bounds,
    filter: Filter,
    g1: Observable,
    g2: Observable,
    k0: Observable,
    k1: Observable,
    j: Observable,
    record: Observable,
    sqrt_eta: f64,
    /// Under a loop delay: the Lindblad evolution that predicts the filter state through the
    /// answers still on their way, and the interval.
    predictor: Option<DelayPredictor>,
}

/// The expectations of [`Prepared`]'s observables in one filter state.
#[derive(Clone, Copy, Debug)]
struct Expectations {
    g1: f64,
    g2: f64,
    record: f64,
    j: f64,
    k0: f64,
    k1: f64,
}

/// The terms of one step's angle (before clipping).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PaqsTerms {
    /// `F1(rho_prev)`.
    pub f1: f64,
    /// `F2(rho_prev)`.
    pub f2: f64,
    /// `F1(H[c] rho_prev)`.
    pub f1_h: f64,
    /// `F1(L rho_prev)` under the applied control.
    pub f1_l: f64,
    /// The innovation `dW`.
    pub dw: f64,
    /// `theta = (F1 + sqrt(eta) F1_H dW + F1_L dt) / max(-F2, epsilon)`, before clipping.
    pub theta: f64,
}

impl Paqs {
    /// A PaQS policy with `config`.
    pub fn new(config: PaqsConfig) -> Self {
        let name = if config.epsilon == PaqsConfig::default().epsilon {
            "paqs".to_string()
        } else {
            format!("paqs={}", config.epsilon)
        };
        Self {
            config,
            name,
            prepared: None,
            ready: false,
            line: None,
        }
    }

    /// The controller's filter (after `reset`).
    pub fn filter(&self) -> Option<&Filter> {
        self.prepared
            .as_ref()
            .filter(|_| self.ready)
            .map(|p| &p.filter)
    }

    /// The terms of the angle the policy would compute from the current filter state for the
    /// observation `obs`, without acting on it.
    pub fn terms(&self, obs: &Observation<'_>) -> Result<PaqsTerms> {
        let Some(p) = self.prepared.as_ref().filter(|_| self.ready) else {
            return Err(PolicyError::NotReset(self.name.clone()));
        };
        Ok(p.terms(obs, self.config.epsilon))
    }

    fn prepare(&self, spec: &EpisodeSpec) -> Result<Prepared> {
        let model = spec.model.build()?;
        let channels = model.channels();
        if channels.len() != 1 {
            return Err(PolicyError::Unsupported {
                policy: self.name.clone(),
                reason: format!(
                    "PaQS needs exactly one measurement channel; {} has {}",
                    model.name(),
                    channels.len()
                ),
            });
        }
        let p = target_projector(
            model.as_ref(),
            &spec.target,
            self.config.reduced,
            &self.name,
        )?;
        let hf = model.h_control().to_dense();
        let h0 = model.h_drift().to_dense();
        let c = channels[0].op.to_dense();
        let cd = c.adjoint();
        let cdc = &cd * &c;
        let i = C::new(0.0, 1.0);
        let ph = commutator(&p, &hf);
        let g1 = &ph * (-i);
        let g2 = -commutator(&ph, &hf);
        let mut k0 = commutator(&h0, &g1) * i + &cd * &g1 * &c
            - (&cdc * &g1 + &g1 * &cdc) * C::new(0.5, 0.0);
        // The unmeasured dissipators' part of the adjoint generator.
        for l in model.dissipators() {
            let l = l.to_dense();
            let ld = l.adjoint();
            let ldl = &ld * &l;
            k0 += &ld * &g1 * &l - (&ldl * &g1 + &g1 * &ldl) * C::new(0.5, 0.0);
        }
        let k1 = commutator(&hf, &g1) * i;
        let j = &g1 * &c + &cd * &g1;
        let record = &c + &cd;
        Ok(Prepared {
            setup: Setup::of(spec),
            bounds: Bounds::of(spec),
            filter: new_filter(model.as_ref(), spec)?,
            g1: Observable::new(&g1),
            g2: Observable::new(&g2),
            k0: Observable::new(&k0),
            k1: Observable::new(&k1),
            j: Observable::new(&j),
            record: Observable::new(&record),
            sqrt_eta: channels[0].eta.sqrt(),
            predictor: delay_predictor(model.as_ref(), spec, &self.name)?,
        })
    }
}

impl Prepared {
    fn terms(&self, obs: &Observation<'_>, epsilon: f64) -> PaqsTerms {
        let rho: &State = self.filter.state();
        let dr = obs.dr.first().copied().unwrap_or(f64::NAN);
        let [g1, g2, record, j, k0, k1] = self.observables().map(|x| x.expect(rho));
        let e = Expectations {
            g1,
            g2,
            record,
            j,
            k0,
            k1,
        };
        self.terms_of(e, obs.applied.first(), dr, epsilon)
    }

    /// The observables the rule reads, in [`Expectations`]' order.
    fn observables(&self) -> [&Observable; 6] {
        [
            &self.g1,
            &self.g2,
            &self.record,
            &self.j,
            &self.k0,
            &self.k1,
        ]
    }

    /// The terms from the filter state's expectations `e` (of the state before the newest
    /// record `dr`), under the applied control `applied`.
    #[inline]
    fn terms_of(&self, e: Expectations, applied: f64, dr: f64, epsilon: f64) -> PaqsTerms {
        let dt = self.bounds.dt();
        let f1 = e.g1;
        let f2 = e.g2;
        let mean = e.record;
        let f1_h = e.j - mean * f1;
        let f1_l = e.k0 + applied * e.k1;
        let dw = self.sqrt_eta * (dr - mean * dt);
        // theta = -(F1 + sqrt(eta) F1_H dW + F1_L dt) / F2_reg with F2_reg = -max(-F2, eps); the
        // numerator is summed before the division so no inf - inf can arise.
        let num = f1 + self.sqrt_eta * f1_h * dw + f1_l * dt;
        let theta = num / (-f2).max(epsilon);
        PaqsTerms {
            f1,
            f2,
            f1_h,
            f1_l,
            dw,
            theta,
        }
    }

    /// The held control of the (unclipped) angle `theta`: clipped to the bounds; an error for
    /// a NaN angle.
    fn control(&self, theta: f64, name: &str) -> Result<f64> {
        if theta.is_nan() {
            return Err(physics::PhysicsError::Numerical(format!(
                "policy {name} computed a NaN angle (filter state or record not finite)"
            ))
            .into());
        }
        let (tmin, tmax) = self.bounds.theta();
        self.bounds.control(theta.clamp(tmin, tmax), name)
    }
}

impl Default for Paqs {
    fn default() -> Self {
        Self::new(PaqsConfig::default())
    }
}

impl Policy for Paqs {
    fn name(&self) -> &str {
        &self.name
    }

    fn reset(&mut self, spec: &EpisodeSpec) -> Result<()> {
        self.ready = false;
        spec.validate()?;
        crate::common::fixed_target_only(spec, &self.name, "greedy=lookahead follows it")?;
        self.line = Some(DelayLine::new(spec));
        let eps = self.config.epsilon;
        if !(eps.is_finite() && eps > 0.0) {
            return Err(PolicyError::InvalidName(
                self.name.clone(),
                format!("epsilon must be finite and positive, got {eps}"),
            ));
        }
        match &mut self.prepared {
            Some(p) if p.setup == Setup::of(spec) => restart_filter(&mut p.filter, spec)?,
            _ => {
                self.prepared = None;
                self.prepared = Some(self.prepare(spec)?);
            }
        }
        self.ready = true;
        Ok(())
    }

    fn act(&mut self, obs: &Observation<'_>) -> Result<f64> {
        let Some(p) = self.prepared.as_mut().filter(|_| self.ready) else {
            return Err(PolicyError::NotReset(self.name.clone()));
        };
        if obs.dr.len() != 1 {
            return Err(physics::PhysicsError::RecordLength {
                expected: 1,
                got: obs.dr.len(),
            }
            .into());
        }
        let theta = match (&mut p.predictor, &self.line) {
            // Under a loop delay: the stationarity step on the filter state predicted through
            // the answers still on their way (docs/physics.md, "Loop delay"), the newest record
            // included.
            (Some(predictor), Some(line)) => {
                p.filter.update(&obs.applied, obs.dr)?;
                let predicted = predictor.predict(p.filter.state(), line);
                p.g1.expect(&predicted) / (-p.g2.expect(&predicted)).max(self.config.epsilon)
            }
            _ => {
                let theta = p.terms(obs, self.config.epsilon).theta;
                p.filter.update(&obs.applied, obs.dr)?;
                theta
            }
        };
        let control = p.control(theta, &self.name)?;
        if let Some(line) = &mut self.line {
            line.push(control);
        }
        Ok(control)
    }

    fn lane_rule(&self, spec: &EpisodeSpec) -> Result<Option<crate::LaneRule>> {
        Ok(PaqsLanes::of(&self.config, spec)?.map(|p| crate::LaneRule::Paqs(Box::new(p))))
    }
}

/// `paqs[=<epsilon>]`.
impl crate::registry::Analytic for Paqs {
    type Config = PaqsConfig;
    const NAME: &'static str = "paqs";
    fn parse(value: Option<&str>) -> std::result::Result<PaqsConfig, String> {
        Ok(PaqsConfig {
            epsilon: match value {
                None => PaqsConfig::default().epsilon,
                Some(v) => {
                    let e = crate::registry::finite("epsilon", v)?;
                    if e <= 0.0 {
                        return Err(format!("epsilon must be positive, got {e}"));
                    }
                    e
                }
            },
            ..PaqsConfig::default()
        })
    }
    fn value(config: &PaqsConfig) -> Option<String> {
        (config.epsilon != PaqsConfig::default().epsilon).then(|| config.epsilon.to_string())
    }
    fn from_config(config: PaqsConfig) -> Self {
        Paqs::new(config)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::DMatrix;
    use physics::models::{ModelSpec, QubitCavityParams, QubitParams};
    use physics::{Lindblad, Scheme, Simulator, StateData, TargetSpec};

    fn spec(model: ModelSpec, scheme: Scheme, initial: State) -> EpisodeSpec {
        EpisodeSpec {
            model,
            scheme,
            dt: 0.03,
            steps: 100,
            seed: 4,
            episode: 2,
            initial: StateData::from_state(&initial),
            target: TargetSpec::Bloch([0.0, 1.0, 0.0]),
            lambda_min: -4.0,
            lambda_max: 4.0,
            initial_control: 0.3,
            delay_steps: 0,
            detector_bandwidth: 0.0,
            more_controls: Vec::new(),
            target_follows_drift: false,
        }
    }

    fn paper_initial() -> State {
        State::from_bloch(physics::presets::paper_initial_bloch()).unwrap()
    }

    fn trace(x: &DMatrix<C>, rho: &DMatrix<C>) -> f64 {
        (x * rho).trace().re
    }

    /// The operator forms of F1, F2, F1(L rho) and F1(H[c] rho) equal the definitions computed
    /// directly from commutators, the Lindblad generator and H[c] of a test state.
    #[test]
    fn terms_match_their_definitions() {
        let cavity = QubitCavityParams {
            d: 3,
            ..Default::default()
        };
        // Qubit (x) a mixed mode state with a coherence.
        let mut mode = DMatrix::<C>::zeros(cavity.d, cavity.d);
        for k in 0..cavity.d {
            mode[(k, k)] = C::new(1.0 / cavity.d as f64, 0.0);
        }
        mode[(0, 1)] = C::new(0.05, 0.02);
        mode[(1, 0)] = C::new(0.05, -0.02);
        let cavity_init = State::from_bloch([0.5, 0.3, -0.6])
            .unwrap()
            .tensor(&State::density(mode).unwrap());
        for (model, init) in [
            (ModelSpec::Qubit(QubitParams::default()), paper_initial()),
            (
                ModelSpec::Qubit(QubitParams {
                    eps: 0.5,
                    phi: 0.7,
                    ..Default::default()
                }),
                State::from_bloch([0.2, -0.3, 0.4]).unwrap(),
            ),
            (ModelSpec::QubitCavity(cavity), cavity_init),
        ] {
            let s = spec(model.clone(), Scheme::Rouchon, init.clone());
            let mut policy = Paqs::default();
            policy.reset(&s).unwrap();
            let m = model.build().unwrap();
            let p = target_projector(m.as_ref(), &s.target, true, "t").unwrap();
            let hf = m.h_control().to_dense();
            let c = m.channels()[0].op.to_dense();
            let eta = m.channels()[0].eta;
            let rho = init.to_density();
            let i = C::new(0.0, 1.0);
            let comm = |a: &DMatrix<C>, b: &DMatrix<C>| a * b - b * a;
            let f1 = |x: &DMatrix<C>| trace(&p, &(comm(&hf, x) * (-i)));
            let f2 = trace(&p, &(-comm(&hf, &comm(&hf, &rho))));
            let mean = trace(&(&c + c.adjoint()), &rho);
            let hc_rho = &c * &rho + &rho * c.adjoint() - &rho * C::new(mean, 0.0);
            let l_rho = Lindblad::new(m.as_ref()).rhs(&rho, 0.3);
            let dr = [0.05];
            let obs = Observation {
                step: 0,
                dr: &dr,
                applied: (0.3).into(),
            };
            let t = policy.terms(&obs).unwrap();
            assert!((t.f1 - f1(&rho)).abs() < 1e-13, "{} vs {}", t.f1, f1(&rho));
            assert!((t.f2 - f2).abs() < 1e-13);
            assert!((t.f1_h - f1(&hc_rho)).abs() < 1e-13);
            assert!((t.f1_l - f1(&l_rho)).abs() < 1e-13);
            assert!((t.dw - eta.sqrt() * (0.05 - mean * 0.03)).abs() < 1e-15);
            let num = f1(&rho) + eta.sqrt() * f1(&hc_rho) * t.dw + f1(&l_rho) * 0.03;
            assert!((t.theta - num / (-f2).max(1e-3)).abs() < 1e-10 * (1.0 + t.theta.abs()));
        }
    }

    /// Qubit closed form: target +y, H_F = sx/2: F1 = B/2 and F2 = -A/2, so A0 = B/A, the
    /// small-angle limit of the greedy atan2(B, A).
    #[test]
    fn qubit_coefficients_are_the_greedy_small_angle_limit() {
        let r = [0.3, 0.5, 0.2];
        let s = spec(
            ModelSpec::Qubit(QubitParams::default()),
            Scheme::Rouchon,
            State::from_bloch(r).unwrap(),
        );
        let mut policy = Paqs::default();
        policy.reset(&s).unwrap();
        let t = policy
            .terms(&Observation {
                step: 0,
                dr: &[0.0],
                applied: (0.0).into(),
            })
            .unwrap();
        let (a, b) = (r[1], r[2]);
        // A = n_y y + n_z z = y, B = n_z y - n_y z = -z.
        assert!((t.f1 - (-b) / 2.0).abs() < 1e-15);
        assert!((t.f2 + a / 2.0).abs() < 1e-15);
    }

    /// With the Euler filter the update is exactly rho_prev + L dt + sqrt(eta) H[c] dW, so the
    /// linearised angle equals -F1(rho_k) / F2_reg(rho_prev) with rho_k the filter after the step.
    #[test]
    fn linearisation_is_exact_for_the_euler_filter() {
        let s = spec(
            ModelSpec::Qubit(QubitParams::default()),
            Scheme::Euler,
            paper_initial(),
        );
        let mut policy = Paqs::default();
        policy.reset(&s).unwrap();
        let mut sim = Simulator::new(s.clone()).unwrap();
        let mut lambda = s.initial_control;
        for k in 0..50 {
            let dr = sim.advance(lambda).unwrap().unwrap().to_vec();
            let obs = Observation {
                step: k,
                dr: &dr,
                applied: lambda.into(),
            };
            let t = policy.terms(&obs).unwrap();
            let next = policy.act(&obs).unwrap();
            let p = policy.prepared.as_ref().unwrap();
            let f1_after = p.g1.expect(p.filter.state());
            let expect = f1_after / (-t.f2).max(1e-3);
            assert!(
                (t.theta - expect).abs() < 1e-12 * (1.0 + expect.abs()),
                "step {k}: {} vs {expect}",
                t.theta
            );
            let (lo, hi) = (s.lambda_min, s.lambda_max);
            assert!((lo..=hi).contains(&next));
            lambda = next;
        }
    }

    /// Tiny efficiency and tiny regularisation keep the output finite and within bounds.
    #[test]
    fn tiny_eta_and_epsilon_stay_finite() {
        for (eta, epsilon) in [(1e-9, 1e-3), (0.7, 1e-300), (1e-9, f64::MIN_POSITIVE)] {
            let s = spec(
                ModelSpec::Qubit(QubitParams {
                    eta,
                    ..Default::default()
                }),
                Scheme::Rouchon,
                paper_initial(),
            );
            let mut policy = Paqs::new(PaqsConfig {
                epsilon,
                ..Default::default()
            });
            policy.reset(&s).unwrap();
            let mut sim = Simulator::new(s.clone()).unwrap();
            let mut lambda = s.initial_control;
            for k in 0..s.steps {
                let dr = sim.advance(lambda).unwrap().unwrap().to_vec();
                let next = policy
                    .act(&Observation {
                        step: k as u64,
                        dr: &dr,
                        applied: lambda.into(),
                    })
                    .unwrap();
                assert!(s.in_bounds(next), "eta {eta}, eps {epsilon}: {next}");
                lambda = next;
            }
        }
    }

    #[test]
    fn invalid_epsilon_is_rejected() {
        let s = spec(
            ModelSpec::Qubit(QubitParams::default()),
            Scheme::Rouchon,
            paper_initial(),
        );
        for epsilon in [0.0, -1.0, f64::NAN, f64::INFINITY] {
            let mut p = Paqs::new(PaqsConfig {
                epsilon,
                ..Default::default()
            });
            assert!(matches!(p.reset(&s), Err(PolicyError::InvalidName(..))));
        }
    }
}
