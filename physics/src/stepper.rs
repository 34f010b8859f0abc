//! Integrators of the stochastic master equation driven by the measurement record.
//!
//! Conventions (docs/physics.md): hbar = 1, Ito calculus, `dW` Wiener increments of variance `dt`.
//! For each channel `(c, eta)`
//!
//! ```text
//! d rho = -i[H, rho] dt + D[c] rho dt + sqrt(eta) H[c] rho dW
//! dr    = Tr[(c + c^dag) rho] dt + dW / sqrt(eta)
//! ```
//!
//! A stepper consumes the record increment `dr`, never the noise: the simulator turns its true
//! `dW` into `dr` ([`Stepper::simulate`]) and a controller's filter feeds the `dr` it receives
//! ([`Stepper::step`]). The innovation `sqrt(eta) (dr - Tr[(c + c^dag) rho] dt)` then equals the
//! true `dW` exactly when the filter state equals the true state.

use crate::error::{PhysicsError, Result, check};
use crate::models::{Model, control_hamiltonians};
use crate::qubit_batch::QubitBatch;
use crate::qubit_kernel::{Mat2, QubitKernel};
use crate::sparse::{SparseCombination, SparseOp, adjoint_into};
use crate::sparse_batch::SparseBatch;
use crate::state::State;
use nalgebra::{DMatrix, DVector};
use num_complex::Complex64;
use serde::{Deserialize, Serialize};

type C = Complex64;

/// The integration scheme.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum Scheme {
    /// Euler-Maruyama on the density matrix, strong order 1/2:
    /// `rho' = rho + dt (-i[H, rho] + D[c] rho) + sqrt(eta) H[c] rho dW`.
    /// Preserves trace and hermiticity, but loses positivity at large `dt`.
    Euler,
    /// The Rouchon-Ralph Kraus map (PRA 91, 012118, 2015), positive by construction:
    /// `dy = sqrt(eta) dr`, `M = 1 - (iH + c^dag c/2) dt + sqrt(eta) c dy + (eta/2) c^2 (dy^2 - dt)`,
    /// `rho' = [M rho M^dag + (1 - eta) c rho c^dag dt] / Tr[...]`.
    #[default]
    Rouchon,
    /// Stochastic Schroedinger equation for pure states at `eta = 1`: the same Kraus operator on
    /// the state vector, `psi' = M psi / |M psi|`.
    Sse,
    /// The SSE split into its unitary and its measurement part, for diagonal measurement
    /// operators (the Ising chain's collective `sz`): `psi' = K(dy) exp(-i H dt) psi / |...|`,
    /// the unitary by a Taylor series on substeps of `||H||_1 dt <= 1` (to 1e-10 relative) and
    /// `K = exp(sum_j [c_j dy_j - (c_j^dag c_j + c_j^2) dt / 2])` exactly, so the step is not
    /// limited by `||H|| dt` as the first-order Kraus map is (docs/physics.md).
    SseSplit,
}

impl Scheme {
    /// Lower-case name.
    pub fn name(self) -> &'static str {
        match self {
            Scheme::Euler => "euler",
            Scheme::Rouchon => "rouchon",
            Scheme::Sse => "sse",
            Scheme::SseSplit => "sse-split",
        }
    }

    /// Whether the scheme integrates state vectors (pure states at `eta = 1`).
    pub fn pure_states(self) -> bool {
        matches!(self, Scheme::Sse | Scheme::SseSplit)
    }
}

impl std::str::FromStr for Scheme {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Self, String> {
        match s {
            "euler" => Ok(Scheme::Euler),
            "rouchon" => Ok(Scheme::Rouchon),
            "sse" => Ok(Scheme::Sse),
            "sse-split" => Ok(Scheme::SseSplit),
            other => Err(format!(
                "unknown scheme {other:?} (expected euler, rouchon, sse or sse-split)"
            )),
        }
    }
}

