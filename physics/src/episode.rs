//! One feedback episode as data ([`EpisodeSpec`]) and its simulator side ([`Simulator`]).
//!
//! Timing (docs/physics.md, "The timing of one step"): measurement `k` carries the record `dr` integrated over interval `k`;
//! the controller answers with control `k`, computed from `dr_0..dr_k`, which the simulator
//! holds over interval `k + 1` (zero-order hold). Interval 0 uses `initial_control`.
//! Episode `e` of seed `s` draws its noise from ChaCha8 stream `e` of seed `s`.

use crate::controls::Controls;
use crate::detector::Detector;
use crate::ensemble::{LaneProbe, Probe, Target};
use crate::error::{PhysicsError, Result, check};
use crate::models::{Model, ModelSpec};
use crate::noise::WienerNoise;
use crate::qubit_batch::{LANES, LaneNoise, QubitBatch, QubitLanes};
use crate::sparse_batch::{LaneColumns, SparseBatch, StateLanes};
use crate::state::State;
use crate::stepper::{Scheme, Stepper};
use nalgebra::{DMatrix, DVector};
use num_complex::Complex64;
use serde::{Deserialize, Serialize};

/// A state as plain numbers: a state vector (`pure`, `dim` amplitudes) or a density matrix
/// (`dim * dim` entries, row-major), real and imaginary parts apart.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct StateData {
    /// Hilbert-space dimension.
    pub dim: usize,
    /// Whether this is a state vector.
    pub pure: bool,
    /// Real parts.
    pub re: Vec<f64>,
    /// Imaginary parts.
    pub im: Vec<f64>,
}

impl StateData {
    /// The numbers of a state.
    pub fn from_state(s: &State) -> Self {
        match s {
            State::Pure(v) => Self {
                dim: v.len(),
                pure: true,
                re: v.iter().map(|z| z.re).collect(),
                im: v.iter().map(|z| z.im).collect(),
            },
            State::Density(m) => {
                let n = m.nrows();
                let row_major: Vec<Complex64> = (0..n)
                    .flat_map(|i| (0..n).map(move |j| (i, j)))
                    .map(|(i, j)| m[(i, j)])
                    .collect();
                Self {
                    dim: n,
                    pure: false,
                    re: row_major.iter().map(|z| z.re).collect(),
                    im: row_major.iter().map(|z| z.im).collect(),
                }
            }
        }
    }

    /// Checks the shape (`dim` or `dim * dim` finite real and imaginary parts) without
    /// building the state; [`StateData::to_state`] also checks that it is a quantum state.
    pub fn validate(&self) -> Result<()> {
        let len = if self.pure {
            Some(self.dim)
        } else {
            self.dim.checked_mul(self.dim)
        };
        let Some(len) = len.filter(|&l| l > 0) else {
            return Err(PhysicsError::InvalidState(format!(
                "state data of dimension {} is empty or too large",
                self.dim
            )));
        };
        if self.re.len() != len || self.im.len() != len {
            return Err(PhysicsError::InvalidState(format!(
                "state data of dimension {} needs {len} real and imaginary parts, got {} and {}",
                self.dim,
                self.re.len(),
                self.im.len()
            )));
        }
        if self.re.iter().chain(&self.im).any(|v| !v.is_finite()) {
            return Err(PhysicsError::InvalidState(
                "state data has non-finite entries".into(),
            ));
        }
        Ok(())
    }

    /// The validated state.
    pub fn to_state(&self) -> Result<State> {
        self.validate()?;
        let z: Vec<Complex64> = self
            .re
            .iter()
            .zip(&self.im)
            .map(|(&r, &i)| Complex64::new(r, i))
            .collect();
        if self.pure {
            State::pure(z)
        } else {
            State::density(DMatrix::from_row_slice(self.dim, self.dim, &z))
        }
    }
}

/// What an episode's fidelity is measured against.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum TargetSpec {
    /// A pure state of the (reduced) qubit, by its unit Bloch vector.
    Bloch([f64; 3]),
    /// A pure state of the whole system.
    Pure {
        /// Real parts of the amplitudes.
        re: Vec<f64>,
        /// Imaginary parts.
        im: Vec<f64>,
    },
}

