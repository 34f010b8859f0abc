//! The greedy rule for a model with several control Hamiltonians, `H = H_drift + sum_k lambda_k
//! H_k` (docs/physics.md, "Several controls"): the controls in the box of their bounds that
//! maximise the filter state's fidelity after the interval they act on.
//!
//! - By default (the instantaneous rotation, as for one control): `Tr[P U rho U^dag]` with
//!   `U = exp(-i dt sum_k lambda_k H_k)`. On a two-level system in closed form: each `H_k =
//!   delta_k I + h_k . sigma`, so `U` rotates the Bloch vector `r` by the angle `|w|` about
//!   `w = 2 dt sum_k lambda_k h_k` (right-handed, Rodrigues' formula) and `F = (1 + n . R r) / 2`;
//!   above two levels by the eigendecomposition of `sum_k lambda_k H_k`.
//! - `greedy=lookahead`: the fidelity at the end of the interval under the whole Lindblad
//!   evolution (drift and dissipation) of the filter state under the candidate controls.
//!
//! The search: a product grid over the box (at least 9 points per control and at least
//! [`super::GreedyConfig::grid`] in all), then coordinate-wise refinement about the best point
//! (a grid and golden-section search along each control in turn, at halving widths, to 1e-9),
//! each move kept only where it raises the fidelity.

use super::{GreedyConfig, cross, dot, maximise_on_grid_to};
use crate::common::{C, DelayPredictor, MAX_PREDICTED_DIM, qubit_bloch};
use crate::{PolicyError, Result};
use nalgebra::{DMatrix, SymmetricEigen};
use physics::models::control_hamiltonians;
use physics::{Controls, DelayLine, Lindblad, Model, Propagator, State};

/// The fewest grid points per control of the box search.
const MIN_POINTS_PER_CONTROL: usize = 9;

/// Sweeps of the coordinate-wise refinement.
const SWEEPS: usize = 3;

/// Relative width at which each line search of the refinement stops (the controls' precision,
/// far below what a record's noise resolves).
const LINE_TOLERANCE: f64 = 1e-9;

/// The objective the rule maximises over the controls.
#[derive(Debug)]
enum Objective {
    /// The instantaneous rotation of a two-level system: each control's `h_k` (the Pauli part
    /// of `H_k`) and the target's Bloch vector.
    Bloch { h: Vec<[f64; 3]>, n: [f64; 3] },
    /// The instantaneous rotation, any dimension: the dense control Hamiltonians and the
    /// target projector.
    Rotation {
        hs: Vec<DMatrix<C>>,
        projector: DMatrix<C>,
    },
    /// The Lindblad evolution over the interval and the target projector.
    Lookahead {
        propagator: Box<Propagator>,
        projector: DMatrix<C>,
    },
}

/// What one setup of a several-control episode fixes: the objective, the bounds and the grid.
#[derive(Debug)]
pub(super) struct SeveralRule {
    objective: Objective,
    axes: Vec<(f64, f64)>,
    dt: f64,
    grid: usize,
}

/// The Bloch vector of a two-level projector `P = (1 + n . sigma) / 2`.
fn bloch_of_projector(p: &DMatrix<C>) -> [f64; 3] {
    [
        2.0 * p[(1, 0)].re,
        2.0 * p[(1, 0)].im,
        (p[(0, 0)] - p[(1, 1)]).re,
    ]
}

/// The Pauli part `h` of a 2x2 Hermitian `H = delta I + h . sigma`.
fn pauli_part(h: &DMatrix<C>) -> [f64; 3] {
    [h[(1, 0)].re, h[(1, 0)].im, 0.5 * (h[(0, 0)] - h[(1, 1)]).re]
}

/// `Tr[A B]` of two dense matrices.
fn trace_product(a: &DMatrix<C>, b: &DMatrix<C>) -> f64 {
    let n = a.nrows();
    let mut sum = 0.0;
    for i in 0..n {
        for j in 0..n {
            sum += (a[(i, j)] * b[(j, i)]).re;
        }
    }
    sum
}

impl SeveralRule {
    /// The rule of `model` (every control Hamiltonian) for the target projector `projector`,
    /// the bounds `axes` of the controls and the time step, with `config`'s least grid and
    /// lookahead; `force_numeric` takes the eigendecomposition even for two levels (the closed
    /// form's cross-check).
    pub(super) fn new(
        model: &dyn Model,
        projector: DMatrix<C>,
        axes: Vec<(f64, f64)>,
        dt: f64,
        config: &GreedyConfig,
        policy: &str,
    ) -> Result<Self> {
        let (grid, lookahead, force_numeric) =
            (config.grid, config.lookahead, config.force_numeric);
        if model.dim() > MAX_PREDICTED_DIM {
            return Err(PolicyError::Unsupported {
                policy: policy.to_string(),
                reason: format!(
                    "the rule for several controls works on dense matrices, up to dimension {MAX_PREDICTED_DIM}; {} has {}",
                    model.name(),
                    model.dim()
                ),
            });
        }
        let hs: Vec<DMatrix<C>> = control_hamiltonians(model).map(|h| h.to_dense()).collect();
        let objective = if lookahead {
            Objective::Lookahead {
                propagator: Box::new(Propagator::new(Lindblad::new(model))),
                projector,
            }
        } else if model.dim() == 2 && !force_numeric {
            Objective::Bloch {
                h: hs.iter().map(pauli_part).collect(),
                n: bloch_of_projector(&projector),
            }
        } else {
            Objective::Rotation { hs, projector }
        };
        Ok(Self {
            objective,
            axes,
            dt,
            grid,
        })
    }