/// Sparse-operator kernel for any dimension and any number of channels.
#[derive(Clone, Debug)]
struct SparseKernel {
    /// Kraus operator `M` (Rouchon, SSE) or Euler's drift operator `Y`, as coefficients over
    /// fixed operators.
    combo: SparseCombination,
    coefs: Vec<C>,
    jumps: Vec<SparseOp>,
    /// The unmeasured dissipators `L`: `L rho L^dag dt` in every step.
    dissipators: Vec<SparseOp>,
    a: DMatrix<C>,
    b: DMatrix<C>,
    out: DMatrix<C>,
    v: DVector<C>,
}

#[derive(Clone, Debug)]
enum Kernel {
    Qubit(Box<QubitKernel>),
    Sparse(Box<SparseKernel>),
    Split(Box<SplitKernel>),
}

/// Substeps of the split scheme's unitary keep `||H||_1 h` at most this.
pub(crate) const SPLIT_THETA: f64 = 1.0;

/// The split scheme's Taylor series stops once a term is below this, relative to the sum.
pub(crate) const SPLIT_TOLERANCE: f64 = 1e-10;

/// The most Taylor terms of one substep (never reached at `||H||_1 h <= 1` and the tolerance).
pub(crate) const SPLIT_MAX_TERMS: usize = 40;

/// The split scheme's kernel: `H(lambda)` on a fixed pattern, its norm bounds, and the
/// diagonals of the measurement operators.
#[derive(Clone, Debug)]
struct SplitKernel {
    hamiltonian: SparseCombination,
    norm_drift: f64,
    norm_controls: Vec<f64>,
    /// `[1, lambda_1, lambda_2, ...]`, the Hamiltonian's coefficients.
    coefs: Vec<C>,
    /// `c_j`'s diagonal, per channel.
    diagonals: Vec<Vec<C>>,
    /// `sum_j (|c_j|^2 + c_j^2) / 2` on the diagonal.
    correction: Vec<C>,
    term: DVector<C>,
    next: DVector<C>,
}

impl SplitKernel {
    fn new(model: &dyn Model) -> Result<Self> {
        let dim = model.dim();
        let mut diagonals = Vec::new();
        let mut correction = vec![C::new(0.0, 0.0); dim];
        for ch in model.channels() {
            if ch.op.triplets().any(|(r, c, _)| r != c) {
                return Err(PhysicsError::InvalidState(format!(
                    "the sse-split scheme needs diagonal measurement operators; {}'s are not \
                     (use sse or rouchon)",
                    model.name()
                )));
            }
            let mut d = vec![C::new(0.0, 0.0); dim];
            for (r, _, v) in ch.op.triplets() {
                d[r] = v;
            }
            for (g, c) in correction.iter_mut().zip(&d) {
                *g += (c.norm_sqr() + c * c) * 0.5;
            }
            diagonals.push(d);
        }
        let norm1 = |op: &SparseOp| {
            let mut cols = vec![0.0; dim];
            for (_, c, v) in op.triplets() {
                cols[c] += v.norm();
            }
            cols.into_iter().fold(0.0, f64::max)
        };
        Ok(Self {
            hamiltonian: SparseCombination::new(
                &std::iter::once(model.h_drift())
                    .chain(control_hamiltonians(model))
                    .collect::<Vec<_>>(),
            ),
            norm_drift: norm1(model.h_drift()),
            norm_controls: control_hamiltonians(model).map(norm1).collect(),
            coefs: vec![C::new(1.0, 0.0); 1 + model.controls()],
            diagonals,
            correction,
            term: DVector::zeros(dim),
            next: DVector::zeros(dim),
        })
    }

    /// The same kernel on blocks of [`crate::LANES`] state vectors.
    fn lanes(&self) -> crate::sparse_batch::SplitLanes {
        crate::sparse_batch::SplitLanes::new(
            &self.hamiltonian,
            self.norm_drift,
            &self.norm_controls,
            &self.diagonals,
            &self.correction,
        )
    }

