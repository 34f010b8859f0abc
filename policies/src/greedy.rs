//! Locally optimal (greedy) feedback, docs/physics.md "Feedback rules": each step the rotation
//! `U = exp(-i theta H_c)` that maximises the filter state's fidelity `Tr[P U rho_f U^dag]`,
//! held as `lambda = theta / dt`; for a qubit the closed form `theta* = atan2(B, A)`.
//!
//! # Qubit closed form
//!
//! Write `H_c = delta I + (omega / 2) u . sigma` (unit axis `u`; the qubit model has `H_c = sx/2`,
//! so `u = x`, `omega = 1`). Then `U` rotates the Bloch vector `r` of the filter state by the
//! angle `phi = omega theta` about `u` (right-handed; for `u = x` to first order
//! `U^dag sy U = sy - theta sz`, `U^dag sz U = sz + theta sy`), and with the target's Bloch
//! vector `n`
//!
//! ```text
//! F(phi) = (1 + (n.u)(u.r) + A cos phi + B sin phi) / 2,
//! A = n.r - (n.u)(u.r),   B = n.(u x r),
//! ```
//!
//! which for `u = x` is docs/physics.md's `A = n_y y + n_z z`, `B = n_z y - n_y z`. The maximum is at
//! `phi* = atan2(B, A)` (up to multiples of 2 pi). `F` is a sinusoid of `phi`: if some
//! `phi* + 2 pi k` is feasible the one of least `|phi|` is chosen; otherwise `F` decreases
//! monotonically with the distance to `phi*` on the circle, so the best feasible angle is the
//! endpoint of `[omega lambda_min dt, omega lambda_max dt]` nearer to `phi*` on the circle (not
//! on the line: for bounds `[1, 2]` and `phi* = -3`, the endpoint 2 wins).
//!
//! # Any other model
//!
//! With `H_c = V D V^dag` (dense Hermitian eigendecomposition, once per setup),
//! `rho~ = V^dag rho V`, `P~ = V^dag P V`,
//!
//! ```text
//! F(theta) = sum_jk P~_kj rho~_jk exp(-i theta (d_j - d_k)) = sum_m Re[C_m exp(-i theta w_m)]
//! ```
//!
//! over the distinct non-negative differences `w_m` of eigenvalues, so one evaluation costs a
//! few sines and cosines. `F` is sampled on a grid over the bounds (at least
//! [`GreedyConfig::grid`] points and at least 8 per period of the fastest `w_m`, at most
//! [`MAX_GRID`]), and the best grid point refined by golden-section search within its two
//! neighbours. The target projector `P` is `|psi_T><psi_T|` for a pure target and, for a Bloch
//! target on a composite model, the reduced-qubit projector `|psi_T><psi_T| (x) I` (or
//! `|psi_T, 0><psi_T, 0|` without [`GreedyConfig::reduced`]).
//!
//! The drift `H_drift` and the dissipation over the next interval are not part of the rule: it is
//! the instantaneous-rotation form of docs/physics.md.

use super::common::{
    Bounds, C, DelayPredictor, MAX_PREDICTED_DIM, MovingTarget, Setup, assumed, delay_predictor,
    new_filter, qubit_bloch, restart_filter, target_projector,
};
use crate::{Observation, Policy, PolicyError, Result};
use nalgebra::{DMatrix, DVector, SymmetricEigen};
use physics::{Controls, DelayLine, EpisodeSpec, Filter, Lindblad, Propagator, State};
use serde::{Deserialize, Serialize};

/// Largest number of grid points of the numeric search.
pub const MAX_GRID: usize = 4097;