    /// The controls that maximise the objective for `state`, predicted forward through `line`
    /// by `predictor` where the rule compensates a loop delay.
    pub(super) fn decide(
        &mut self,
        state: &State,
        predictor: Option<(&mut DelayPredictor, &DelayLine)>,
    ) -> Controls {
        let predicted;
        let state = match predictor {
            Some((p, line)) => {
                predicted = p.predict(state, line);
                &predicted
            }
            None => state,
        };
        let loaded = self.load(state);
        let Self {
            objective,
            axes,
            dt,
            grid,
        } = self;
        search(axes, *grid, |lambda| value(objective, *dt, &loaded, lambda))
    }

    /// Aims at the target projector `p` from now on (a target that follows the drift).
    pub(super) fn aim(&mut self, p: DMatrix<C>) {
        match &mut self.objective {
            Objective::Bloch { n, .. } => *n = bloch_of_projector(&p),
            Objective::Rotation { projector, .. } | Objective::Lookahead { projector, .. } => {
                *projector = p
            }
        }
    }

    /// What the objective needs of `state`: its Bloch vector on two levels, else its density
    /// matrix.
    fn load(&self, state: &State) -> Loaded {
        match self.objective {
            Objective::Bloch { .. } => Loaded::Bloch(qubit_bloch(state)),
            _ => Loaded::Density(state.to_density()),
        }
    }
}

/// A state as an objective reads it.
#[derive(Debug)]
enum Loaded {
    Bloch([f64; 3]),
    Density(DMatrix<C>),
}

/// The objective at the controls `lambda` for the loaded state.
fn value(objective: &mut Objective, dt: f64, state: &Loaded, lambda: &[f64]) -> f64 {
    match (objective, state) {
        (Objective::Bloch { h, n }, Loaded::Bloch(r)) => {
            let r = *r;
            let mut w = [0.0; 3];
            for (hk, l) in h.iter().zip(lambda) {
                for i in 0..3 {
                    w[i] += 2.0 * dt * l * hk[i];
                }
            }
            let phi = dot(w, w).sqrt();
            let rotated = if phi > 0.0 {
                let u = [w[0] / phi, w[1] / phi, w[2] / phi];
                let (c, s) = (phi.cos(), phi.sin());
                let ur = dot(u, r);
                let uxr = cross(u, r);
                [0, 1, 2].map(|i| r[i] * c + uxr[i] * s + u[i] * ur * (1.0 - c))
            } else {
                r
            };
            0.5 * (1.0 + dot(*n, rotated))
        }
        (Objective::Rotation { hs, projector }, Loaded::Density(rho)) => {
            let dim = rho.nrows();
            let mut h = DMatrix::<C>::zeros(dim, dim);
            for (hk, l) in hs.iter().zip(lambda) {
                h += hk * C::new(*l, 0.0);
            }
            let eig = SymmetricEigen::new(h);
            let phases =
                DMatrix::from_diagonal(&eig.eigenvalues.map(|e| C::from_polar(1.0, -e * dt)));
            let u = &eig.eigenvectors * phases * eig.eigenvectors.adjoint();
            trace_product(projector, &(&u * rho * u.adjoint()))
        }
        (
            Objective::Lookahead {
                propagator,
                projector,
            },
            Loaded::Density(rho),
        ) => {
            let mut end = rho.clone();
            propagator.evolve_controls(&mut end, lambda, dt, 4);
            trace_product(projector, &end)
        }
        _ => unreachable!("a state is loaded for its own objective (SeveralRule::load)"),
    }
}

