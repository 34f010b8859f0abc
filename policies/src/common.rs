//! Pieces shared by the filter-based policies (greedy, PaQS, optimal): the fidelity projector of an
//! episode's target, the controller's filter, dense expectation values and the conversion from
//! a rotation angle `theta` to a held control `lambda = theta / dt`, the Bloch vector of a
//! qubit state, and the spec a policy assumes (`greedy=eps:<eps>`).

use crate::{PolicyError, Result};
use nalgebra::DMatrix;
use num_complex::Complex64;
use physics::episode::ControlAxis;
use physics::{EpisodeSpec, Filter, Model, ModelSpec, QubitLanes, Scheme, State, TargetSpec};

pub(crate) type C = Complex64;

/// The parts of an episode spec that fix a filter-based policy's precomputed operators; two
/// episodes with equal setups (an ensemble) reuse them and only restart the filter.
#[derive(Clone, Debug, PartialEq)]
pub(crate) struct Setup {
    model: ModelSpec,
    scheme: Scheme,
    dt: f64,
    target: TargetSpec,
    lambda_min: f64,
    lambda_max: f64,
    delay_steps: usize,
    detector_bandwidth: f64,
    more_controls: Vec<ControlAxis>,
    target_follows_drift: bool,
}

impl Setup {
    pub(crate) fn of(spec: &EpisodeSpec) -> Self {
        Self {
            model: spec.model.clone(),
            scheme: spec.scheme,
            dt: spec.dt,
            target: spec.target.clone(),
            lambda_min: spec.lambda_min,
            lambda_max: spec.lambda_max,
            delay_steps: spec.delay_steps,
            detector_bandwidth: spec.detector_bandwidth,
            more_controls: spec.more_controls.clone(),
            target_follows_drift: spec.target_follows_drift,
        }
    }
}

/// The projector `P` whose expectation `Tr[P rho]` is the fidelity a policy maximises:
///
/// - a pure target `psi_T` of the whole system: `P = |psi_T><psi_T|`;
/// - a Bloch target with `reduced`: `P = |psi_T><psi_T| (x) I`, so `Tr[P rho]` is the fidelity of
///   the reduced qubit state (the qubit is the first factor), which is what the simulator reports;
/// - a Bloch target without `reduced`: `P = |psi_T, 0><psi_T, 0|`, the other factor in |0>.
///
/// On a bare qubit both Bloch variants coincide.
pub(crate) fn target_projector(
    model: &dyn Model,
    target: &TargetSpec,
    reduced: bool,
    policy: &str,
) -> Result<DMatrix<C>> {
    let dim = model.dim();
    if let TargetSpec::Bloch(_) = target
        && !model.has_qubit()
    {
        return Err(PolicyError::Unsupported {
            policy: policy.to_string(),
            reason: format!(
                "a Bloch-vector target needs a model with one qubit; {} has none",
                model.name()
            ),
        });
    }
    match target {
        TargetSpec::Bloch(n) if reduced => {
            let State::Pure(q) = State::pure_from_bloch(*n)? else {
                unreachable!("pure_from_bloch returns a state vector")
            };
            let rest = dim / 2;
            if rest * 2 != dim {
                return Err(physics::PhysicsError::DimensionMismatch {
                    expected: 2 * rest,
                    got: dim,
                }
                .into());
            }
            let pq = &q * q.adjoint();
            Ok(pq.kronecker(&DMatrix::<C>::identity(rest, rest)))
        }
        _ => {
            let v = target.to_vector(dim)?;
            Ok(&v * v.adjoint())
        }
    }
}

/// A target that follows the drift ([`EpisodeSpec::target_follows_drift`]) as a rule aims at
/// it: where the interval its answer acts on ends.
#[derive(Clone, Debug)]
pub(crate) struct MovingTarget {
    target: physics::MovingTarget,
    /// Intervals from a measurement's start to the end of the interval its answer acts on,
    /// `2 + K` under a loop delay `K`, and their length `dt`.
    ahead: u64,
    dt: f64,
}

impl MovingTarget {
    /// The moving target of `spec` on `model`, `None` for a fixed target. A Bloch-vector target
    /// moves on a bare qubit only.
    pub(crate) fn of(model: &dyn Model, spec: &EpisodeSpec) -> Result<Option<Self>> {
        if !spec.target_follows_drift {
            return Ok(None);
        }
        Ok(Some(Self {
            target: physics::MovingTarget::new(model, &spec.target.to_target())?,
            ahead: 2 + spec.delay_steps as u64,
            dt: spec.dt,
        }))
    }

    /// The projector on the target where the interval the answer to measurement `step` acts
    /// on ends, `t_(step + 2 + K)`.
    pub(crate) fn projector_after(&self, step: u64) -> DMatrix<C> {
        let v = self.target.at((step + self.ahead) as f64 * self.dt);
        &v * v.adjoint()
    }
}