/// Configuration of the greedy policy.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct GreedyConfig {
    /// For a Bloch-vector target on a composite model: maximise the reduced qubit fidelity
    /// (projector `|psi_T><psi_T| (x) I`, what the simulator reports) rather than the overlap
    /// with `|psi_T> (x) |0>`. Ignored for pure targets and on a bare qubit. Default `true`.
    pub reduced: bool,
    /// Use the numeric maximisation even where the qubit closed form applies (for tests and
    /// cross-checks). Default `false`.
    pub force_numeric: bool,
    /// Least number of grid points of the numeric search over the bounds. Default 33.
    pub grid: usize,
    /// The detuning `eps` the filter and the rule assume, whatever the spec says (`None`, the
    /// default: the spec's). `greedy=eps:0` is the fair comparator of a network trained at
    /// `eps = 0` and served at another bias: it knows the record, not the bias.
    pub assume_eps: Option<f64>,
    /// Decide once per `hold` intervals and hold the control in between (`greedy=hold:<S>`):
    /// the control of interval `j + 1` is the rule's when `hold` divides `j + 1`, else its last
    /// decision (the initial control before the first). In its own episodes that is the
    /// control applied over interval `j`; where another policy drives (a labelled dataset) it
    /// stays the teacher's answer. The filter still reads every increment. This is the teacher
    /// under the timing of a network that decides once per `S` steps (`qloop train --stride
    /// S`), and so measures what that stride costs. Default 1 (every interval).
    pub hold: usize,
    /// Under a loop delay (`EpisodeSpec::delay_steps`), decide on the filter state predicted
    /// forward through the intervals its earlier answers are still on their way to (the
    /// Lindblad evolution under them; docs/physics.md, "Loop delay"). `false`
    /// (`greedy=uncompensated`): on the filter state itself, as if there were no delay.
    /// Default `true`.
    pub compensate: bool,
    /// Maximise the fidelity at the end of the interval the control acts on, under the whole
    /// dynamics (drift and dissipation, the Lindblad evolution of the filter state under each
    /// candidate control; `greedy=lookahead`), rather than right after the instantaneous
    /// rotation: the locally optimal rule where a drift competes with the control (a Rabi
    /// drive). A grid over the bounds ([`GreedyConfig::grid`] points) refined by
    /// golden-section search; models of dimension <= 64. Default `false`.
    pub lookahead: bool,
    /// With `hold > 1` (`greedy=hold:<S>+whole`): choose the rotation of the whole held
    /// interval, `theta` in `S [lambda_min dt, lambda_max dt]`, and hold `theta / (S dt)`,
    /// instead of the one-interval rotation held `S` times (which overshoots where the best
    /// rotation is smaller than `S` intervals at the bound). This is the rule the rotation loss
    /// (`qloop train --rotation-weight`) scores a stride-`S` network against. Not with
    /// `lookahead` or several controls. Default `false`.
    #[serde(skip_serializing_if = "std::ops::Not::not")]
    pub whole: bool,
}

impl Default for GreedyConfig {
    fn default() -> Self {
        Self {
            reduced: true,
            force_numeric: false,
            grid: 33,
            assume_eps: None,
            hold: 1,
            compensate: true,
            lookahead: false,
            whole: false,
        }
    }
}

/// The greedy (locally optimal) policy: see the module documentation.
#[derive(Debug)]
pub struct Greedy {
    config: GreedyConfig,
    name: String,
    prepared: Option<Prepared>,
    ready: bool,
    /// The last decision of a `hold` policy (`None` before the first).
    held: Option<f64>,
    /// Its answers still on their way to the system under a loop delay.
    line: Option<DelayLine>,
    /// The episode's rule where its model has several control Hamiltonians.
    several: Option<Several>,
}

/// What one setup of a several-control episode fixes, and the episode's filter.
#[derive(Debug)]
struct Several {
    setup: Setup,
    rule: several::SeveralRule,
    filter: Filter,
    predictor: Option<DelayPredictor>,
    /// The target, where it follows the drift.
    moving: Option<MovingTarget>,
    /// The last decision of a `hold` policy.
    held: Option<Controls>,
}

/// What one setup (model, scheme, step, target, bounds) fixes; ensembles reuse it.
#[derive(Debug)]
struct Prepared {
    setup: Setup,
    bounds: Bounds,
    solver: Solver,
    filter: Filter,
    /// The predictor of a compensated rule under a loop delay: the Lindblad evolution and the
    /// interval it evolves over.
    predictor: Option<DelayPredictor>,
    /// A lookahead rule's evolution over one interval and its target projector.
    lookahead: Option<(Propagator, DMatrix<C>)>,
    /// The target, where it follows the drift (a lookahead rule's).
    moving: Option<MovingTarget>,
}

#[derive(Debug)]
enum Solver {
    Bloch(BlochRotation),
    Numeric(Box<NumericSearch>),
}

impl Greedy {
    /// A greedy policy with `config`.
    pub fn new(config: GreedyConfig) -> Self {
        let name = match <Self as crate::registry::Analytic>::value(&config) {
            Some(v) => format!("greedy={v}"),
            None => "greedy".to_string(),
        };
        Self {
            config,
            name,
            prepared: None,
            ready: false,
            held: None,
            line: None,
            several: None,
        }
    }