    /// `psi <- K(dy) exp(-i H(lambda) dt) psi` (`lambda` one value per control), normalised, with `dy_j = sqrt(eta_j) dr_j`.
    fn step(
        &mut self,
        psi: &mut DVector<C>,
        lambda: &[f64],
        dr: &[f64],
        sqrt_etas: &[f64],
        dt: f64,
    ) {
        let mut bound = self.norm_drift;
        for ((c, l), n) in self.coefs[1..]
            .iter_mut()
            .zip(lambda)
            .zip(&self.norm_controls)
        {
            *c = C::new(*l, 0.0);
            bound += l.abs() * n;
        }
        let h = self.hamiltonian.evaluate(&self.coefs);
        let bound = bound * dt;
        let substeps = ((bound / SPLIT_THETA).ceil() as usize).max(1);
        let tau = dt / substeps as f64;
        for _ in 0..substeps {
            // psi <- sum_k (-i tau H)^k psi / k!
            self.term.copy_from(psi);
            for k in 1..=SPLIT_MAX_TERMS {
                h.mul_vec_into(self.term.as_slice(), self.next.as_mut_slice());
                let f = C::new(0.0, -tau / k as f64);
                self.next.iter_mut().for_each(|z| *z *= f);
                std::mem::swap(&mut self.term, &mut self.next);
                *psi += &self.term;
                if self.term.norm_squared()
                    <= SPLIT_TOLERANCE * SPLIT_TOLERANCE * psi.norm_squared()
                {
                    break;
                }
            }
        }
        for (i, z) in psi.iter_mut().enumerate() {
            let mut e = -self.correction[i] * dt;
            for ((d, r), s) in self.diagonals.iter().zip(dr).zip(sqrt_etas) {
                e += d[i] * (s * r);
            }
            *z *= e.exp();
        }
        let norm = psi.norm();
        psi.unscale_mut(norm);
    }
}

/// Integrates one model's SME (or SSE) with a fixed scheme and time step, in place and without
/// allocating per step. Cloning a stepper gives an independent one (own scratch).
#[derive(Clone, Debug)]
pub struct Stepper {
    scheme: Scheme,
    dt: f64,
    dim: usize,
    etas: Vec<f64>,
    sqrt_etas: Vec<f64>,
    record_ops: Vec<SparseOp>,
    means: Vec<f64>,
    /// Control Hamiltonians of the model: values per control.
    controls: usize,
    kernel: Kernel,
}

impl Stepper {
    /// Builds a stepper for `model` with time step `dt > 0`. The SSE scheme needs `eta = 1` on
    /// every channel.
    pub fn new(model: &dyn Model, scheme: Scheme, dt: f64) -> Result<Self> {
        check("dt", dt, dt > 0.0, "time step must be finite and positive")?;
        let channels = model.channels();
        if let Some(ch) = channels.iter().find(|ch| ch.eta != 1.0)
            && scheme.pure_states()
        {
            return Err(PhysicsError::InvalidParameter {
                name: "eta",
                value: ch.eta,
                reason: "the sse scheme (pure states) needs eta = 1; use rouchon or euler",
            });
        }
        if scheme.pure_states() && !model.dissipators().is_empty() {
            return Err(PhysicsError::InvalidModel(format!(
                "the {} scheme integrates pure states; {} has unmeasured dissipators (use rouchon or euler)",
                scheme.name(),
                model.name()
            )));
        }
        let dim = model.dim();
        let etas: Vec<f64> = channels.iter().map(|ch| ch.eta).collect();
        let sqrt_etas: Vec<f64> = etas.iter().map(|e| e.sqrt()).collect();
        let record_ops = channels
            .iter()
            .map(|ch| ch.op.add_scaled(&ch.op.adjoint(), C::new(1.0, 0.0)))
            .collect();
        let kernel = if scheme == Scheme::SseSplit {
            Kernel::Split(Box::new(SplitKernel::new(model)?))
        } else if dim == 2
            && channels.len() == 1
            && model.controls() == 1
            && model.dissipators().is_empty()
            && scheme != Scheme::Sse
        {
            Kernel::Qubit(Box::new(QubitKernel::new(
                model.h_drift(),
                model.h_control(),
                &channels[0].op,
                channels[0].eta,
                dt,
            )))
        } else {
            Kernel::Sparse(Box::new(Self::sparse_kernel(model, scheme, dt)))
        };
        Ok(Self {
            scheme,
            dt,
            dim,
            means: vec![0.0; etas.len()],
            controls: model.controls(),
            etas,
            sqrt_etas,
            record_ops,
            kernel,
        })
    }

