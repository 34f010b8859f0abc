//! Model files: a continuously measured system written as TOML, without Rust (docs/models.md).
//!
//! A file names its subsystems (tensor factors, first on the slowest index), its parameters,
//! the drift and control Hamiltonians, the measured channels, the reported observables, the
//! initial state, the target and the episode's defaults. [`ModelFile::parse`] evaluates every
//! expression into a [`CustomSpec`], the form the protocol carries, so a controller needs the
//! operators only, never the file.

mod expr;

use crate::episode::TargetSpec;
use crate::error::{PhysicsError, Result};
use crate::models::{
    ChannelData, CustomModel, CustomSpec, MAX_CUSTOM_DIM, Model, ObservableData, OpData,
};
use crate::operators::{
    destroy, number as number_op, on_site, sigma_minus, sigma_x, sigma_y, sigma_z,
};
use crate::sparse::SparseOp;
use crate::spectrum;
use crate::state::State;
use crate::stepper::Scheme;
use expr::{Scope, Value};
use num_complex::Complex64;
use serde::Deserialize;
use std::collections::BTreeMap;
use std::path::Path;

type C = Complex64;

/// Largest model file read, in bytes.
pub const MAX_FILE_BYTES: u64 = 1 << 20;

/// One tensor factor of a model file's space.
#[derive(Clone, Debug, PartialEq)]
pub struct Subsystem {
    /// Its name in expressions (`sz(q)`).
    pub name: String,
    /// What it is.
    pub kind: SubsystemKind,
}

/// The kinds of subsystem a file may name.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum SubsystemKind {
    /// A qubit: `sx sy sz sp sm` (basis `|0>, |1>`, `sz|0> = |0>`, `sm = |0><1|`).
    Qubit,
    /// A chain of `n` spins-1/2: the same operators at a site index, `sx(s, i)`.
    Spins(usize),
    /// A bosonic mode truncated to `cutoff` Fock states: `a adag n`.
    Mode(usize),
}

impl SubsystemKind {
    /// Its dimension.
    pub fn dim(self) -> usize {
        match self {
            SubsystemKind::Qubit => 2,
            SubsystemKind::Spins(n) => 1 << n,
            SubsystemKind::Mode(d) => d,
        }
    }

    fn has(self, op: &str) -> bool {
        match self {
            SubsystemKind::Qubit | SubsystemKind::Spins(_) => {
                matches!(op, "sx" | "sy" | "sz" | "sp" | "sm")
            }
            SubsystemKind::Mode(_) => matches!(op, "a" | "adag" | "n"),
        }
    }
}

const OPERATORS: [&str; 8] = ["sx", "sy", "sz", "sp", "sm", "a", "adag", "n"];

/// A state named by a file's `initial` or `target` table.
#[derive(Clone, Debug, PartialEq)]
pub enum StateChoice {
    /// Every qubit and spin in the state of this Bloch vector, every mode in vacuum (pure for a
    /// unit vector, else mixed).
    Bloch([f64; 3]),
    /// The ground state of `H(lambda)`.
    Ground(f64),
    /// Amplitudes of a pure state of the whole space.
    Amplitudes {
        /// Real parts.
        re: Vec<f64>,
        /// Imaginary parts.
        im: Vec<f64>,
    },
}

/// A model file, evaluated.
#[derive(Clone, Debug, PartialEq)]
pub struct ModelFile {
    /// The model's operators: what the protocol carries.
    pub spec: CustomSpec,
    /// The file's one-line description, if it has one.
    pub description: Option<String>,
    /// The tensor factors, in order.
    pub subsystems: Vec<Subsystem>,
    /// Every parameter's value, after overrides.
    pub parameters: BTreeMap<String, f64>,
    /// Each control's bounds and initial value, in the order of its Hamiltonian (`[control]`,
    /// or `[[controls]]` for several).
    pub controls: Vec<ControlRange>,
    /// The initial state (`None`: the caller's default).
    pub initial: Option<StateChoice>,
    /// The target (`None`: the caller's default).
    pub target: Option<StateChoice>,
    /// The target follows the drift (`[target] follows_drift = true`):
    /// [`crate::EpisodeSpec::target_follows_drift`].
    pub target_follows_drift: bool,
    /// Time step of an episode.
    pub dt: Option<f64>,
    /// Steps of an episode.
    pub steps: Option<usize>,
    /// Integration scheme.
    pub scheme: Option<Scheme>,
}