    /// The controller's filter (after `reset`): the state estimate the rule acts on.
    pub fn filter(&self) -> Option<&Filter> {
        self.prepared
            .as_ref()
            .filter(|_| self.ready)
            .map(|p| &p.filter)
    }

    /// Whether the current episode uses the qubit closed form (else the numeric search).
    pub fn uses_closed_form(&self) -> bool {
        matches!(
            self.prepared,
            Some(Prepared {
                solver: Solver::Bloch(_),
                ..
            })
        )
    }

    fn prepare(&self, spec: &EpisodeSpec) -> Result<Prepared> {
        let model = spec.model.build()?;
        let p = target_projector(
            model.as_ref(),
            &spec.target,
            self.config.reduced,
            &self.name,
        )?;
        let hc = model.h_control().to_dense();
        let bounds = Bounds::of(spec);
        let solver = if model.dim() == 2 && !self.config.force_numeric {
            Solver::Bloch(BlochRotation::new(&hc, &p))
        } else {
            let (tmin, tmax) = self.config.theta_range(&bounds);
            Solver::Numeric(Box::new(NumericSearch::new(
                &hc,
                &p,
                self.config.grid,
                tmax - tmin,
            )?))
        };
        let predictor = self.predictor(model.as_ref(), spec)?;
        let lookahead = if self.config.lookahead {
            if model.dim() > MAX_PREDICTED_DIM {
                return Err(PolicyError::Unsupported {
                    policy: self.name.clone(),
                    reason: format!(
                        "lookahead evolves dense matrices, up to dimension {MAX_PREDICTED_DIM}; {} has {}",
                        model.name(),
                        model.dim()
                    ),
                });
            }
            Some((Propagator::new(Lindblad::new(model.as_ref())), p.clone()))
        } else {
            None
        };
        let moving = MovingTarget::of(model.as_ref(), spec)?;
        if moving.is_some() && lookahead.is_none() {
            return Err(PolicyError::Unsupported {
                policy: self.name.clone(),
                reason: "the episode's target follows the drift: the rule must look ahead to it (greedy=lookahead)".into(),
            });
        }
        Ok(Prepared {
            setup: Setup::of(spec),
            bounds,
            solver,
            filter: new_filter(model.as_ref(), spec)?,
            predictor,
            lookahead,
            moving,
        })
    }

    /// The predictor of a compensating rule under the loop delay of `spec` (`None` without a
    /// delay or with `greedy=uncompensated`).
    fn predictor(
        &self,
        model: &dyn physics::Model,
        spec: &EpisodeSpec,
    ) -> Result<Option<DelayPredictor>> {
        if self.config.compensate {
            delay_predictor(model, spec, &self.name)
        } else {
            Ok(None)
        }
    }

    /// What one setup of a several-control episode fixes ([`Several`]).
    fn prepare_several(&self, spec: &EpisodeSpec) -> Result<Several> {
        let model = spec.model.build()?;
        let projector = target_projector(
            model.as_ref(),
            &spec.target,
            self.config.reduced,
            &self.name,
        )?;
        let rule = several::SeveralRule::new(
            model.as_ref(),
            projector,
            spec.axes().map(|a| (a.min, a.max)).collect(),
            spec.dt,
            &self.config,
            &self.name,
        )?;
        let predictor = self.predictor(model.as_ref(), spec)?;
        Ok(Several {
            setup: Setup::of(spec),
            rule,
            filter: new_filter(model.as_ref(), spec)?,
            predictor,
            moving: MovingTarget::of(model.as_ref(), spec)?,
            held: None,
        })
    }
}

impl Default for Greedy {
    fn default() -> Self {
        Self::new(GreedyConfig::default())
    }
}

impl Policy for Greedy {
    fn name(&self) -> &str {
        &self.name
    }