    /// As [`Stepper::new`], but on the general sparse kernel even where the qubit's fixed-size
    /// kernel would serve: the cross-check of a model given by its operators against the
    /// hand-written kernel (the same equations, rounded differently).
    pub fn general(model: &dyn Model, scheme: Scheme, dt: f64) -> Result<Self> {
        let mut s = Self::new(model, scheme, dt)?;
        if matches!(s.kernel, Kernel::Qubit(_)) {
            s.kernel = Kernel::Sparse(Box::new(Self::sparse_kernel(model, scheme, dt)));
        }
        Ok(s)
    }

    fn sparse_kernel(model: &dyn Model, scheme: Scheme, dt: f64) -> SparseKernel {
        let dim = model.dim();
        let channels = model.channels();
        let id = SparseOp::identity(dim);
        let minus_i = C::new(0.0, -1.0);
        let re = |v: f64| C::new(v, 0.0);
        let cdc = channels
            .iter()
            .map(|ch| &ch.op)
            .chain(model.dissipators())
            .fold(SparseOp::zeros(dim), |acc, op| {
                acc.add_scaled(&op.adjoint().mul(op), re(1.0))
            });
        // G = -i H_drift - sum c^dag c / 2 and the control part -i H_control.
        let g0 = model.h_drift().scaled(minus_i).add_scaled(&cdc, re(-0.5));
        let g1 = model.h_control().scaled(minus_i);
        let mut ops: Vec<SparseOp> = Vec::new();
        match scheme {
            Scheme::Rouchon | Scheme::Sse | Scheme::SseSplit => {
                // M = [1 + dt G0] + lambda [dt G1] + sum_j dy_j [sqrt(eta_j) c_j]
                //   + sum_{j<=k} q_jk [K3_jk] + sum_{m>=2} lambda_m [-i dt H_m],
                //   q_jj = dy_j^2 - dt, q_jk = dy_j dy_k,
                //   K3_jj = eta_j c_j^2 / 2, K3_jk = sqrt(eta_j eta_k) (c_j c_k + c_k c_j) / 2.
                ops.push(id.add_scaled(&g0, re(dt)));
                ops.push(g1.scaled(re(dt)));
                for ch in channels {
                    ops.push(ch.op.scaled(re(ch.eta.sqrt())));
                }
                for (j, cj) in channels.iter().enumerate() {
                    for ck in &channels[j..] {
                        let s = (cj.eta * ck.eta).sqrt() / 2.0;
                        let sym = if std::ptr::eq(cj, ck) {
                            cj.op.mul(&cj.op)
                        } else {
                            cj.op.mul(&ck.op).add_scaled(&ck.op.mul(&cj.op), re(1.0))
                        };
                        ops.push(sym.scaled(re(s)));
                    }
                }
                // Controls 2.. last, so that a one-control model's layout is SparseBatch's.
                for h in model.more_controls() {
                    ops.push(h.scaled(minus_i * dt));
                }
            }
            Scheme::Euler => {
                // Y = a0 1 + dt G0 + dt lambda G1 + sum_j sqrt(eta_j) dW_j c_j
                //   + sum_{m>=2} dt lambda_m [-i H_m], with
                // a0 = (1 - sum_j sqrt(eta_j) dW_j m_j) / 2; rho' = Y rho + rho Y^dag + dt sum c rho c^dag.
                ops.push(id);
                ops.push(g0);
                ops.push(g1);
                for ch in channels {
                    ops.push(ch.op.clone());
                }
                for h in model.more_controls() {
                    ops.push(h.scaled(minus_i));
                }
            }
        }
        let refs: Vec<&SparseOp> = ops.iter().collect();
        let combo = SparseCombination::new(&refs);
        let dense_dim = if scheme == Scheme::Sse { 0 } else { dim };
        SparseKernel {
            coefs: vec![C::new(0.0, 0.0); ops.len()],
            combo,
            jumps: channels.iter().map(|ch| ch.op.clone()).collect(),
            dissipators: model.dissipators().to_vec(),
            a: DMatrix::zeros(dense_dim, dense_dim),
            b: DMatrix::zeros(dense_dim, dense_dim),
            out: DMatrix::zeros(dense_dim, dense_dim),
            v: DVector::zeros(dim),
        }
    }