/// Refuses a target that follows the drift, for a rule that holds a fixed one.
pub(crate) fn fixed_target_only(spec: &EpisodeSpec, policy: &str, instead: &str) -> Result<()> {
    if spec.target_follows_drift {
        return Err(PolicyError::Unsupported {
            policy: policy.to_string(),
            reason: format!("its target is fixed; this episode's follows the drift ({instead})"),
        });
    }
    Ok(())
}

/// The controller's filter of `spec`: its scheme, from the announced initial state (a density
/// matrix unless the scheme is SSE).
pub(crate) fn new_filter(model: &dyn Model, spec: &EpisodeSpec) -> Result<Filter> {
    Ok(Filter::new(model, spec.scheme, spec.dt, spec.initial.to_state()?)?.reading_through(spec))
}

/// Restarts `filter` from `spec`'s announced initial state (same model, scheme and step).
pub(crate) fn restart_filter(filter: &mut Filter, spec: &EpisodeSpec) -> Result<()> {
    let initial = spec.initial.to_state()?;
    let scheme = filter.stepper().scheme();
    if let (true, State::Density(_)) = (scheme.pure_states(), &initial) {
        return Err(physics::PhysicsError::StateKind {
            scheme: scheme.name(),
            kind: "density",
        }
        .into());
    }
    Ok(filter.reset(initial)?)
}

/// An episode's control bounds and time step: rotation angles `theta = lambda dt` and back.
#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) struct Bounds {
    lambda_min: f64,
    lambda_max: f64,
    dt: f64,
}

impl Bounds {
    pub(crate) fn of(spec: &EpisodeSpec) -> Self {
        Self {
            lambda_min: spec.lambda_min,
            lambda_max: spec.lambda_max,
            dt: spec.dt,
        }
    }

    /// The time step.
    pub(crate) fn dt(&self) -> f64 {
        self.dt
    }

    /// The feasible rotation angles `[lambda_min dt, lambda_max dt]`.
    pub(crate) fn theta(&self) -> (f64, f64) {
        (self.lambda_min * self.dt, self.lambda_max * self.dt)
    }

    /// Clips a control to the bounds.
    pub(crate) fn clip(&self, lambda: f64) -> f64 {
        lambda.clamp(self.lambda_min, self.lambda_max)
    }

    /// The held control of rotation angle `theta`, clipped to the bounds (clipping `theta` alone
    /// can leave `theta / dt` one rounding step outside them); an error if it is not finite.
    pub(crate) fn control(&self, theta: f64, policy: &str) -> Result<f64> {
        let lambda = self.clip(theta / self.dt);
        if lambda.is_finite() {
            Ok(lambda)
        } else {
            Err(physics::PhysicsError::Numerical(format!(
                "policy {policy} computed a non-finite rotation angle {theta}"
            ))
            .into())
        }
    }
}

/// A dense Hermitian observable `X` with an allocation-free `Tr[X rho]` (stored transposed, so
/// the trace is an element-wise product with nalgebra's column-major `rho`).
#[derive(Clone, Debug)]
pub(crate) struct Observable {
    xt: DMatrix<C>,
}

impl Observable {
    pub(crate) fn new(x: &DMatrix<C>) -> Self {
        Self { xt: x.transpose() }
    }

    /// `Re Tr[X rho]` (or `Re <psi|X|psi>`).
    pub(crate) fn expect(&self, state: &State) -> f64 {
        match state {
            State::Density(rho) => self
                .xt
                .iter()
                .zip(rho.iter())
                .map(|(a, b)| a.re * b.re - a.im * b.im)
                .sum(),
            State::Pure(psi) => {
                // <psi|X|psi> = sum_ij conj(psi_i) X_ij psi_j, X_ij = xt[(j, i)].
                let n = psi.len();
                let mut acc = C::new(0.0, 0.0);
                for i in 0..n {
                    let mut row = C::new(0.0, 0.0);
                    for j in 0..n {
                        row += self.xt[(j, i)] * psi[j];
                    }
                    acc += psi[i].conj() * row;
                }
                acc.re
            }
        }
    }

    /// A qubit observable's entries as [`Observable::expect`] walks them (`None` for another
    /// dimension), for [`QubitObservable::expect_lane`].
    pub(crate) fn qubit(&self) -> Option<QubitObservable> {
        let xt: [C; 4] = self.xt.as_slice().try_into().ok()?;
        Some(QubitObservable { xt })
    }
}

/// A qubit [`Observable`] read on [`QubitLanes`].
#[derive(Clone, Copy, Debug)]
pub(crate) struct QubitObservable {
    /// `X^T` column-major (nalgebra's storage order).
    xt: [C; 4],
}

impl QubitObservable {
    /// `Re Tr[X rho]` of lane `l` of `lanes`: [`Observable::expect`] of the lane's density
    /// matrix as the one-trajectory kernel returns it, operation for operation (the same
    /// products, summed in the same order).
    #[inline]
    pub(crate) fn expect_lane(&self, lanes: &QubitLanes, l: usize) -> f64 {
        let [a00, a01, a10, a11] = lanes.lane(l).0;
        // Column-major, as `expect` walks nalgebra's storage.
        self.xt
            .iter()
            .zip([a00, a10, a01, a11])
            .map(|(a, b)| a.re * b.re - a.im * b.im)
            .sum()
    }
}