impl TargetSpec {
    /// Checks that the target is a pure state: a finite unit Bloch vector, or finite
    /// amplitudes (as many imaginary as real parts) of norm 1, both within 1e-6.
    pub fn validate(&self) -> Result<()> {
        let norm = match self {
            TargetSpec::Bloch(n) => n.iter().map(|v| v * v).sum::<f64>().sqrt(),
            TargetSpec::Pure { re, im } => {
                if re.is_empty() || re.len() != im.len() {
                    return Err(PhysicsError::InvalidState(format!(
                        "target needs as many imaginary as real parts (at least one), got {} and {}",
                        re.len(),
                        im.len()
                    )));
                }
                re.iter().chain(im).map(|v| v * v).sum::<f64>().sqrt()
            }
        };
        if !norm.is_finite() || (norm - 1.0).abs() > 1e-6 {
            return Err(PhysicsError::InvalidState(format!(
                "the target must be a unit vector, its norm is {norm}"
            )));
        }
        Ok(())
    }

    /// The probe target (of a validated spec: extra real or imaginary parts are dropped).
    pub fn to_target(&self) -> Target {
        match self {
            TargetSpec::Bloch(n) => Target::Bloch(*n),
            TargetSpec::Pure { re, im } => Target::Pure(DVector::from_iterator(
                re.len().min(im.len()),
                re.iter().zip(im).map(|(&r, &i)| Complex64::new(r, i)),
            )),
        }
    }

    /// The target as a state vector of a system of dimension `dim` (the qubit factor first,
    /// any other factor in its ground/vacuum state |0>, for a Bloch target).
    pub fn to_vector(&self, dim: usize) -> Result<DVector<Complex64>> {
        match self {
            TargetSpec::Bloch(n) => {
                let State::Pure(q) = State::pure_from_bloch(*n)? else {
                    unreachable!("pure_from_bloch is pure")
                };
                let rest = dim / 2;
                if rest * 2 != dim {
                    return Err(PhysicsError::DimensionMismatch {
                        expected: 2 * rest,
                        got: dim,
                    });
                }
                let mut vac = DVector::zeros(rest);
                vac[0] = Complex64::new(1.0, 0.0);
                Ok(q.kronecker(&vac))
            }
            TargetSpec::Pure { re, im } => {
                if re.len() != dim || im.len() != dim {
                    return Err(PhysicsError::DimensionMismatch {
                        expected: dim,
                        got: re.len(),
                    });
                }
                let v = DVector::from_iterator(
                    dim,
                    re.iter().zip(im).map(|(&r, &i)| Complex64::new(r, i)),
                );
                let norm = v.norm();
                if (norm - 1.0).abs() > 1e-6 {
                    return Err(PhysicsError::InvalidState(format!(
                        "target amplitudes have norm {norm}, not 1"
                    )));
                }
                Ok(v)
            }
        }
    }
}

/// Everything that defines one episode, in the simulator and in every controller.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EpisodeSpec {
    /// The model and its parameters.
    pub model: ModelSpec,
    /// Integrator of the true state (and the default for filters).
    pub scheme: Scheme,
    /// Time step.
    pub dt: f64,
    /// Number of measurement intervals.
    pub steps: usize,
    /// Seed of the noise.
    pub seed: u64,
    /// Episode index: the noise stream within the seed.
    pub episode: u64,
    /// The initial state (announced to controllers).
    pub initial: StateData,
    /// The fidelity target.
    pub target: TargetSpec,
    /// Smallest allowed control.
    pub lambda_min: f64,
    /// Largest allowed control.
    pub lambda_max: f64,
    /// Control held over interval 0.
    pub initial_control: f64,
    /// Loop delay `K` in intervals: control `k` (the answer to measurement `k`) is held over
    /// interval `k + 1 + K`, and intervals `0..=K` hold `initial_control` (docs/physics.md,
    /// "Loop delay"). 0: the next interval.
    #[serde(default)]
    pub delay_steps: usize,
    /// Bandwidth `B` of the detector that publishes the record (a one-pole low-pass,
    /// [`crate::Detector`]; an angular rate in the model's units): measurement `k` carries
    /// `y_k = a y_{k-1} + (1 - a) dr_k`, `a = exp(-B dt)`. 0: an ideal detector, `y = dr`.
    #[serde(default)]
    pub detector_bandwidth: f64,
    /// The bounds and initial values of controls 2.. of a model with several control
    /// Hamiltonians ([`crate::Model::more_controls`]), one per extra control; control 1's are
    /// `lambda_min`, `lambda_max` and `initial_control`. Empty for a one-control model.
    #[serde(default)]
    pub more_controls: Vec<ControlAxis>,
    /// The target follows the drift: the fidelity at time `t` is to `exp(-i H_drift t)` of
    /// the target ([`crate::DriftFrame`]; models of dimension <= 64, a Bloch-vector target on a
    /// bare qubit): the clock a driven system is to stay in phase with.
    #[serde(default)]
    pub target_follows_drift: bool,
}