    /// The scheme.
    pub fn scheme(&self) -> Scheme {
        self.scheme
    }

    /// The time step.
    pub fn dt(&self) -> f64 {
        self.dt
    }

    /// Number of measurement channels (record increments per step).
    pub fn channels(&self) -> usize {
        self.etas.len()
    }

    /// The batched form of this stepper ([`QubitBatch`]: [`crate::LANES`] trajectories side
    /// by side, each bit-identical to [`Stepper::simulate`] on its own), where it has one: a
    /// qubit with one channel under the Rouchon scheme.
    pub fn qubit_batch(&self) -> Option<QubitBatch> {
        match (&self.kernel, self.scheme) {
            (Kernel::Qubit(q), Scheme::Rouchon) => {
                Some(QubitBatch::new((**q).clone(), &self.record_ops[0]))
            }
            _ => None,
        }
    }

    /// The batched form of this stepper for models without a fixed-size kernel
    /// ([`SparseBatch`]: [`crate::LANES`] trajectories side by side, each bit-identical to
    /// [`Stepper::simulate`] on its own), under the Rouchon and SSE schemes, for one control.
    pub fn sparse_batch(&self) -> Option<SparseBatch> {
        if self.controls > 1 {
            return None;
        }
        match &self.kernel {
            Kernel::Sparse(k) => SparseBatch::new(
                self.scheme,
                self.dt,
                &k.combo,
                &k.jumps,
                &self.etas,
                &self.record_ops,
                &k.dissipators,
            ),
            Kernel::Split(k) => Some(SparseBatch::split(
                self.dt,
                k.lanes(),
                &self.etas,
                &self.record_ops,
                self.dim,
            )),
            Kernel::Qubit(_) => None,
        }
    }

    /// Writes `Tr[(c_j + c_j^dag) rho]` per channel into `out`: the expected `dr_j / dt`.
    pub fn record_mean(&self, state: &State, out: &mut [f64]) {
        for (o, op) in out.iter_mut().zip(&self.record_ops) {
            *o = state.expect(op).re;
        }
    }

    /// Advances the true state by one step with noise `dw` (one Wiener increment per channel,
    /// variance `dt`), writing the record increments `dr` it produced, then integrating with them.
    pub fn simulate(
        &mut self,
        state: &mut State,
        lambda: f64,
        dw: &[f64],
        dr: &mut [f64],
    ) -> Result<()> {
        self.simulate_controls(state, &[lambda], dw, dr)
    }