/// The maximiser of `f` over the box `axes`: the best point of a product grid, refined control
/// by control (see the module documentation).
fn search(axes: &[(f64, f64)], grid: usize, mut f: impl FnMut(&[f64]) -> f64) -> Controls {
    let n = axes.len();
    let mut points = MIN_POINTS_PER_CONTROL;
    while points.saturating_pow(n as u32) < grid {
        points += 1;
    }
    let at = |k: usize, i: usize| {
        let (lo, hi) = axes[k];
        if i + 1 == points {
            hi
        } else {
            lo + (hi - lo) * i as f64 / (points - 1) as f64
        }
    };
    let mut best = Controls::splat(0.0, n);
    let mut best_f = f64::NEG_INFINITY;
    let mut x = best;
    let mut index = vec![0usize; n];
    'grid: loop {
        for (k, i) in index.iter().enumerate() {
            x[k] = at(k, *i);
        }
        let v = f(&x);
        if v > best_f {
            best_f = v;
            best = x;
        }
        for i in index.iter_mut() {
            *i += 1;
            if *i < points {
                continue 'grid;
            }
            *i = 0;
        }
        break;
    }
    let mut widths: Vec<f64> = axes
        .iter()
        .map(|(lo, hi)| (hi - lo) / (points - 1) as f64)
        .collect();
    for _ in 0..SWEEPS {
        for k in 0..n {
            let (lo, hi) = axes[k];
            let (a, b) = ((best[k] - widths[k]).max(lo), (best[k] + widths[k]).min(hi));
            let mut trial = best;
            let t = maximise_on_grid_to(
                |t| {
                    trial[k] = t;
                    f(&trial)
                },
                a,
                b,
                5,
                LINE_TOLERANCE,
            );
            trial[k] = t;
            let v = f(&trial);
            if v > best_f {
                best_f = v;
                best = trial;
            }
            widths[k] *= 0.5;
        }
    }
    best
}

#[cfg(test)]
mod tests {
    use super::*;
    use physics::models::{Qubit, QubitParams};
    use physics::operators::{sigma_x, sigma_y};

    /// The two-level closed form is the eigendecomposition's rotation, for drives about x and
    /// y (on a detuned qubit, so the Hamiltonians are not all there is).
    #[test]
    fn the_closed_form_is_the_rotation() {
        let q = Qubit::new(QubitParams {
            eps: 0.3,
            ..Default::default()
        })
        .unwrap();
        let mut spec = physics::models::CustomModel::spec_of(&q, "xy");
        let half = C::new(0.5, 0.0);
        spec.h_control = physics::models::OpData::from_op(&sigma_x().scaled(half));
        spec.more_controls = vec![physics::models::OpData::from_op(&sigma_y().scaled(half))];
        let model = physics::models::CustomModel::new(&spec).unwrap();
        let target = State::pure_from_bloch([0.6, 0.0, 0.8])
            .unwrap()
            .to_density();
        let axes = vec![(-4.0, 4.0), (-4.0, 4.0)];
        let rule = |numeric| {
            let config = GreedyConfig {
                force_numeric: numeric,
                ..GreedyConfig::default()
            };
            SeveralRule::new(&model, target.clone(), axes.clone(), 0.07, &config, "g").unwrap()
        };
        let (mut closed, mut numeric) = (rule(false), rule(true));
        assert!(matches!(closed.objective, Objective::Bloch { .. }));
        assert!(matches!(numeric.objective, Objective::Rotation { .. }));
        let mut worst: f64 = 0.0;
        for (k, r) in [
            [0.1, 0.2, 0.3],
            [0.0, 0.0, 1.0],
            [-0.5, 0.7, 0.1],
            [0.6, 0.0, 0.8],
        ]
        .into_iter()
        .enumerate()
        {
            let s = State::from_bloch(r).unwrap();
            let (a, b) = (closed.load(&s), numeric.load(&s));
            for lambda in [[0.0, 0.0], [1.0, -2.0], [4.0, 4.0], [-3.3, 0.2 * k as f64]] {
                let x = value(&mut closed.objective, 0.07, &a, &lambda);
                let y = value(&mut numeric.objective, 0.07, &b, &lambda);
                worst = worst.max((x - y).abs());
            }
        }
        assert!(
            worst < 1e-14,
            "closed form and rotation differ by {worst:e}"
        );
        // At rest the fidelity is the overlap itself; a drive changes it.
        let s = State::from_bloch([0.0, 0.0, 1.0]).unwrap();
        let a = closed.load(&s);
        assert!((value(&mut closed.objective, 0.07, &a, &[0.0, 0.0]) - 0.9).abs() < 1e-14);
        assert!(value(&mut closed.objective, 0.07, &a, &[0.0, 4.0]) > 0.9);
    }

    #[test]
    fn the_box_search_finds_an_interior_maximum_and_a_corner() {
        let axes = [(-2.0, 2.0), (-1.0, 3.0)];
        let peak = search(&axes, 33, |x| -(x[0] - 0.3).powi(2) - (x[1] - 1.7).powi(2));
        assert!(
            (peak[0] - 0.3).abs() < 1e-6 && (peak[1] - 1.7).abs() < 1e-6,
            "{peak:?}"
        );
        let corner = search(&axes, 33, |x| x[0] - x[1]);
        assert_eq!(&*corner, &[2.0, -1.0]);
    }
}