/// The bounds of one control and its value over the first intervals.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ControlAxis {
    /// Smallest allowed value.
    pub min: f64,
    /// Largest allowed value.
    pub max: f64,
    /// The value held before the first answer acts.
    pub initial: f64,
}

/// The most steps an episode may have: the protocol carries step counts as `uint32`.
pub const MAX_STEPS: usize = u32::MAX as usize;

/// The longest loop delay, in intervals.
pub const MAX_DELAY_STEPS: usize = 1 << 20;

/// The controls on their way to the system under a loop delay: each answer is held over the
/// interval `delay_steps` after the next ([`EpisodeSpec::delay_steps`]).
#[derive(Clone, Debug, PartialEq)]
pub struct DelayLine {
    queue: std::collections::VecDeque<Controls>,
}

impl DelayLine {
    /// The line of `spec` at the start of an episode: `delay_steps` intervals of the initial
    /// controls still to come.
    pub fn new(spec: &EpisodeSpec) -> Self {
        Self {
            queue: std::iter::repeat_n(spec.initial_controls(), spec.delay_steps).collect(),
        }
    }

    /// Takes the answer to the newest measurement and returns the control held over the next
    /// interval (the answer itself without a delay).
    pub fn push(&mut self, answer: f64) -> f64 {
        self.push_controls(Controls::one(answer)).first()
    }

    /// [`DelayLine::push`] for every control of a model with several.
    pub fn push_controls(&mut self, answer: Controls) -> Controls {
        match self.queue.pop_front() {
            Some(next) => {
                self.queue.push_back(answer);
                next
            }
            None => answer,
        }
    }

    /// The (first) controls already on their way, in the order they will be held over the next
    /// `delay_steps` intervals (the next answer acts after them).
    pub fn pending(&self) -> impl Iterator<Item = f64> + '_ {
        self.queue.iter().map(Controls::first)
    }

    /// Every control already on its way ([`DelayLine::pending`] of all controls).
    pub fn pending_controls(&self) -> impl Iterator<Item = Controls> + '_ {
        self.queue.iter().copied()
    }
}

impl EpisodeSpec {
    /// Checks everything a simulator or controller needs before it allocates or steps: the
    /// model's parameters, `dt > 0`, `1 <= steps <= `[`MAX_STEPS`], a finite duration
    /// `steps * dt`, finite ordered control bounds holding `initial_control`, and the shapes
    /// of the initial state and the target (their dimensions against the model's are checked
    /// by [`Simulator::new`]). Never panics.
    pub fn validate(&self) -> Result<()> {
        self.model.validate()?;
        check(
            "dt",
            self.dt,
            self.dt > 0.0,
            "time step must be finite and positive",
        )?;
        if self.steps == 0 || self.steps > MAX_STEPS {
            return Err(PhysicsError::InvalidParameter {
                name: "steps",
                value: self.steps as f64,
                reason: "an episode needs 1..=4294967295 steps (a uint32 on the wire)",
            });
        }
        check(
            "duration",
            self.dt * self.steps as f64,
            true,
            "steps * dt must be finite",
        )?;
        check("lambda_max", self.lambda_max, true, "must be finite")?;
        check(
            "lambda_min",
            self.lambda_min,
            self.lambda_min <= self.lambda_max,
            "must not exceed lambda_max",
        )?;
        check(
            "initial_control",
            self.initial_control,
            self.initial_control >= self.lambda_min && self.initial_control <= self.lambda_max,
            "must lie within [lambda_min, lambda_max]",
        )?;
        check(
            "detector_bandwidth",
            self.detector_bandwidth,
            self.detector_bandwidth >= 0.0,
            "must be finite and >= 0 (0: an ideal detector)",
        )?;
        if self.controls() != self.model.controls() {
            return Err(PhysicsError::InvalidParameter {
                name: "more_controls",
                value: self.more_controls.len() as f64,
                reason: "the bounds of controls 2.. must be given once per extra control Hamiltonian of the model",
            });
        }
        for a in &self.more_controls {
            check("control max", a.max, true, "must be finite")?;
            check(
                "control min",
                a.min,
                a.min <= a.max,
                "must not exceed its max",
            )?;
            check(
                "control initial",
                a.initial,
                a.initial >= a.min && a.initial <= a.max,
                "must lie within its bounds",
            )?;
        }
        if self.delay_steps > MAX_DELAY_STEPS {
            return Err(PhysicsError::InvalidParameter {
                name: "delay_steps",
                value: self.delay_steps as f64,
                reason: "a loop delay of at most 1048576 intervals",
            });
        }
        self.initial.validate()?;
        self.target.validate()
    }