    /// [`Stepper::simulate`] under one value per control Hamiltonian.
    pub fn simulate_controls(
        &mut self,
        state: &mut State,
        lambda: &[f64],
        dw: &[f64],
        dr: &mut [f64],
    ) -> Result<()> {
        self.check_lengths(state, dw.len())?;
        self.check_controls(lambda)?;
        let mut means = std::mem::take(&mut self.means);
        self.record_mean(state, &mut means);
        for j in 0..dw.len() {
            dr[j] = means[j] * self.dt + dw[j] / self.sqrt_etas[j];
        }
        self.means = means;
        self.step_controls(state, lambda, dr)
    }

    /// Number of control Hamiltonians (values per control).
    pub fn controls(&self) -> usize {
        self.controls
    }

    fn check_controls(&self, lambda: &[f64]) -> Result<()> {
        if lambda.len() != self.controls {
            return Err(PhysicsError::ControlArity {
                expected: self.controls,
                got: lambda.len(),
            });
        }
        Ok(())
    }

    fn check_lengths(&self, state: &State, record: usize) -> Result<()> {
        if record != self.etas.len() {
            return Err(PhysicsError::RecordLength {
                expected: self.etas.len(),
                got: record,
            });
        }
        if state.dim() != self.dim {
            return Err(PhysicsError::DimensionMismatch {
                expected: self.dim,
                got: state.dim(),
            });
        }
        Ok(())
    }

    /// Advances `state` by one step under the held control `lambda`, given the record
    /// increments `dr` of this interval (one per channel).
    pub fn step(&mut self, state: &mut State, lambda: f64, dr: &[f64]) -> Result<()> {
        self.step_controls(state, &[lambda], dr)
    }

    /// [`Stepper::step`] under one value per control Hamiltonian.
    pub fn step_controls(&mut self, state: &mut State, lambda: &[f64], dr: &[f64]) -> Result<()> {
        self.check_lengths(state, dr.len())?;
        self.check_controls(lambda)?;
        match (self.scheme, state) {
            (Scheme::Sse, State::Pure(psi)) => {
                let Kernel::Sparse(k) = &mut self.kernel else {
                    unreachable!("sse always uses the sparse kernel")
                };
                Self::kraus_coefs(&mut k.coefs, &self.sqrt_etas, lambda, dr, self.dt);
                let m = k.combo.evaluate(&k.coefs);
                m.mul_vec_into(psi.as_slice(), k.v.as_mut_slice());
                let norm = k.v.norm();
                k.v.unscale_mut(norm);
                std::mem::swap(psi, &mut k.v);
                Ok(())
            }
            (Scheme::SseSplit, State::Pure(psi)) => {
                let Kernel::Split(k) = &mut self.kernel else {
                    unreachable!("sse-split always uses the split kernel")
                };
                k.step(psi, lambda, dr, &self.sqrt_etas, self.dt);
                Ok(())
            }
            (scheme @ (Scheme::Rouchon | Scheme::Euler), State::Density(rho)) => {
                match &mut self.kernel {
                    Kernel::Qubit(q) => {
                        let s = rho.as_mut_slice();
                        // nalgebra is column-major: [a00, a10, a01, a11].
                        let m = Mat2([s[0], s[2], s[1], s[3]]);
                        let next = if scheme == Scheme::Rouchon {
                            q.rouchon(&m, lambda[0], dr[0])
                        } else {
                            q.euler(&m, lambda[0], dr[0])
                        };
                        let [a00, a01, a10, a11] = next.0;
                        s.copy_from_slice(&[a00, a10, a01, a11]);
                    }
                    Kernel::Split(_) => unreachable!("the split kernel integrates sse-split"),
                    Kernel::Sparse(k) => {
                        if scheme == Scheme::Rouchon {
                            Self::kraus_coefs(&mut k.coefs, &self.sqrt_etas, lambda, dr, self.dt);
                            rouchon_dense(k, rho, &self.etas, self.dt);
                        } else {
                            self.means
                                .iter_mut()
                                .zip(&self.record_ops)
                                .for_each(|(m, op)| *m = op.trace_with(rho).re);
                            euler_coefs(
                                &mut k.coefs,
                                &self.sqrt_etas,
                                &self.means,
                                lambda,
                                dr,
                                self.dt,
                            );
                            euler_dense(k, rho, self.dt);
                        }
                    }
                }
                Ok(())
            }
            (scheme, state) => Err(PhysicsError::StateKind {
                scheme: scheme.name(),
                kind: state.kind(),
            }),
        }
    }