/// `[a, b] = a b - b a`.
pub(crate) fn commutator(a: &DMatrix<C>, b: &DMatrix<C>) -> DMatrix<C> {
    a * b - b * a
}

/// The Bloch vector of a qubit state, without allocating.
pub(crate) fn qubit_bloch(s: &State) -> [f64; 3] {
    match s {
        State::Density(m) => {
            let r10 = m[(1, 0)];
            [2.0 * r10.re, 2.0 * r10.im, (m[(0, 0)] - m[(1, 1)]).re]
        }
        State::Pure(v) => {
            let (a, b) = (v[0], v[1]);
            let r10 = b * a.conj();
            [2.0 * r10.re, 2.0 * r10.im, a.norm_sqr() - b.norm_sqr()]
        }
    }
}

/// `spec` with the detuning the policy assumes (qubit models only): the episode a filter of
/// an assumed bias (`greedy=eps:E`) integrates.
pub fn assumed(spec: &EpisodeSpec, eps: Option<f64>, name: &str) -> Result<EpisodeSpec> {
    let Some(eps) = eps else {
        return Ok(spec.clone());
    };
    let mut out = spec.clone();
    match &mut out.model {
        ModelSpec::Qubit(p) => p.eps = eps,
        ModelSpec::QubitCavity(p) => p.eps = eps,
        other => {
            return Err(PolicyError::Unsupported {
                policy: name.to_string(),
                reason: format!("an assumed eps needs a qubit model, not {}", other.name()),
            });
        }
    }
    Ok(out)
}

/// Largest dimension whose loop-delay compensation (the dense Lindblad prediction) the
/// filter-based rules run.
pub(crate) const MAX_PREDICTED_DIM: usize = 64;

/// The predictor of a rule that compensates the loop delay of `spec` (docs/physics.md, "Loop
/// delay"): the Lindblad evolution of `model` and the interval it evolves over; `None` without
/// a delay. Refused above [`MAX_PREDICTED_DIM`].
pub(crate) fn delay_predictor(
    model: &dyn physics::Model,
    spec: &EpisodeSpec,
    policy: &str,
) -> Result<Option<DelayPredictor>> {
    if spec.delay_steps == 0 {
        return Ok(None);
    }
    if model.dim() > MAX_PREDICTED_DIM {
        return Err(PolicyError::Unsupported {
            policy: policy.to_string(),
            reason: format!(
                "compensating a loop delay predicts with dense matrices, up to dimension {MAX_PREDICTED_DIM}; {} has {}",
                model.name(),
                model.dim()
            ),
        });
    }
    Ok(Some(DelayPredictor {
        propagator: physics::Propagator::new(physics::Lindblad::new(model)),
        dt: spec.dt,
    }))
}

/// What a compensating rule predicts with: the Lindblad evolution over one interval.
#[derive(Clone, Debug)]
pub(crate) struct DelayPredictor {
    propagator: physics::Propagator,
    dt: f64,
}

impl DelayPredictor {
    /// `state` carried through the intervals the answers on their way in `line` will be held
    /// over (the expected state, without the records still to come).
    pub(crate) fn predict(&mut self, state: &State, line: &physics::DelayLine) -> State {
        let mut rho = state.to_density();
        for lambda in line.pending_controls() {
            self.propagator
                .evolve_controls(&mut rho, &lambda, self.dt, 4);
        }
        State::Density(rho)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use physics::models::{QubitCavity, QubitCavityParams};

    #[test]
    fn reduced_projector_gives_reduced_qubit_fidelity() {
        let m = QubitCavity::new(QubitCavityParams {
            d: 3,
            ..Default::default()
        })
        .unwrap();
        let n = [0.0, 1.0, 0.0];
        let p = target_projector(&m, &TargetSpec::Bloch(n), true, "t").unwrap();
        let full = target_projector(&m, &TargetSpec::Bloch(n), false, "t").unwrap();
        // Qubit Bloch (0.3, 0.4, 0.5) with the mode in a mixed state.
        let q = State::from_bloch([0.3, 0.4, 0.5]).unwrap();
        let mode = State::maximally_mixed(3);
        let rho = q.tensor(&mode);
        let f = Observable::new(&p).expect(&rho);
        assert!((f - 0.5 * (1.0 + 0.4)).abs() < 1e-14, "{f}");
        // Overlap with |psi_T, 0>: the reduced fidelity times the vacuum weight 1/3.
        let g = Observable::new(&full).expect(&rho);
        assert!((g - 0.7 / 3.0).abs() < 1e-14, "{g}");
        // The pure-state path agrees with the density path.
        let psi = State::pure_from_bloch([0.6, 0.0, 0.8])
            .unwrap()
            .tensor(&State::basis(3, 1).unwrap());
        let a = Observable::new(&p).expect(&psi);
        let b = Observable::new(&p).expect(&psi.clone().into_density());
        assert!((a - b).abs() < 1e-14 && (a - 0.5).abs() < 1e-14, "{a} {b}");
    }
}