    fn reset(&mut self, spec: &EpisodeSpec) -> Result<()> {
        self.ready = false;
        self.held = None;
        spec.validate()?;
        self.line = Some(DelayLine::new(spec));
        let spec = &assumed(spec, self.config.assume_eps, &self.name)?;
        if self.config.hold == 0 {
            return Err(PolicyError::InvalidName(
                self.name.clone(),
                "hold needs at least 1 interval".to_string(),
            ));
        }
        if self.config.whole && (self.config.hold < 2 || self.config.lookahead) {
            return Err(PolicyError::InvalidName(
                self.name.clone(),
                "whole chooses one rotation for a held interval: it needs hold:<S> with S >= 2, and does not combine with lookahead".to_string(),
            ));
        }
        if self.config.whole && spec.controls() > 1 {
            return Err(PolicyError::Unsupported {
                policy: self.name.clone(),
                reason: "whole is built for one control".into(),
            });
        }
        if self.config.grid < 2 {
            return Err(PolicyError::InvalidName(
                self.name.clone(),
                format!("grid needs at least 2 points, got {}", self.config.grid),
            ));
        }
        if spec.controls() > 1 {
            match &mut self.several {
                Some(p) if p.setup == Setup::of(spec) => {
                    restart_filter(&mut p.filter, spec)?;
                    p.held = None;
                }
                _ => {
                    self.several = None;
                    self.several = Some(self.prepare_several(spec)?);
                }
            }
            self.ready = true;
            return Ok(());
        }
        self.several = None;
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
        if self.several.is_some() {
            return self.act_controls(obs).map(|c| c.first());
        }
        let Some(p) = self.prepared.as_mut().filter(|_| self.ready) else {
            return Err(PolicyError::NotReset(self.name.clone()));
        };
        p.filter.update(&obs.applied, obs.dr)?;
        self.decide(obs.step, obs.applied.first(), None)
    }

    fn act_controls(&mut self, obs: &Observation<'_>) -> Result<Controls> {
        let Some(p) = self.several.as_mut().filter(|_| self.ready) else {
            return self.act(obs).map(Controls::one);
        };
        p.filter.update(&obs.applied, obs.dr)?;
        let control = if (obs.step + 1).is_multiple_of(self.config.hold as u64) {
            if let Some(m) = &p.moving {
                p.rule.aim(m.projector_after(obs.step));
            }
            let predictor = match (&mut p.predictor, &self.line) {
                (Some(pr), Some(line)) => Some((pr, line)),
                _ => None,
            };
            let c = p.rule.decide(p.filter.state(), predictor);
            p.held = Some(c);
            c
        } else {
            p.held.unwrap_or(obs.applied)
        };
        if let Some(line) = &mut self.line {
            line.push_controls(control);
        }
        Ok(control)
    }

    fn several_controls(&self) -> bool {
        true
    }

    fn lane_rule(&self, spec: &EpisodeSpec) -> Result<Option<crate::LaneRule>> {
        if !self.filters_the_truth() {
            return Ok(None);
        }
        Ok(GreedyLanes::of(&self.config, spec)?.map(crate::LaneRule::Greedy))
    }
}

impl Greedy {
    /// Whether its filter integrates the episode's own model from the spec's initial state (no
    /// assumed bias), so that in the episode it drives its filter's state is the true state,
    /// bit for bit, and a caller holding the true state may skip the filter
    /// ([`Greedy::act_on_state`]).
    pub fn filters_the_truth(&self) -> bool {
        self.config.assume_eps.is_none()
    }

    /// [`Policy::act`] at step `step` under the held control `applied`, with the filter's
    /// update replaced by `state`: the state the filter would hold after this step's record
    /// (the true state, where [`Greedy::filters_the_truth`] and the episode is its own). The
    /// filter is left as it is; `state` is called only at the steps where a decision is due.
    pub fn act_on_state(
        &mut self,
        step: u64,
        applied: f64,
        state: &dyn Fn() -> State,
    ) -> Result<f64> {
        self.decide(step, applied, Some(state))
    }

    /// The control after step `step` (see [`Greedy::rule`]), remembered as on its way under a
    /// loop delay.
    fn decide(
        &mut self,
        step: u64,
        applied: f64,
        given: Option<&dyn Fn() -> State>,
    ) -> Result<f64> {
        let control = self.rule(step, applied, given)?;
        if let Some(line) = &mut self.line {
            line.push(control);
        }
        Ok(control)
    }