    /// The (first) control held over interval `k` when `answers` answered measurements `0, 1,
    /// ...` ([`EpisodeSpec::applied_controls`]).
    pub fn applied(&self, answers: &[f64], k: usize) -> Option<f64> {
        self.applied_controls(answers, k).map(|c| c.first())
    }

    /// How many controls an answer of this episode carries (one per control Hamiltonian).
    pub fn controls(&self) -> usize {
        1 + self.more_controls.len()
    }

    /// Control `k`'s bounds and initial value (`k = 0` is `lambda_min`, `lambda_max`,
    /// `initial_control`), `None` past the last.
    pub fn axis(&self, k: usize) -> Option<ControlAxis> {
        match k {
            0 => Some(ControlAxis {
                min: self.lambda_min,
                max: self.lambda_max,
                initial: self.initial_control,
            }),
            k => self.more_controls.get(k - 1).copied(),
        }
    }

    /// Every control's bounds, in order.
    pub fn axes(&self) -> impl Iterator<Item = ControlAxis> + '_ {
        (0..self.controls()).filter_map(|k| self.axis(k))
    }

    /// The controls held before the first answer acts.
    pub fn initial_controls(&self) -> Controls {
        let mut c = Controls::splat(0.0, self.controls());
        for (v, a) in c.iter_mut().zip(self.axes()) {
            *v = a.initial;
        }
        c
    }

    /// The controls held over interval `k` when `answers` holds the answers to measurements
    /// `0, 1, ...`, [`EpisodeSpec::controls`] values each, row-major: the initial controls for
    /// `k <= delay_steps`, else answer `k - 1 - delay_steps`.
    pub fn applied_controls(&self, answers: &[f64], k: usize) -> Option<Controls> {
        if k <= self.delay_steps {
            return Some(self.initial_controls());
        }
        let n = self.controls();
        let j = k - 1 - self.delay_steps;
        answers
            .get(j * n..(j + 1) * n)
            .and_then(Controls::from_slice)
    }

    /// Clips every control to its bounds.
    pub fn clip_controls(&self, mut lambda: Controls) -> Controls {
        for (v, a) in lambda.iter_mut().zip(self.axes()) {
            *v = v.clamp(a.min, a.max);
        }
        lambda
    }

    /// The acceptance rule of an answer of this episode: exactly [`EpisodeSpec::controls`]
    /// values, each finite and within its bounds; never clipped. [`EpisodeSpec::control_value`]
    /// is its one-control form.
    pub fn check_controls(&self, lambda: &[f64]) -> std::result::Result<Controls, BadControl> {
        if lambda.len() != self.controls() {
            return Err(BadControl::Arity);
        }
        let c = Controls::from_slice(lambda).ok_or(BadControl::Arity)?;
        for (v, a) in c.iter().zip(self.axes()) {
            if !v.is_finite() {
                return Err(BadControl::NonFinite);
            }
            if *v < a.min || *v > a.max {
                return Err(BadControl::OutOfBounds);
            }
        }
        Ok(c)
    }

    /// Clips a control to the episode's bounds.
    pub fn clip(&self, lambda: f64) -> f64 {
        lambda.clamp(self.lambda_min, self.lambda_max)
    }

    /// Whether `lambda` is a finite control within bounds.
    pub fn in_bounds(&self, lambda: f64) -> bool {
        lambda.is_finite() && lambda >= self.lambda_min && lambda <= self.lambda_max
    }

    /// The acceptance rule of a control, written once: a control of this episode carries
    /// exactly one value, finite, within `[lambda_min, lambda_max]`; it is never clipped. The
    /// simulator applies it to every control it receives (`protocol`), the in-process loop to
    /// every answer of a local policy, and replay to every recorded control.
    pub fn control_value(&self, lambda: &[f64]) -> std::result::Result<f64, BadControl> {
        self.check_controls(lambda).map(|c| c.first())
    }
}

