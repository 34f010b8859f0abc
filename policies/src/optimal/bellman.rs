//! The finite-horizon Bellman recursion over the qubit filter's Bloch vector.
//!
//! The filter's state after `k` intervals, `rho_k`, is the conditional state of the qubit
//! given the record, so the expected fidelity of the true state equals the expected fidelity
//! of the filter, and the filter's state is a sufficient statistic: the optimal feedback is a
//! function of `(k, rho_k)`. With the timing of every episode (control `a_{k+1}`, chosen from
//! `dr_0..dr_k`, is held over interval `k + 1`; interval 0 holds the spec's initial control),
//! the decisions are `a_1 .. a_{N-1}`, and
//!
//! - time-averaged fidelity, `J = (1/N) sum_{k=1..N} F(rho_k)`:
//!   `V_N(r) = F(r)`, `V_k(r) = F(r) + max_a E[V_{k+1}(Phi(r, a, dr))]`;
//! - final fidelity, `J = F(rho_N)`:
//!   `V_N(r) = F(r)`, `V_k(r) = max_a E[V_{k+1}(Phi(r, a, dr))]`;
//!
//! where `Phi` is the filter's own step (the simulator's map, [`physics::QubitKernel`]) and
//! the expectation is over the record `dr = Tr[(c + c^dag) rho] dt + sqrt(dt / eta) xi`,
//! `xi ~ N(0, 1)`, taken by Gauss-Hermite quadrature. `F(r) = (1 + n.r) / 2` for the target's
//! Bloch vector `n`. The value of an episode is `E[V_1(rho_1)]` over the first record, and
//! (divided by `N` for the average) it is what the optimal policy's Monte Carlo mean must
//! reproduce within the grid's interpolation error.

use super::grid::BlochGrid;
use super::quadrature::gauss_hermite;
use physics::{Mat2, QubitKernel, Scheme};
use rayon::prelude::*;

/// Which fidelity the policy maximises.
#[derive(
    Clone, Copy, Debug, Default, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize,
)]
#[serde(rename_all = "kebab-case")]
pub enum Objective {
    /// The mean of `F(t_k)` over `k = 1..N`: holding the target (stabilisation).
    #[default]
    Average,
    /// `F(t_N)`: reaching the target at the known final time.
    Final,
}

impl std::str::FromStr for Objective {
    type Err = String;

    /// `average` or `final`.
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "average" => Ok(Objective::Average),
            "final" => Ok(Objective::Final),
            other => Err(format!(
                "unknown objective {other:?} (expected average or final)"
            )),
        }
    }
}

/// One qubit control problem: the map, the noise, the horizon, the controls and the target.
#[derive(Clone, Debug)]
pub struct Problem {
    /// The filter's one-interval map.
    pub kernel: QubitKernel,
    /// Euler or Rouchon (SSE runs as Rouchon, which it equals at `eta = 1`).
    pub scheme: Scheme,
    /// Time step.
    pub dt: f64,
    /// Detection efficiency (the record's noise is `sqrt(dt / eta) xi`).
    pub eta: f64,
    /// Intervals per episode, `N`.
    pub steps: usize,
    /// The control set of the recursion.
    pub controls: Vec<f64>,
    /// The target's Bloch vector.
    pub target: [f64; 3],
    /// The objective.
    pub objective: Objective,
    /// Gauss-Hermite nodes and weights of `xi`.
    pub quadrature: Vec<(f64, f64)>,
}

/// The value functions `V_1 .. V_N` on one grid.
#[derive(Clone, Debug)]
pub struct Solution {
    /// The grid.
    pub grid: BlochGrid,
    /// `values[k - 1]` is `V_k` at the grid's nodes.
    pub values: Vec<Vec<f64>>,
}

/// The density matrix of Bloch vector `r`.
pub fn density(r: [f64; 3]) -> Mat2 {
    use num_complex::Complex64 as C;
    let [x, y, z] = r;
    Mat2([
        C::new((1.0 + z) / 2.0, 0.0),
        C::new(x / 2.0, -y / 2.0),
        C::new(x / 2.0, y / 2.0),
        C::new((1.0 - z) / 2.0, 0.0),
    ])
}

/// The Bloch vector of a density matrix.
pub fn bloch(rho: &Mat2) -> [f64; 3] {
    let r10 = rho.0[2];
    [2.0 * r10.re, 2.0 * r10.im, (rho.0[0] - rho.0[3]).re]
}

/// `count` controls evenly spaced over `[lo, hi]` (one control when the bounds coincide).
pub fn control_grid(lo: f64, hi: f64, count: usize) -> Vec<f64> {
    if hi <= lo || count < 2 {
        return vec![lo];
    }
    (0..count)
        .map(|i| lo + (hi - lo) * i as f64 / (count - 1) as f64)
        .collect()
}