    /// The held decision between decisions, else the rule on `given()` or, without it, on the
    /// filter's state; under a compensated loop delay on that state predicted through the
    /// intervals the earlier answers will be held over.
    fn rule(&mut self, step: u64, applied: f64, given: Option<&dyn Fn() -> State>) -> Result<f64> {
        let Some(p) = self.prepared.as_mut().filter(|_| self.ready) else {
            return Err(PolicyError::NotReset(self.name.clone()));
        };
        if !(step + 1).is_multiple_of(self.config.hold as u64) {
            return Ok(self.held.unwrap_or(applied));
        }
        let owned;
        let state = match given {
            Some(f) => {
                owned = f();
                &owned
            }
            None => p.filter.state(),
        };
        let predicted;
        let state = match (&mut p.predictor, &self.line) {
            (Some(predictor), Some(line)) => {
                predicted = predictor.predict(state, line);
                &predicted
            }
            _ => state,
        };
        let (tmin, tmax) = self.config.theta_range(&p.bounds);
        let theta = match (&mut p.lookahead, &mut p.solver) {
            (Some((propagator, projector)), _) => {
                if let Some(m) = &p.moving {
                    *projector = m.projector_after(step);
                }
                let rho = state.to_density();
                let dt = p.bounds.dt();
                let mut end = rho.clone();
                let fidelity = |theta: f64| {
                    end.copy_from(&rho);
                    propagator.evolve(&mut end, theta / dt, dt, 4);
                    projector
                        .iter()
                        .zip(end.transpose().iter())
                        .map(|(a, b)| (a * b).re)
                        .sum::<f64>()
                };
                maximise_on_grid(fidelity, tmin, tmax, self.config.grid)
            }
            (None, Solver::Bloch(b)) => b.best_angle(qubit_bloch(state), tmin, tmax),
            (None, Solver::Numeric(s)) => {
                s.load(state);
                s.maximise(tmin, tmax)
            }
        };
        let control = p
            .bounds
            .control(theta / self.config.span() as f64, &self.name)?;
        self.held = Some(control);
        Ok(control)
    }
}

impl GreedyConfig {
    /// The intervals one decision's rotation spans: `hold` with [`GreedyConfig::whole`], else 1.
    fn span(&self) -> usize {
        if self.whole { self.hold } else { 1 }
    }

    /// The feasible rotation angles of one decision: the bounds' over one interval, times
    /// [`GreedyConfig::span`].
    fn theta_range(&self, bounds: &Bounds) -> (f64, f64) {
        let (lo, hi) = bounds.theta();
        let s = self.span() as f64;
        (s * lo, s * hi)
    }
}

/// The maximiser of `f` on `[lo, hi]`: the best of `n >= 2` evenly spaced points, refined by
/// golden-section search between its neighbours (the numeric rule's search and the lookahead's).
fn maximise_on_grid(f: impl FnMut(f64) -> f64, lo: f64, hi: f64, n: usize) -> f64 {
    maximise_on_grid_to(f, lo, hi, n, 1e-12)
}

/// [`maximise_on_grid`] with the golden-section search stopped at the relative width
/// `tolerance`.
fn maximise_on_grid_to(
    mut f: impl FnMut(f64) -> f64,
    lo: f64,
    hi: f64,
    n: usize,
    tolerance: f64,
) -> f64 {
    if hi <= lo {
        return lo;
    }
    let h = (hi - lo) / (n - 1) as f64;
    let at = |i: usize| if i + 1 == n { hi } else { lo + i as f64 * h };
    let (mut best_i, mut best_f) = (0, f64::NEG_INFINITY);
    for i in 0..n {
        let v = f(at(i));
        if v > best_f {
            best_f = v;
            best_i = i;
        }
    }
    let (mut a, mut b) = (at(best_i.saturating_sub(1)), at((best_i + 1).min(n - 1)));
    let g = 0.5 * (5.0_f64.sqrt() - 1.0);
    let mut c = b - g * (b - a);
    let mut d = a + g * (b - a);
    let (mut fc, mut fd) = (f(c), f(d));
    for _ in 0..200 {
        if b - a <= tolerance * (1.0 + a.abs().max(b.abs())) {
            break;
        }
        if fc >= fd {
            b = d;
            d = c;
            fd = fc;
            c = b - g * (b - a);
            fc = f(c);
        } else {
            a = c;
            c = d;
            fc = fd;
            d = a + g * (b - a);
            fd = f(d);
        }
    }
    let t = 0.5 * (a + b);
    if f(t) > best_f { t } else { at(best_i) }
}

fn dot(a: [f64; 3], b: [f64; 3]) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

fn cross(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}