/// Why [`EpisodeSpec::control_value`] refuses a control.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum BadControl {
    /// Not exactly one value.
    Arity,
    /// NaN or infinite.
    NonFinite,
    /// Outside `[lambda_min, lambda_max]`.
    OutOfBounds,
}

impl BadControl {
    /// Stable name, the same as the simulator's rejection reason: `arity`, `non-finite`,
    /// `out-of-bounds`.
    pub fn name(self) -> &'static str {
        match self {
            BadControl::Arity => "arity",
            BadControl::NonFinite => "non-finite",
            BadControl::OutOfBounds => "out-of-bounds",
        }
    }
}

/// Per-step evaluation numbers of the true state (never shown to policies).
#[derive(Clone, Debug, PartialEq)]
pub struct Truth {
    /// Fidelity to the target.
    pub fidelity: f64,
    /// Energy (see [`Probe`]).
    pub energy: f64,
    /// `(<sx>, <sy>, <sz>)` of the (reduced) qubit or the per-spin means.
    pub bloch: [f64; 3],
    /// Purity `Tr rho^2`.
    pub purity: f64,
}

/// The simulator side of an episode: the true state, its noise, and the held control.
#[derive(Debug)]
pub struct Simulator {
    spec: EpisodeSpec,
    model: Box<dyn Model>,
    stepper: Stepper,
    state: State,
    noise: WienerNoise,
    probe: Probe,
    dw: Vec<f64>,
    dr: Vec<f64>,
    /// The detector of finite bandwidth and what it publishes (`None`: an ideal detector).
    detector: Option<(Detector, Vec<f64>)>,
    step: usize,
}

/// The truth in a probe's row: the observables (the first three are the Bloch vector), then
/// the fidelity and the energy.
fn truth_of_row(row: &[f64], observables: usize, purity: f64) -> Truth {
    Truth {
        bloch: [row[0], row[1], row[2]],
        fidelity: row[observables],
        energy: row[observables + 1],
        purity,
    }
}

impl Simulator {
    /// Validates `spec` and prepares step 0.
    pub fn new(spec: EpisodeSpec) -> Result<Self> {
        spec.validate()?;
        let model = spec.model.build()?;
        let stepper = Stepper::new(model.as_ref(), spec.scheme, spec.dt)?;
        let state = Self::initial_state(&spec, model.dim())?;
        let mut probe = Probe::new(
            model.as_ref(),
            Some(spec.target.to_target()),
            &spec.initial_controls(),
        )?;
        if spec.target_follows_drift {
            probe = probe.following_drift(model.as_ref())?;
        }
        let n = stepper.channels();
        let detector = Detector::of(&spec, n).map(|d| (d, vec![0.0; n]));
        Ok(Self {
            noise: WienerNoise::new(spec.seed, spec.episode, spec.dt),
            spec,
            model,
            stepper,
            state,
            probe,
            dw: vec![0.0; n],
            dr: vec![0.0; n],
            detector,
            step: 0,
        })
    }

    /// `spec`'s initial state as the simulator holds it: checked against the model's
    /// dimension `dim`, a state vector for the pure-state schemes (a density matrix refused),
    /// else a density matrix.
    fn initial_state(spec: &EpisodeSpec, dim: usize) -> Result<State> {
        let initial = spec.initial.to_state()?;
        if initial.dim() != dim {
            return Err(PhysicsError::DimensionMismatch {
                expected: dim,
                got: initial.dim(),
            });
        }
        match (spec.scheme.pure_states(), initial) {
            (true, s @ State::Pure(_)) => Ok(s),
            (true, State::Density(_)) => Err(PhysicsError::StateKind {
                scheme: spec.scheme.name(),
                kind: "density",
            }),
            (false, s) => Ok(s.into_density()),
        }
    }

    /// Integrates the next interval under the held control `lambda` (a one-control model's)
    /// and returns its record increments `dr` as the detector publishes them (the record itself
    /// for an ideal one), or `None` once all steps are done.
    pub fn advance(&mut self, lambda: f64) -> Result<Option<&[f64]>> {
        self.advance_controls(&[lambda])
    }