/// One control's range in a model file.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ControlRange {
    /// Lower bound.
    pub min: f64,
    /// Upper bound.
    pub max: f64,
    /// The value held over the first interval (`None`: 0 clipped to the bounds).
    pub initial: Option<f64>,
}

impl ControlRange {
    /// The initial value: the file's, else 0 clipped to the bounds.
    pub fn initial_or_default(&self) -> f64 {
        self.initial.unwrap_or(0.0_f64.clamp(self.min, self.max))
    }
}

/// A number or an expression over the parameters.
#[derive(Clone, Debug, Deserialize)]
#[serde(untagged)]
enum Number {
    Int(i64),
    Float(f64),
    Expr(String),
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct FileToml {
    name: String,
    #[serde(default)]
    description: Option<String>,
    #[serde(default)]
    parameters: BTreeMap<String, Number>,
    subsystems: Vec<SubsystemToml>,
    hamiltonian: String,
    #[serde(default)]
    control: Option<ControlToml>,
    #[serde(default)]
    controls: Vec<ControlToml>,
    channels: Vec<ChannelToml>,
    #[serde(default)]
    dissipators: Vec<DissipatorToml>,
    #[serde(default)]
    observables: Vec<ObservableToml>,
    #[serde(default)]
    initial: Option<StateToml>,
    #[serde(default)]
    target: Option<StateToml>,
    #[serde(default)]
    episode: EpisodeToml,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct SubsystemToml {
    name: String,
    kind: String,
    #[serde(default)]
    sites: Option<Number>,
    #[serde(default)]
    cutoff: Option<Number>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct ControlToml {
    hamiltonian: String,
    min: Number,
    max: Number,
    #[serde(default)]
    initial: Option<Number>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct ChannelToml {
    op: String,
    eta: Number,
    #[serde(default)]
    phase: Option<Number>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct DissipatorToml {
    op: String,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct ObservableToml {
    name: String,
    op: String,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct StateToml {
    #[serde(default)]
    bloch: Option<[Number; 3]>,
    #[serde(default)]
    ground: Option<Number>,
    #[serde(default)]
    re: Option<Vec<f64>>,
    #[serde(default)]
    im: Option<Vec<f64>>,
    #[serde(default)]
    follows_drift: Option<bool>,
}

#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
struct EpisodeToml {
    #[serde(default)]
    dt: Option<Number>,
    #[serde(default)]
    steps: Option<Number>,
    #[serde(default)]
    scheme: Option<String>,
}

fn invalid(msg: impl Into<String>) -> PhysicsError {
    PhysicsError::InvalidModel(msg.into())
}

/// Where expressions look names up.
struct FileScope<'a> {
    params: &'a BTreeMap<String, f64>,
    subsystems: &'a [Subsystem],
    dim: usize,
}

impl FileScope<'_> {
    /// `local` (an operator of factor `k`) on the whole space.
    fn embed(&self, k: usize, local: &SparseOp) -> SparseOp {
        let left: usize = self.subsystems[..k].iter().map(|s| s.kind.dim()).product();
        let right: usize = self.subsystems[k + 1..]
            .iter()
            .map(|s| s.kind.dim())
            .product();
        SparseOp::identity(left)
            .kron(local)
            .kron(&SparseOp::identity(right))
    }
}

fn pauli(name: &str) -> SparseOp {
    match name {
        "sx" => sigma_x(),
        "sy" => sigma_y(),
        "sz" => sigma_z(),
        "sm" => sigma_minus(),
        _ => sigma_minus().adjoint(),
    }
}

impl Scope for FileScope<'_> {
    fn name(&self, name: &str) -> Option<std::result::Result<Value, String>> {
        if let Some(v) = self.params.get(name) {
            return Some(Ok(Value::Scalar(C::new(*v, 0.0))));
        }
        (name == "pi").then(|| Ok(Value::Scalar(C::new(std::f64::consts::PI, 0.0))))
    }

    fn is_operator(&self, name: &str) -> bool {
        OPERATORS.contains(&name)
    }

    fn is_subsystem(&self, name: &str) -> bool {
        self.subsystems.iter().any(|s| s.name == name)
    }

    fn operator(
        &self,
        name: &str,
        sub: Option<&str>,
        index: Option<i64>,
    ) -> std::result::Result<Value, String> {
        let k = match sub {
            Some(n) => self
                .subsystems
                .iter()
                .position(|s| s.name == n)
                .ok_or_else(|| format!("no subsystem {n:?}"))?,
            None => {
                let having: Vec<usize> = (0..self.subsystems.len())
                    .filter(|&k| self.subsystems[k].kind.has(name))
                    .collect();
                match having.as_slice() {
                    [k] => *k,
                    [] => return Err(format!("no subsystem has the operator {name}")),
                    _ => {
                        return Err(format!(
                            "{name} of which subsystem? write {name}({}, ...)",
                            self.subsystems[having[0]].name
                        ));
                    }
                }
            }
        };
        let s = &self.subsystems[k];
        if !s.kind.has(name) {
            return Err(format!("subsystem {} has no operator {name}", s.name));
        }
        let local = match (s.kind, index) {
            (SubsystemKind::Qubit, None) => pauli(name),
            (SubsystemKind::Spins(n), Some(i)) => {
                if i < 0 || i as usize >= n {
                    return Err(format!(
                        "site {i} outside the chain {} of {n} spins (0..={})",
                        s.name,
                        n - 1
                    ));
                }
                on_site(&pauli(name), i as usize, n)
            }
            (SubsystemKind::Spins(_), None) => {
                return Err(format!("{name} of the chain {} needs a site index", s.name));
            }
            (SubsystemKind::Mode(d), None) => match name {
                "a" => destroy(d),
                "adag" => destroy(d).adjoint(),
                _ => number_op(d),
            },
            (_, Some(_)) => return Err(format!("{} takes no site index", s.name)),
        };
        Ok(Value::Op(self.embed(k, &local)))
    }

    fn dim(&self) -> usize {
        self.dim
    }
}

/// Resolves the parameters in dependency order (a parameter may be an expression over others).
fn resolve_parameters(
    raw: &BTreeMap<String, Number>,
    overrides: &[(String, f64)],
) -> Result<BTreeMap<String, f64>> {
    for (k, _) in overrides {
        if !raw.contains_key(k) {
            return Err(invalid(format!(
                "--param {k}: the file has no parameter {k:?} (it has: {})",
                raw.keys().cloned().collect::<Vec<_>>().join(", ")
            )));
        }
    }
    let mut done: BTreeMap<String, f64> = BTreeMap::new();
    for (k, v) in overrides {
        if !v.is_finite() {
            return Err(invalid(format!("--param {k}={v}: not finite")));
        }
        done.insert(k.clone(), *v);
    }
    let mut pending: Vec<&String> = raw.keys().filter(|k| !done.contains_key(*k)).collect();
    while !pending.is_empty() {
        let before = pending.len();
        let mut errors = Vec::new();
        pending.retain(|k| {
            let scope = FileScope {
                params: &done,
                subsystems: &[],
                dim: 1,
            };
            match number(&raw[*k], &scope, &format!("parameter {k}")) {
                Ok(v) => {
                    done.insert((*k).clone(), v);
                    false
                }
                Err(e) => {
                    errors.push(e.to_string());
                    true
                }
            }
        });
        if pending.len() == before {
            return Err(invalid(format!(
                "parameters that cannot be evaluated (unknown names or a cycle): {}",
                errors.join("; ")
            )));
        }
    }
    Ok(done)
}

fn number(n: &Number, scope: &dyn Scope, what: &str) -> Result<f64> {
    let v = match n {
        Number::Int(i) => *i as f64,
        Number::Float(f) => *f,
        Number::Expr(src) => {
            let e = expr::parse(src).map_err(|e| invalid(format!("{what}: {e}")))?;
            match expr::eval(&e, scope).map_err(|e| invalid(format!("{what}: {e}")))? {
                Value::Scalar(z) if z.im == 0.0 => z.re,
                Value::Scalar(z) => return Err(invalid(format!("{what} must be real, got {z}"))),
                Value::Op(_) => {
                    return Err(invalid(format!("{what} must be a number, got an operator")));
                }
            }
        }
    };
    if !v.is_finite() {
        return Err(invalid(format!("{what} = {v} is not finite")));
    }
    Ok(v)
}

fn whole(n: &Number, scope: &dyn Scope, what: &str) -> Result<usize> {
    let v = number(n, scope, what)?;
    if v < 0.0 || v.fract() != 0.0 || v > 1e9 {
        return Err(invalid(format!("{what} must be a whole number, got {v}")));
    }
    Ok(v as usize)
}

fn operator(src: &str, scope: &FileScope<'_>, what: &str) -> Result<SparseOp> {
    let e = expr::parse(src).map_err(|e| invalid(format!("{what}: {e}")))?;
    match expr::eval(&e, scope).map_err(|e| invalid(format!("{what}: {e}")))? {
        Value::Op(o) => Ok(o),
        Value::Scalar(z) => Ok(SparseOp::identity(scope.dim).scaled(z)),
    }
}

fn subsystems(raw: &[SubsystemToml], params: &BTreeMap<String, f64>) -> Result<Vec<Subsystem>> {
    if raw.is_empty() {
        return Err(invalid("no subsystems"));
    }
    let scope = FileScope {
        params,
        subsystems: &[],
        dim: 1,
    };
    let mut out: Vec<Subsystem> = Vec::new();
    for s in raw {
        let ok_name = s
            .name
            .chars()
            .next()
            .is_some_and(|c| c.is_ascii_alphabetic())
            && s.name
                .chars()
                .all(|c| c.is_ascii_alphanumeric() || c == '_');
        if !ok_name || OPERATORS.contains(&s.name.as_str()) || params.contains_key(&s.name) {
            return Err(invalid(format!(
                "subsystem name {:?}: a letter then letters, digits or _, and not an operator's or a parameter's name",
                s.name
            )));
        }
        if out.iter().any(|o| o.name == s.name) {
            return Err(invalid(format!("subsystem {:?} named twice", s.name)));
        }
        let what = format!("subsystem {}", s.name);
        let kind = match (s.kind.as_str(), &s.sites, &s.cutoff) {
            ("qubit", None, None) => SubsystemKind::Qubit,
            ("spins", Some(n), None) => {
                let n = whole(n, &scope, &format!("{what}: sites"))?;
                if !(1..=12).contains(&n) {
                    return Err(invalid(format!("{what}: {n} sites (1 to 12)")));
                }
                SubsystemKind::Spins(n)
            }
            ("mode", None, Some(d)) => {
                let d = whole(d, &scope, &format!("{what}: cutoff"))?;
                if !(2..=MAX_CUSTOM_DIM).contains(&d) {
                    return Err(invalid(format!(
                        "{what}: cutoff {d} (2 to {MAX_CUSTOM_DIM})"
                    )));
                }
                SubsystemKind::Mode(d)
            }
            (k @ ("qubit" | "spins" | "mode"), _, _) => {
                return Err(invalid(format!(
                    "{what}: a {k} takes {}",
                    match k {
                        "qubit" => "neither sites nor cutoff",
                        "spins" => "sites (and no cutoff)",
                        _ => "cutoff (and no sites)",
                    }
                )));
            }
            (k, _, _) => {
                return Err(invalid(format!(
                    "{what}: unknown kind {k:?} (qubit, spins or mode)"
                )));
            }
        };
        out.push(Subsystem {
            name: s.name.clone(),
            kind,
        });
    }
    let dim = out
        .iter()
        .try_fold(1usize, |acc, s| acc.checked_mul(s.kind.dim()))
        .filter(|&d| d <= MAX_CUSTOM_DIM);
    if dim.is_none() {
        return Err(invalid(format!(
            "the space is larger than {MAX_CUSTOM_DIM} dimensions"
        )));
    }
    Ok(out)
}

fn default_observables(scope: &FileScope<'_>) -> Result<(Vec<ObservableData>, bool)> {
    let first = &scope.subsystems[0];
    let ops: Vec<SparseOp> = match first.kind {
        SubsystemKind::Qubit => ["sx", "sy", "sz"]
            .iter()
            .map(|p| scope.embed(0, &pauli(p)))
            .collect(),
        SubsystemKind::Spins(n) => {
            let inv = C::new(1.0 / n as f64, 0.0);
            ["sx", "sy", "sz"]
                .iter()
                .map(|p| {
                    let total = (0..n).fold(SparseOp::zeros(1 << n), |acc, i| {
                        acc.add_scaled(&on_site(&pauli(p), i, n), C::new(1.0, 0.0))
                    });
                    scope.embed(0, &total.scaled(inv))
                })
                .collect()
        }
        SubsystemKind::Mode(_) => {
            return Err(invalid(
                "the first subsystem is a mode: give [[observables]] (at least three; the first three are reported as the Bloch vector)",
            ));
        }
    };
    let qubit = matches!(first.kind, SubsystemKind::Qubit | SubsystemKind::Spins(1));
    Ok((
        ["sx", "sy", "sz"]
            .iter()
            .zip(&ops)
            .map(|(n, o)| ObservableData {
                name: (*n).into(),
                op: OpData::from_op(o),
            })
            .collect(),
        qubit,
    ))
}

fn state_choice(raw: &StateToml, scope: &FileScope<'_>, what: &str) -> Result<StateChoice> {
    match (raw.bloch.as_ref(), raw.ground.as_ref(), &raw.re, &raw.im) {
        (Some(b), None, None, None) => {
            let mut r = [0.0; 3];
            for (k, n) in b.iter().enumerate() {
                r[k] = number(n, scope, &format!("{what}: bloch[{k}]"))?;
            }
            Ok(StateChoice::Bloch(r))
        }
        (None, Some(l), None, None) => Ok(StateChoice::Ground(number(
            l,
            scope,
            &format!("{what}: ground"),
        )?)),
        (None, None, Some(re), Some(im)) => Ok(StateChoice::Amplitudes {
            re: re.clone(),
            im: im.clone(),
        }),
        _ => Err(invalid(format!(
            "{what}: give exactly one of bloch = [x, y, z], ground = <lambda> or re = [...] with im = [...]"
        ))),
    }
}

impl ModelFile {
    /// Reads and evaluates the model file at `path`, with parameters overridden by
    /// `overrides` (`--param name=value`).
    pub fn read(path: &Path, overrides: &[(String, f64)]) -> Result<Self> {
        let where_ = path.display();
        let meta = std::fs::metadata(path)
            .map_err(|e| invalid(format!("cannot read the model file {where_}: {e}")))?;
        if meta.len() > MAX_FILE_BYTES {
            return Err(invalid(format!(
                "model file {where_} has {} bytes (at most {MAX_FILE_BYTES})",
                meta.len()
            )));
        }
        let text = std::fs::read_to_string(path)
            .map_err(|e| invalid(format!("cannot read the model file {where_}: {e}")))?;
        Self::parse(&text, overrides).map_err(|e| match e {
            PhysicsError::InvalidModel(m) => invalid(format!("{where_}: {m}")),
            other => other,
        })
    }

    /// Evaluates the model file `text`.
    pub fn parse(text: &str, overrides: &[(String, f64)]) -> Result<Self> {
        let raw: FileToml = toml::from_str(text).map_err(|e| invalid(e.to_string()))?;
        let parameters = resolve_parameters(&raw.parameters, overrides)?;
        let subsystems = subsystems(&raw.subsystems, &parameters)?;
        let dim = subsystems.iter().map(|s| s.kind.dim()).product();
        let scope = FileScope {
            params: &parameters,
            subsystems: &subsystems,
            dim,
        };
        let h_drift = operator(&raw.hamiltonian, &scope, "hamiltonian")?;
        let (tables, key) = match (&raw.control, raw.controls.as_slice()) {
            (Some(one), []) => (std::slice::from_ref(one), "control"),
            (None, []) => {
                return Err(invalid(
                    "no control: give [control] (hamiltonian, min, max), or [[controls]] for several".to_string(),
                ));
            }
            (None, many) if many.len() <= crate::MAX_CONTROLS => (many, "controls"),
            (None, many) => {
                return Err(invalid(format!(
                    "{} [[controls]] (at most {})",
                    many.len(),
                    crate::MAX_CONTROLS
                )));
            }
            (Some(_), _) => {
                return Err(invalid(
                    "both [control] and [[controls]]: give one of them".to_string(),
                ));
            }
        };
        let mut control_ops = Vec::new();
        let mut controls = Vec::new();
        for (k, c) in tables.iter().enumerate() {
            let what = if key == "control" {
                key.to_string()
            } else {
                format!("controls[{k}]")
            };
            control_ops.push(operator(
                &c.hamiltonian,
                &scope,
                &format!("{what}.hamiltonian"),
            )?);
            let min = number(&c.min, &scope, &format!("{what}.min"))?;
            let max = number(&c.max, &scope, &format!("{what}.max"))?;
            if min > max {
                return Err(invalid(format!("{what}.min {min} above {what}.max {max}")));
            }
            let initial = c
                .initial
                .as_ref()
                .map(|n| number(n, &scope, &format!("{what}.initial")))
                .transpose()?;
            if let Some(l) = initial
                && !(min..=max).contains(&l)
            {
                return Err(invalid(format!(
                    "{what}.initial {l} outside [{min}, {max}]"
                )));
            }
            controls.push(ControlRange { min, max, initial });
        }
        let mut channels = Vec::new();
        for (j, ch) in raw.channels.iter().enumerate() {
            let what = format!("channels[{j}]");
            let op = operator(&ch.op, &scope, &format!("{what}.op"))?;
            let eta = number(&ch.eta, &scope, &format!("{what}.eta"))?;
            let phase = match &ch.phase {
                Some(p) => number(p, &scope, &format!("{what}.phase"))?,
                None => 0.0,
            };
            let op = if phase == 0.0 {
                op
            } else {
                op.scaled(C::from_polar(1.0, -phase))
            };
            channels.push(ChannelData {
                op: OpData::from_op(&op),
                eta,
            });
        }
        let dissipators = raw
            .dissipators
            .iter()
            .enumerate()
            .map(|(j, d)| {
                Ok(OpData::from_op(&operator(
                    &d.op,
                    &scope,
                    &format!("dissipators[{j}].op"),
                )?))
            })
            .collect::<Result<Vec<_>>>()?;
        let (observables, qubit) = if raw.observables.is_empty() {
            default_observables(&scope)?
        } else {
            let obs = raw
                .observables
                .iter()
                .map(|o| {
                    Ok(ObservableData {
                        name: o.name.clone(),
                        op: OpData::from_op(&operator(
                            &o.op,
                            &scope,
                            &format!("observable {}", o.name),
                        )?),
                    })
                })
                .collect::<Result<Vec<_>>>()?;
            (obs, false)
        };
        let initial = raw
            .initial
            .as_ref()
            .map(|s| state_choice(s, &scope, "initial"))
            .transpose()?;
        let target = raw
            .target
            .as_ref()
            .map(|s| state_choice(s, &scope, "target"))
            .transpose()?;
        if raw
            .initial
            .as_ref()
            .is_some_and(|s| s.follows_drift.is_some())
        {
            return Err(invalid(
                "initial.follows_drift: only the target follows the drift".to_string(),
            ));
        }
        let target_follows_drift = raw
            .target
            .as_ref()
            .and_then(|s| s.follows_drift)
            .unwrap_or(false);
        if target_follows_drift && matches!(target, Some(StateChoice::Ground(_))) {
            return Err(invalid(
                "target.follows_drift: a ground state is a fixed target (give bloch or amplitudes)"
                    .to_string(),
            ));
        }
        let energy_control = match target {
            Some(StateChoice::Ground(l)) => Some(l),
            _ => None,
        };
        let dt = raw
            .episode
            .dt
            .as_ref()
            .map(|n| number(n, &scope, "episode.dt"))
            .transpose()?;
        if let Some(dt) = dt
            && dt <= 0.0
        {
            return Err(invalid(format!("episode.dt = {dt} must be positive")));
        }
        let steps = raw
            .episode
            .steps
            .as_ref()
            .map(|n| whole(n, &scope, "episode.steps"))
            .transpose()?;
        let scheme = raw
            .episode
            .scheme
            .as_deref()
            .map(|s| {
                s.parse::<Scheme>()
                    .map_err(|e| invalid(format!("episode.scheme: {e}")))
            })
            .transpose()?;
        let spec = CustomSpec {
            name: raw.name,
            dim,
            h_drift: OpData::from_op(&h_drift),
            h_control: OpData::from_op(&control_ops[0]),
            more_controls: control_ops[1..].iter().map(OpData::from_op).collect(),
            channels,
            dissipators,
            observables,
            energy_control,
            qubit,
        };
        // Building the model is its validation; the states it names are checked on it below.
        let model = CustomModel::new(&spec)?;
        let file = Self {
            spec,
            description: raw.description,
            subsystems,
            parameters,
            controls,
            initial,
            target,
            target_follows_drift,
            dt,
            steps,
            scheme,
        };
        // A state the file names must be one: checked now, not at the first episode.
        for choice in [&file.initial, &file.target].into_iter().flatten() {
            file.state(&model, choice)?;
        }
        Ok(file)
    }

    /// The model, built.
    pub fn model(&self) -> Result<CustomModel> {
        CustomModel::new(&self.spec)
    }

    /// Every qubit and spin in the state of Bloch vector `r`, every mode in vacuum.
    pub fn product_state(&self, r: [f64; 3]) -> Result<State> {
        let qubit = State::qubit_from_bloch(r)?;
        let mut acc: Option<State> = None;
        for s in &self.subsystems {
            let factor = match s.kind {
                SubsystemKind::Qubit => qubit.clone(),
                SubsystemKind::Spins(n) => (1..n).fold(qubit.clone(), |a, _| a.tensor(&qubit)),
                SubsystemKind::Mode(d) => State::basis(d, 0)?,
            };
            acc = Some(match acc {
                None => factor,
                Some(a) => a.tensor(&factor),
            });
        }
        acc.ok_or_else(|| invalid("no subsystems"))
    }

    /// The state `choice` names on `model` (this file's).
    pub fn state(&self, model: &dyn Model, choice: &StateChoice) -> Result<State> {
        match choice {
            StateChoice::Bloch(r) => self.product_state(*r),
            StateChoice::Ground(l) => {
                Ok(State::Pure(spectrum::ground_state(model, *l)?.ground_state))
            }
            StateChoice::Amplitudes { re, im } => {
                if re.len() != im.len() || re.len() != model.dim() {
                    return Err(PhysicsError::DimensionMismatch {
                        expected: model.dim(),
                        got: re.len().max(im.len()),
                    });
                }
                State::pure(re.iter().zip(im).map(|(&a, &b)| C::new(a, b)).collect())
            }
        }
    }

    /// The episode the file writes down, as `qloop sim --model-file` serves it without other
    /// flags (seed 0, episode 0, its scheme or Rouchon): the file must give `[episode]`'s `dt`
    /// and `steps`, `[initial]` and `[target]` (the command line supplies defaults for the
    /// ones a file leaves out).
    pub fn episode(&self) -> Result<crate::EpisodeSpec> {
        let model = self.model()?;
        let missing = |what: &str| invalid(format!("the file gives no {what}"));
        let initial = self.state(
            &model,
            self.initial.as_ref().ok_or_else(|| missing("[initial]"))?,
        )?;
        let target = self.target_spec(
            &model,
            self.target.as_ref().ok_or_else(|| missing("[target]"))?,
        )?;
        let [first, rest @ ..] = self.controls.as_slice() else {
            return Err(missing("control"));
        };
        let scheme = self.scheme.unwrap_or_default();
        let spec = crate::EpisodeSpec {
            model: crate::ModelSpec::Custom(std::sync::Arc::new(self.spec.clone())),
            scheme,
            dt: self.dt.ok_or_else(|| missing("episode.dt"))?,
            steps: self.steps.ok_or_else(|| missing("episode.steps"))?,
            seed: 0,
            episode: 0,
            initial: crate::StateData::from_state(&if scheme.pure_states() {
                initial
            } else {
                initial.into_density()
            }),
            target,
            lambda_min: first.min,
            lambda_max: first.max,
            initial_control: first.initial_or_default(),
            delay_steps: 0,
            detector_bandwidth: 0.0,
            more_controls: rest
                .iter()
                .map(|c| crate::episode::ControlAxis {
                    min: c.min,
                    max: c.max,
                    initial: c.initial_or_default(),
                })
                .collect(),
            target_follows_drift: self.target_follows_drift,
        };
        spec.validate()?;
        Ok(spec)
    }

    /// The target `choice` names, as an episode's target: a Bloch target on a model whose
    /// first factor is a qubit, else the pure state (a mixed state is refused).
    pub fn target_spec(&self, model: &dyn Model, choice: &StateChoice) -> Result<TargetSpec> {
        if let StateChoice::Bloch(r) = choice
            && self.spec.qubit
        {
            return Ok(TargetSpec::Bloch(*r));
        }
        match self.state(model, choice)? {
            State::Pure(v) => Ok(TargetSpec::Pure {
                re: v.iter().map(|z| z.re).collect(),
                im: v.iter().map(|z| z.im).collect(),
            }),
            State::Density(_) => Err(invalid(
                "the target must be a pure state (a unit Bloch vector)",
            )),
        }
    }
}

/// Parses `name=value` (a `--param`).
pub fn parse_override(s: &str) -> std::result::Result<(String, f64), String> {
    let (k, v) = s
        .split_once('=')
        .ok_or_else(|| format!("expected name=value, got {s:?}"))?;
    let v: f64 = v
        .trim()
        .parse()
        .map_err(|_| format!("{k}: {v:?} is not a number"))?;
    if !v.is_finite() {
        return Err(format!("{k}: {v} is not finite"));
    }
    Ok((k.trim().to_string(), v))
}

/// Parameters given by name, for tests and callers that build overrides in code.
pub fn overrides(pairs: &[(&str, f64)]) -> Vec<(String, f64)> {
    pairs.iter().map(|(k, v)| ((*k).to_string(), *v)).collect()
}