    /// Coefficients of the Kraus operator over the fixed operators (see `sparse_kernel`).
    fn kraus_coefs(coefs: &mut [C], sqrt_etas: &[f64], lambda: &[f64], dr: &[f64], dt: f64) {
        let n = dr.len();
        coefs[0] = C::new(1.0, 0.0);
        coefs[1] = C::new(lambda[0], 0.0);
        let more = coefs.len() - (lambda.len() - 1);
        for (c, l) in coefs[more..].iter_mut().zip(&lambda[1..]) {
            *c = C::new(*l, 0.0);
        }
        let mut p = 2;
        for j in 0..n {
            coefs[p] = C::new(sqrt_etas[j] * dr[j], 0.0);
            p += 1;
        }
        for j in 0..n {
            let dyj = sqrt_etas[j] * dr[j];
            for k in j..n {
                let dyk = sqrt_etas[k] * dr[k];
                coefs[p] = C::new(if j == k { dyj * dyj - dt } else { dyj * dyk }, 0.0);
                p += 1;
            }
        }
    }
}

fn euler_coefs(
    coefs: &mut [C],
    sqrt_etas: &[f64],
    means: &[f64],
    lambda: &[f64],
    dr: &[f64],
    dt: f64,
) {
    let more = coefs.len() - (lambda.len() - 1);
    for (c, l) in coefs[more..].iter_mut().zip(&lambda[1..]) {
        *c = C::new(dt * l, 0.0);
    }
    let mut a0 = 1.0;
    for j in 0..dr.len() {
        let dw = sqrt_etas[j] * (dr[j] - means[j] * dt);
        a0 -= sqrt_etas[j] * dw * means[j];
        coefs[3 + j] = C::new(sqrt_etas[j] * dw, 0.0);
    }
    coefs[0] = C::new(0.5 * a0, 0.0);
    coefs[1] = C::new(dt, 0.0);
    coefs[2] = C::new(dt * lambda[0], 0.0);
}

/// Upper triangle of `out (+)= s * op rho op^dag` with scratch `a`, `b`: `b = rho op^dag`,
/// `a = b^dag = op rho`, `out = a op^dag`.
fn sandwich_upper(
    op: &SparseOp,
    rho: &DMatrix<C>,
    s: f64,
    assign: bool,
    a: &mut DMatrix<C>,
    b: &mut DMatrix<C>,
    out: &mut DMatrix<C>,
) {
    op.mul_adjoint_right_into(rho, 1.0, true, false, b);
    adjoint_into(b, a);
    op.mul_adjoint_right_into(a, s, assign, true, out);
}

fn rouchon_dense(k: &mut SparseKernel, rho: &mut DMatrix<C>, etas: &[f64], dt: f64) {
    let m = k.combo.evaluate(&k.coefs);
    // M rho M^dag is Hermitian: only its upper triangle is computed.
    sandwich_upper(m, rho, 1.0, true, &mut k.a, &mut k.b, &mut k.out);
    for (c, &eta) in k.jumps.iter().zip(etas) {
        if eta < 1.0 {
            sandwich_upper(
                c,
                rho,
                (1.0 - eta) * dt,
                false,
                &mut k.a,
                &mut k.b,
                &mut k.out,
            );
        }
    }
    for l in &k.dissipators {
        sandwich_upper(l, rho, dt, false, &mut k.a, &mut k.b, &mut k.out);
    }
    let n = rho.nrows();
    let inv = 1.0 / (0..n).map(|i| k.out[(i, i)].re).sum::<f64>();
    mirror_upper(&k.out, inv, rho);
}