/// The qubit closed form: target Bloch vector `n`, control axis `u` and rate `omega`.
#[derive(Clone, Debug, PartialEq)]
pub(crate) struct BlochRotation {
    n: [f64; 3],
    axis: [f64; 3],
    rate: f64,
}

impl BlochRotation {
    /// From the dense 2x2 control Hamiltonian and target projector.
    pub(crate) fn new(hc: &DMatrix<C>, p: &DMatrix<C>) -> Self {
        // H_c = delta I + h . sigma with h = (Re H10, Im H10, (H00 - H11) / 2).
        let h = [
            hc[(1, 0)].re,
            hc[(1, 0)].im,
            0.5 * (hc[(0, 0)] - hc[(1, 1)]).re,
        ];
        let len = dot(h, h).sqrt();
        let axis = if len > 0.0 {
            [h[0] / len, h[1] / len, h[2] / len]
        } else {
            [1.0, 0.0, 0.0]
        };
        let n = [
            2.0 * p[(1, 0)].re,
            2.0 * p[(1, 0)].im,
            (p[(0, 0)] - p[(1, 1)]).re,
        ];
        Self {
            n,
            axis,
            rate: 2.0 * len,
        }
    }

    /// The fidelity-maximising `theta` in `[theta_min, theta_max]` for filter Bloch vector `r`.
    pub(crate) fn best_angle(&self, r: [f64; 3], theta_min: f64, theta_max: f64) -> f64 {
        if self.rate <= 0.0 {
            return 0.0_f64.clamp(theta_min, theta_max);
        }
        let (a, b) = self.terms(r);
        let phi = best_phase(b.atan2(a), self.rate * theta_min, self.rate * theta_max);
        (phi / self.rate).clamp(theta_min, theta_max)
    }

    /// `(A, B)` of the module documentation for filter Bloch vector `r`: `F` is largest at the
    /// phase `atan2(B, A)`.
    #[inline]
    pub(crate) fn terms(&self, r: [f64; 3]) -> (f64, f64) {
        let u = self.axis;
        let ur = dot(u, r);
        let a = dot(self.n, r) - dot(self.n, u) * ur;
        let b = dot(self.n, cross(u, r));
        (a, b)
    }

    /// The rotation rate `omega` (phase per unit of `theta`).
    pub(crate) fn rate(&self) -> f64 {
        self.rate
    }
}

/// `v.round()` (halves away from zero) without libm's `round`, a call on x86-64 without
/// SSE4.1: the truncation and the remainder are exact below 2^52 (larger or non-finite values
/// go to `f64::round`).
#[inline]
fn round(v: f64) -> f64 {
    if v.is_nan() || v.abs() >= 4.0e15 {
        return v.round();
    }
    let whole = v as i64 as f64;
    let rest = v - whole;
    let rounded = if rest >= 0.5 {
        whole + 1.0
    } else if rest <= -0.5 {
        whole - 1.0
    } else {
        whole
    };
    // The sign of zero too: -0.3 rounds to -0.
    rounded.copysign(v)
}

/// The `phi` in `[lo, hi]` that maximises `cos(phi - phi_star)`: the `phi_star + 2 pi k` of least
/// `|phi|` when one is feasible, else the endpoint nearer to `phi_star` on the circle.
pub(crate) fn best_phase(phi_star: f64, lo: f64, hi: f64) -> f64 {
    use std::f64::consts::TAU;
    let c = 0.0_f64.clamp(lo, hi);
    let k0 = round((c - phi_star) / TAU);
    let mut best: Option<f64> = None;
    for k in [k0 - 1.0, k0, k0 + 1.0] {
        let p = phi_star + k * TAU;
        if p >= lo && p <= hi && best.is_none_or(|b| p.abs() < b.abs()) {
            best = Some(p);
        }
    }
    if let Some(p) = best {
        return p;
    }
    let dist = |p: f64| {
        let d = (p - phi_star).rem_euclid(TAU);
        d.min(TAU - d)
    };
    let (dl, dh) = (dist(lo), dist(hi));
    if dl < dh || (dl == dh && lo.abs() <= hi.abs()) {
        lo
    } else {
        hi
    }
}

/// One term `w rho~_jk` of the coefficient `C_m`.
#[derive(Clone, Copy, Debug)]
struct Pair {
    j: usize,
    k: usize,
    m: usize,
    w: C,
}