impl Problem {
    /// The quadrature with `nodes` points.
    pub fn with_nodes(mut self, nodes: usize) -> Self {
        self.quadrature = gauss_hermite(nodes);
        self
    }

    /// The fidelity of Bloch vector `r`.
    #[inline]
    pub fn fidelity(&self, r: [f64; 3]) -> f64 {
        let n = self.target;
        (1.0 + n[0] * r[0] + n[1] * r[1] + n[2] * r[2]) / 2.0
    }

    /// The filter's state after one interval from `rho` under control `a` with the record
    /// `dr`.
    #[inline]
    pub fn step(&self, rho: &Mat2, a: f64, dr: f64) -> Mat2 {
        match self.scheme {
            Scheme::Euler => self.kernel.euler(rho, a, dr),
            Scheme::Rouchon | Scheme::Sse | Scheme::SseSplit => self.kernel.rouchon(rho, a, dr),
        }
    }

    /// The records of the quadrature from `rho`, `Tr[(c + c^dag) rho] dt + sqrt(dt/eta) x_j`.
    #[inline]
    fn records(&self, rho: &Mat2) -> impl Iterator<Item = (f64, f64)> + '_ {
        let mean = self.kernel.record_mean(rho) * self.dt;
        let sd = (self.dt / self.eta).sqrt();
        self.quadrature
            .iter()
            .map(move |&(x, w)| (mean + sd * x, w))
    }

    /// `E[V(Phi(rho, a, dr))]` for the value function `next` on `grid`.
    #[inline]
    pub fn expected(&self, grid: &BlochGrid, next: &[f64], rho: &Mat2, a: f64) -> f64 {
        self.records(rho)
            .map(|(dr, w)| w * grid.interpolate(next, bloch(&self.step(rho, a, dr))))
            .sum()
    }

    /// The control of the set `controls` that maximises `E[V(Phi(rho, a, dr))]`, and that
    /// expectation (the first of equal maxima).
    pub fn best(&self, grid: &BlochGrid, next: &[f64], rho: &Mat2, controls: &[f64]) -> (f64, f64) {
        let mut best = (controls[0], f64::NEG_INFINITY);
        for &a in controls {
            let v = self.expected(grid, next, rho, a);
            if v > best.1 {
                best = (a, v);
            }
        }
        best
    }

    /// The running reward of `V_k` at `r` (the fidelity for the average, 0 for the final).
    fn reward(&self, r: [f64; 3]) -> f64 {
        match self.objective {
            Objective::Average => self.fidelity(r),
            Objective::Final => 0.0,
        }
    }

    /// Solves the recursion on an `n^3` grid, on the current rayon pool.
    pub fn solve(&self, n: usize) -> Solution {
        let grid = BlochGrid::new(n);
        let nodes: Vec<[f64; 3]> = (0..grid.len()).map(|i| grid.node(i)).collect();
        let steps = self.steps.max(1);
        let mut values = vec![Vec::new(); steps];
        values[steps - 1] = nodes.iter().map(|&r| self.fidelity(r)).collect();
        for k in (1..steps).rev() {
            let next = &values[k];
            let v: Vec<f64> = nodes
                .par_iter()
                .map(|&r| {
                    let rho = density(r);
                    self.reward(r) + self.best(&grid, next, &rho, &self.controls).1
                })
                .collect();
            values[k - 1] = v;
        }
        Solution { grid, values }
    }

    /// The exact expectimax over the quadrature tree from `rho` after `k` intervals (no grid):
    /// the brute-force reference of [`Problem::solve`], exponential in the horizon.
    pub fn expectimax(&self, rho: &Mat2, k: usize) -> f64 {
        let r = bloch(rho);
        if k >= self.steps {
            return self.fidelity(r);
        }
        let future = self
            .controls
            .iter()
            .map(|&a| {
                self.records(rho)
                    .map(|(dr, w)| w * self.expectimax(&self.step(rho, a, dr), k + 1))
                    .sum::<f64>()
            })
            .fold(f64::NEG_INFINITY, f64::max);
        self.reward(r) + future
    }
}

impl Solution {
    /// `V_k` (`k` in `1..=N`).
    pub fn value(&self, k: usize) -> &[f64] {
        &self.values[k.clamp(1, self.values.len()) - 1]
    }

    /// The expected return from `rho_0` when interval 0 holds `initial`: `E[V_1(rho_1)]`.
    pub fn episode_value(&self, p: &Problem, rho0: &Mat2, initial: f64) -> f64 {
        p.expected(&self.grid, self.value(1), rho0, initial)
    }
}