fn euler_dense(k: &mut SparseKernel, rho: &mut DMatrix<C>, dt: f64) {
    let y = k.combo.evaluate(&k.coefs);
    // out = Y rho + rho Y^dag + dt sum_j c_j rho c_j^dag, upper triangle, with b = rho Y^dag.
    y.mul_adjoint_right_into(rho, 1.0, true, false, &mut k.b);
    let n = rho.nrows();
    for j in 0..n {
        for i in 0..=j {
            k.out[(i, j)] = k.b[(i, j)] + k.b[(j, i)].conj();
        }
    }
    for c in k.jumps.iter().chain(&k.dissipators) {
        sandwich_upper(c, rho, dt, false, &mut k.a, &mut k.b, &mut k.out);
    }
    mirror_upper(&k.out, 1.0, rho);
}

/// Writes the Hermitian matrix whose upper triangle is `s * src`'s (diagonal made real) into `dst`.
fn mirror_upper(src: &DMatrix<C>, s: f64, dst: &mut DMatrix<C>) {
    let n = src.nrows();
    for j in 0..n {
        for i in 0..j {
            let v = src[(i, j)] * s;
            dst[(i, j)] = v;
            dst[(j, i)] = v.conj();
        }
        dst[(j, j)] = C::new(src[(j, j)].re * s, 0.0);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::models::{Qubit, QubitParams};
    use crate::noise::WienerNoise;

    /// The fixed-size qubit kernel and the general sparse kernel integrate the same equations.
    #[test]
    fn qubit_kernel_matches_sparse_kernel() {
        let q = Qubit::new(QubitParams {
            eps: 0.3,
            eta: 0.6,
            phi: 0.4,
            ..Default::default()
        })
        .unwrap();
        for scheme in [Scheme::Rouchon, Scheme::Euler] {
            let mut fast = Stepper::new(&q, scheme, 0.02).unwrap();
            assert!(matches!(fast.kernel, Kernel::Qubit(_)));
            let mut general = Stepper::general(&q, scheme, 0.02).unwrap();
            assert!(matches!(general.kernel, Kernel::Sparse(_)));
            let mut a = State::from_bloch([0.2, -0.5, 0.1]).unwrap();
            let mut b = a.clone();
            let mut noise = WienerNoise::new(1, 2, 0.02);
            let (mut dw, mut dr_a, mut dr_b) = ([0.0], [0.0], [0.0]);
            for k in 0..300 {
                noise.fill(&mut dw);
                let lambda = (k as f64 * 0.1).sin();
                fast.simulate(&mut a, lambda, &dw, &mut dr_a).unwrap();
                general.simulate(&mut b, lambda, &dw, &mut dr_b).unwrap();
            }
            let d = (a.to_density() - b.to_density()).norm();
            assert!(d < 1e-12, "{scheme:?}: kernels differ by {d}");
        }
    }

    /// The same seed gives the same trajectory bit for bit.
    #[test]
    fn same_seed_gives_bit_identical_trajectories() {
        let q = Qubit::new(QubitParams::default()).unwrap();
        let run = |seed| {
            let mut s = Stepper::new(&q, Scheme::Rouchon, 0.03).unwrap();
            let mut rho = State::from_bloch([0.0, 0.0, 1.0]).unwrap();
            let mut noise = WienerNoise::new(seed, 0, 0.03);
            let (mut dw, mut dr) = ([0.0], [0.0]);
            let mut record = Vec::new();
            for _ in 0..100 {
                noise.fill(&mut dw);
                s.simulate(&mut rho, 0.5, &dw, &mut dr).unwrap();
                record.push(dr[0].to_bits());
            }
            (record, rho)
        };
        assert_eq!(run(11), run(11));
        assert_ne!(run(11).0, run(12).0);
    }
}