/// The numeric maximisation of `F(theta) = sum_m Re[C_m exp(-i theta w_m)]`.
#[derive(Clone, Debug)]
pub(crate) struct NumericSearch {
    /// Eigenvectors of `H_c`; `None` when `H_c` is diagonal (the basis is its eigenbasis).
    v: Option<DMatrix<C>>,
    freqs: Vec<f64>,
    pairs: Vec<Pair>,
    coefs: Vec<C>,
    tmp: DMatrix<C>,
    rt: DMatrix<C>,
    psi: DVector<C>,
    grid: usize,
}

impl NumericSearch {
    /// Precomputes the eigendecomposition of `hc`, the frequencies and the projector weights.
    /// `width` is the length of the feasible `theta` interval (it sets the grid density).
    pub(crate) fn new(hc: &DMatrix<C>, p: &DMatrix<C>, grid: usize, width: f64) -> Result<Self> {
        let n = hc.nrows();
        let diagonal = (0..n).all(|j| (0..n).all(|i| i == j || hc[(i, j)] == C::new(0.0, 0.0)));
        let (d, v): (Vec<f64>, Option<DMatrix<C>>) = if diagonal {
            ((0..n).map(|i| hc[(i, i)].re).collect(), None)
        } else {
            let herm = (hc + hc.adjoint()) * C::new(0.5, 0.0);
            let eig = SymmetricEigen::try_new(herm, 1e-14, 10_000).ok_or_else(|| {
                physics::PhysicsError::Numerical(
                    "eigendecomposition of the control Hamiltonian did not converge".into(),
                )
            })?;
            (
                eig.eigenvalues.iter().copied().collect(),
                Some(eig.eigenvectors),
            )
        };
        let pt = match &v {
            Some(v) => v.adjoint() * p * v,
            None => p.clone(),
        };
        let scale = d.iter().fold(1.0_f64, |a, x| a.max(x.abs()));
        let tol = 1e-9 * scale;
        // Distinct positive frequencies, clustered within `tol`.
        let mut diffs: Vec<f64> = (0..n)
            .flat_map(|j| (0..n).map(move |k| (j, k)))
            .map(|(j, k)| d[j] - d[k])
            .filter(|w| *w > tol)
            .collect();
        diffs.sort_by(f64::total_cmp);
        let mut freqs = vec![0.0];
        for w in diffs {
            if let Some(&last) = freqs.last()
                && w - last > tol
            {
                freqs.push(w);
            }
        }
        let pmax = pt.iter().fold(0.0_f64, |a, z| a.max(z.norm()));
        let mut pairs = Vec::new();
        let mut used = vec![false; freqs.len()];
        for j in 0..n {
            for k in 0..n {
                let w = d[j] - d[k];
                let (m, factor) = if w.abs() <= tol {
                    (0, 1.0)
                } else if w > 0.0 {
                    // The last frequency at most w + tol: the cluster w belongs to.
                    let m = freqs.partition_point(|f| *f <= w + tol) - 1;
                    (m, 2.0)
                } else {
                    continue;
                };
                let weight = pt[(k, j)] * factor;
                if weight.norm() <= 1e-15 * pmax {
                    continue;
                }
                used[m] = true;
                pairs.push(Pair { j, k, m, w: weight });
            }
        }
        // Drop frequencies no pair uses and renumber.
        let mut remap = vec![0; freqs.len()];
        let mut kept = Vec::new();
        for (m, f) in freqs.iter().enumerate() {
            if used[m] || m == 0 {
                remap[m] = kept.len();
                kept.push(*f);
            }
        }
        for p in &mut pairs {
            p.m = remap[p.m];
        }
        let wmax = kept.iter().fold(0.0_f64, |a, f| a.max(*f));
        let needed = (8.0 * width * wmax / std::f64::consts::TAU).ceil() + 1.0;
        let grid = if needed.is_finite() {
            grid.max((needed.min(MAX_GRID as f64)) as usize)
        } else {
            grid.max(MAX_GRID)
        };
        Ok(Self {
            v,
            coefs: vec![C::new(0.0, 0.0); kept.len()],
            freqs: kept,
            pairs,
            tmp: DMatrix::zeros(n, n),
            rt: DMatrix::zeros(n, n),
            psi: DVector::zeros(n),
            grid,
        })
    }