    /// [`Simulator::advance`] under one value per control Hamiltonian.
    pub fn advance_controls(&mut self, lambda: &[f64]) -> Result<Option<&[f64]>> {
        if self.step >= self.spec.steps {
            return Ok(None);
        }
        self.noise.fill(&mut self.dw);
        self.stepper
            .simulate_controls(&mut self.state, lambda, &self.dw, &mut self.dr)?;
        self.step += 1;
        match &mut self.detector {
            Some((d, y)) => {
                d.output(&self.dr, y);
                Ok(Some(y))
            }
            None => Ok(Some(&self.dr)),
        }
    }

    /// Number of intervals integrated so far.
    pub fn steps_done(&self) -> usize {
        self.step
    }

    /// The evaluation numbers of the current true state.
    pub fn truth(&self) -> Truth {
        let mut row = vec![0.0; self.probe.names().len()];
        let t = self.step as f64 * self.spec.dt;
        self.probe.measure_at(&self.state, t, &mut row);
        truth_of_row(&row, self.probe.observable_count(), self.state.purity())
    }

    /// The spec.
    pub fn spec(&self) -> &EpisodeSpec {
        &self.spec
    }

    /// The model.
    pub fn model(&self) -> &dyn Model {
        self.model.as_ref()
    }

    /// The true state (for tests and evaluation only).
    pub fn state(&self) -> &State {
        &self.state
    }
}

/// Up to [`LANES`] episodes of one spec, differing only in their noise (`seed`, `episode`) and
/// initial state, simulated side by side on a batched path (the qubit's [`QubitBatch`] under
/// Rouchon, every other model's [`SparseBatch`] under Rouchon or SSE): lane `l` is, bit for
/// bit, the [`Simulator`] of `specs[l]` (`physics/tests/sparse_batch.rs`). Lanes past the given
/// specs repeat the last one and are to be ignored.
#[derive(Debug)]
pub struct SimulatorBlock {
    specs: Vec<EpisodeSpec>,
    engine: Engine,
    /// Each lane's initial state as its simulator holds it (the truth before the first step).
    initial: Vec<State>,
    noise: LaneNoise,
    probe: Probe,
    cols: Vec<[f64; LANES]>,
    dw: Vec<[f64; LANES]>,
    dr: Vec<[f64; LANES]>,
    step: usize,
}

/// The batched stepper of a block and its lanes.
#[derive(Debug)]
enum Engine {
    Sparse {
        batch: Box<SparseBatch>,
        state: StateLanes,
        columns: Option<LaneColumns>,
    },
    Qubit {
        batch: Box<QubitBatch>,
        state: Box<QubitLanes>,
        columns: Option<LaneProbe>,
    },
}

impl SimulatorBlock {
    /// The block of `specs` (1..=[`LANES`] of them, equal but for `seed`, `episode` and
    /// `initial`), or `None` where the model and scheme have no batched path (Euler).
    pub fn new(specs: &[EpisodeSpec]) -> Result<Option<Self>> {
        let Some(first) = specs.first() else {
            return Err(PhysicsError::Numerical("a block of no episodes".into()));
        };
        if specs.len() > LANES {
            return Err(PhysicsError::Numerical(format!(
                "{} episodes in a block of {LANES}",
                specs.len()
            )));
        }
        let same = |s: &EpisodeSpec| {
            EpisodeSpec {
                seed: first.seed,
                episode: first.episode,
                initial: first.initial.clone(),
                ..s.clone()
            } == *first
        };
        if !specs.iter().all(same) {
            return Err(PhysicsError::Numerical(
                "the episodes of a block may differ only in their seed, episode and initial state"
                    .into(),
            ));
        }
        // The block publishes the record itself: a detector of finite bandwidth steps alone.
        if first.detector_bandwidth > 0.0 {
            return Ok(None);
        }
        // The batched kernels hold one control per lane and measure a fixed target.
        if first.controls() > 1 || first.target_follows_drift {
            return Ok(None);
        }
        let sim = Simulator::new(first.clone())?;
        let last = specs.len() - 1;
        // Each lane's initial state as its simulator prepares it (the model is the first's).
        let initial = (0..LANES)
            .map(|l| Simulator::initial_state(&specs[l.min(last)], sim.state.dim()))
            .collect::<Result<Vec<State>>>()?;
        let engine = if let Some(batch) = sim.stepper.sparse_batch() {
            let mut state = batch.lanes_of(&initial[0])?;
            for (l, s) in initial.iter().enumerate().skip(1) {
                state.set(l, s)?;
            }
            Engine::Sparse {
                batch: Box::new(batch),
                state,
                columns: sim.probe.lane_columns(first.scheme.pure_states()),
            }
        } else if let (Some(batch), State::Density(_)) = (sim.stepper.qubit_batch(), &sim.state) {
            let mut state = QubitLanes::of_state(&initial[0])?;
            for (l, s) in initial.iter().enumerate().skip(1) {
                state.set(l, s)?;
            }
            Engine::Qubit {
                batch: Box::new(batch),
                state: Box::new(state),
                columns: sim.probe.lanes(),
            }
        } else {
            return Ok(None);
        };
        let noise = LaneNoise::of((0..LANES).map(|l| {
            let s = &specs[l.min(last)];
            WienerNoise::new(s.seed, s.episode, s.dt)
        }));
        let n = sim.stepper.channels();
        Ok(Some(Self {
            specs: specs.to_vec(),
            engine,
            initial,
            noise,
            cols: vec![[0.0; LANES]; sim.probe.names().len()],
            probe: sim.probe,
            dw: vec![[0.0; LANES]; n],
            dr: vec![[0.0; LANES]; n],
            step: 0,
        }))
    }

    /// Integrates the next interval of every lane under its held control `lambda[l]` and
    /// returns the record increments `dr[j][l]` (channel `j`, lane `l`), or `None` once all
    /// steps are done ([`Simulator::advance`] of each lane).
    pub fn advance(&mut self, lambda: &[f64; LANES]) -> Result<Option<&[[f64; LANES]]>> {
        if self.step >= self.specs[0].steps {
            return Ok(None);
        }
        self.noise.fill_channels(&mut self.dw);
        match &mut self.engine {
            Engine::Sparse { batch, state, .. } => {
                batch.simulate(state, lambda, &self.dw, &mut self.dr)
            }
            Engine::Qubit { batch, state, .. } => {
                batch.simulate(state, lambda, &self.dw[0], &mut self.dr[0])
            }
        }
        self.step += 1;
        Ok(Some(&self.dr))
    }

    /// Number of episodes given (the lanes that count).
    pub fn len(&self) -> usize {
        self.specs.len()
    }

    /// Whether the block runs the sparse kernel (the cavity, the chain), whose step costs far
    /// more than the qubit's: callers whose per-lane work dominates a qubit step (policies
    /// with their own filters) gain from a block only there.
    pub fn is_sparse(&self) -> bool {
        matches!(self.engine, Engine::Sparse { .. })
    }

    /// The lanes' true states where the block runs the qubit's kernel (`None` on the sparse
    /// kernel): before the first step, the initial states as [`SimulatorBlock::state`] gives
    /// them.
    pub fn qubit_lanes(&self) -> Option<&QubitLanes> {
        match &self.engine {
            Engine::Qubit { state, .. } => Some(state),
            Engine::Sparse { .. } => None,
        }
    }

    /// Whether the block holds no episodes (never: [`SimulatorBlock::new`] refuses that).
    pub fn is_empty(&self) -> bool {
        self.specs.is_empty()
    }

    /// The spec of lane `l`.
    pub fn spec(&self, l: usize) -> &EpisodeSpec {
        &self.specs[l]
    }

    /// Lane `l`'s true state (as its simulator holds it).
    pub fn state(&self, l: usize) -> State {
        if self.step == 0 {
            return self.initial[l].clone();
        }
        match &self.engine {
            Engine::Sparse { state, .. } => state.lane(l),
            Engine::Qubit { state, .. } => {
                // Mat2 is row-major, nalgebra column-major.
                let [a00, a01, a10, a11] = state.lane(l).0;
                State::Density(DMatrix::from_column_slice(2, 2, &[a00, a10, a01, a11]))
            }
        }
    }

    /// The fidelity and the energy of every lane's true state, those of [`Simulator::truth`]
    /// bit for bit (side by side where the probe has a lane-wise form; the initial states, as
    /// given, lane by lane).
    pub fn fidelity_energy(&mut self) -> ([f64; LANES], [f64; LANES]) {
        let observed = match (&self.engine, self.step) {
            (_, 0) => false,
            (
                Engine::Sparse {
                    state,
                    columns: Some(c),
                    ..
                },
                _,
            ) => {
                c.observe(state, &mut self.cols);
                true
            }
            (
                Engine::Qubit {
                    batch,
                    state,
                    columns: Some(c),
                },
                _,
            ) => {
                c.observe(batch, state, &mut self.cols);
                true
            }
            _ => false,
        };
        if observed {
            let k = self.probe.observable_count();
            return (self.cols[k], self.cols[k + 1]);
        }
        let (mut f, mut e) = ([0.0; LANES], [0.0; LANES]);
        for l in 0..LANES {
            let t = self.truth(l);
            (f[l], e[l]) = (t.fidelity, t.energy);
        }
        (f, e)
    }