    /// Computes the coefficients `C_m` of `state`.
    pub(crate) fn load(&mut self, state: &State) {
        let Self {
            v,
            pairs,
            coefs,
            tmp,
            rt,
            psi,
            ..
        } = self;
        coefs.fill(C::new(0.0, 0.0));
        let one = C::new(1.0, 0.0);
        let zero = C::new(0.0, 0.0);
        match state {
            State::Density(rho) => {
                let r: &DMatrix<C> = match v {
                    Some(v) => {
                        tmp.gemm_ad(one, v, rho, zero);
                        rt.gemm(one, tmp, v, zero);
                        rt
                    }
                    None => rho,
                };
                for p in pairs.iter() {
                    coefs[p.m] += p.w * r[(p.j, p.k)];
                }
            }
            State::Pure(x) => {
                let a: &DVector<C> = match v {
                    Some(v) => {
                        psi.gemv_ad(one, v, x, zero);
                        psi
                    }
                    None => x,
                };
                for p in pairs.iter() {
                    coefs[p.m] += p.w * a[p.j] * a[p.k].conj();
                }
            }
        }
    }

    /// `F(theta)` of the loaded state.
    pub(crate) fn fidelity(&self, theta: f64) -> f64 {
        self.coefs
            .iter()
            .zip(&self.freqs)
            .map(|(c, w)| {
                let (s, co) = (theta * w).sin_cos();
                c.re * co + c.im * s
            })
            .sum()
    }

    /// The `theta` in `[lo, hi]` of largest `F` (grid search, then golden section).
    pub(crate) fn maximise(&self, lo: f64, hi: f64) -> f64 {
        maximise_on_grid(|theta| self.fidelity(theta), lo, hi, self.grid)
    }

    /// Number of grid points used.
    #[cfg(test)]
    pub(crate) fn grid(&self) -> usize {
        self.grid
    }
}

/// `greedy[=reduced|joint]`.
impl crate::registry::Analytic for Greedy {
    type Config = GreedyConfig;
    const NAME: &'static str = "greedy";
    fn parse(value: Option<&str>) -> std::result::Result<GreedyConfig, String> {
        let mut c = GreedyConfig::default();
        let Some(value) = value else {
            return Ok(c);
        };
        for part in value.split('+').map(str::trim) {
            match part {
                "reduced" => c.reduced = true,
                "joint" => c.reduced = false,
                "uncompensated" => c.compensate = false,
                "lookahead" => c.lookahead = true,
                "whole" => c.whole = true,
                v if v.starts_with("eps:") => {
                    c.assume_eps = Some(crate::registry::finite("the assumed eps", &v[4..])?);
                }
                v if v.starts_with("hold:") => {
                    c.hold = match v[5..].parse::<usize>() {
                        Ok(n) if n >= 1 => n,
                        _ => {
                            return Err(format!(
                                "hold takes a whole number of intervals >= 1, got {:?}",
                                &v[5..]
                            ));
                        }
                    };
                }
                v => {
                    return Err(format!(
                        "greedy takes reduced (the qubit's reduced fidelity, the default), joint (the overlap with the target times the mode's vacuum), eps:<value> (the detuning its filter assumes) hold:<intervals> (decide once per that many intervals) whole (with hold, one rotation for the whole held interval) uncompensated (under a loop delay, decide on the filter state as if there were none) or lookahead (the fidelity at the end of the acting interval under the whole dynamics), joined by '+' (e.g. joint+hold:10), got {v:?}"
                    ));
                }
            }
        }
        Ok(c)
    }
    fn value(config: &GreedyConfig) -> Option<String> {
        let mut parts = Vec::new();
        if !config.reduced {
            parts.push("joint".to_string());
        }
        if let Some(eps) = config.assume_eps {
            parts.push(format!("eps:{eps}"));
        }
        if config.hold > 1 {
            parts.push(format!("hold:{}", config.hold));
        }
        if config.whole {
            parts.push("whole".to_string());
        }
        if !config.compensate {
            parts.push("uncompensated".to_string());
        }
        if config.lookahead {
            parts.push("lookahead".to_string());
        }
        (!parts.is_empty()).then(|| parts.join("+"))
    }
    fn from_config(config: GreedyConfig) -> Self {
        Greedy::new(config)
    }
}

pub mod lanes;
mod several;

pub use lanes::GreedyLanes;

#[cfg(test)]
mod tests;