    /// The evaluation numbers of lane `l`'s true state ([`Simulator::truth`]).
    pub fn truth(&self, l: usize) -> Truth {
        let state = self.state(l);
        let mut row = vec![0.0; self.probe.names().len()];
        self.probe.measure(&state, &mut row);
        truth_of_row(&row, self.probe.observable_count(), state.purity())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::models::QubitParams;

    fn spec() -> EpisodeSpec {
        EpisodeSpec {
            model: ModelSpec::Qubit(QubitParams::default()),
            scheme: Scheme::Rouchon,
            dt: 0.03,
            steps: 5,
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
    fn state_data_round_trips_and_validates() {
        let s = State::from_bloch([0.1, 0.2, 0.3]).unwrap();
        assert_eq!(StateData::from_state(&s).to_state().unwrap(), s);
        let p = State::pure_from_bloch([0.0, 1.0, 0.0]).unwrap();
        assert_eq!(StateData::from_state(&p).to_state().unwrap(), p);
        let bad = StateData {
            dim: 2,
            pure: true,
            re: vec![1.0, 1.0],
            im: vec![0.0, 0.0],
        };
        assert!(bad.to_state().is_err());
        let short = StateData {
            dim: 2,
            pure: false,
            re: vec![1.0],
            im: vec![0.0],
        };
        assert!(short.to_state().is_err());
    }

    #[test]
    fn simulator_runs_exactly_the_given_steps() {
        let mut sim = Simulator::new(spec()).unwrap();
        let mut n = 0;
        while sim.advance(0.5).unwrap().is_some() {
            n += 1;
        }
        assert_eq!(n, 5);
        assert_eq!(sim.steps_done(), 5);
        let t = sim.truth();
        assert!((t.fidelity - 0.5 * (1.0 + t.bloch[1])).abs() < 1e-14);
    }

    #[test]
    fn invalid_specs_are_rejected() {
        let mut s = spec();
        s.lambda_min = 5.0;
        assert!(Simulator::new(s).is_err());
        let mut s = spec();
        s.initial_control = 9.0;
        assert!(Simulator::new(s).is_err());
        let mut s = spec();
        s.steps = 0;
        assert!(Simulator::new(s).is_err());
    }

    #[test]
    fn validate_refuses_every_bad_number_without_panicking() {
        let reason = |s: EpisodeSpec| s.validate().unwrap_err().to_string();
        assert!(spec().validate().is_ok());
        let mut s = spec();
        s.steps = MAX_STEPS + 1;
        assert!(reason(s).contains("uint32"));
        let mut s = spec();
        s.dt = 1e308;
        s.steps = 10;
        assert!(reason(s).contains("duration"));
        let mut s = spec();
        s.dt = f64::NAN;
        assert!(reason(s).contains("dt"));
        let mut s = spec();
        s.model = ModelSpec::Qubit(QubitParams {
            eta: f64::NAN,
            ..QubitParams::default()
        });
        assert!(reason(s).contains("eta"));
        let mut s = spec();
        s.lambda_min = f64::NEG_INFINITY;
        assert!(reason(s).contains("lambda_min"));
        let mut s = spec();
        s.initial.dim = usize::MAX;
        assert!(reason(s).contains("too large"));
        let mut s = spec();
        s.initial.re[0] = f64::INFINITY;
        assert!(reason(s).contains("non-finite"));
        let mut s = spec();
        s.initial = StateData::from_state(&State::basis(4, 0).unwrap());
        assert!(
            Simulator::new(s)
                .unwrap_err()
                .to_string()
                .contains("dimension mismatch")
        );
        let mut s = spec();
        s.target = TargetSpec::Pure {
            re: vec![1.0, 0.0],
            im: vec![0.0],
        };
        assert!(reason(s.clone()).contains("imaginary"));
        assert!(matches!(s.target.to_target(), Target::Pure(v) if v.len() == 1));
        let mut s = spec();
        s.target = TargetSpec::Bloch([f64::NAN, 0.0, 1.0]);
        assert!(reason(s).contains("unit vector"));
    }
}
