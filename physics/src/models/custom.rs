//! A model given by its operators rather than by a name and parameters: what a model file
//! builds ([`crate::model_file`]) and what the protocol carries, so that a controller (a lab's
//! among them) can build its filter from the spec alone.
//!
//! Conventions are those of every model: `H(lambda) = H_drift + lambda H_control`, each channel's
//! operator already carries its local-oscillator phase factor `e^{-i phi}`, and the first three
//! observables are what truth messages report as the Bloch vector.

use super::{Channel, Model, check_eta};
use crate::error::{PhysicsError, Result};
use crate::sparse::SparseOp;
use num_complex::Complex64;
use serde::{Deserialize, Serialize};

/// Largest Hilbert-space dimension of a model given by its operators (a chain of 12 spins).
pub const MAX_CUSTOM_DIM: usize = 4096;

/// Most measured channels of a model given by its operators.
pub const MAX_CHANNELS: usize = 8;

/// Most reported observables of a model given by its operators.
pub const MAX_OBSERVABLES: usize = 16;

/// Most entries of one operator given as data (a spec from the network must not make its
/// reader allocate without bound; a 12-spin chain's Hamiltonian has about 10^5).
pub const MAX_ENTRIES: usize = 1 << 20;

/// Longest model or observable name.
pub(crate) const MAX_NAME: usize = 64;

/// How far from Hermitian a Hamiltonian or observable may be, relative to its largest entry.
const HERMITIAN_TOLERANCE: f64 = 1e-12;

/// A sparse operator as data: entry `k` is `(rows[k], cols[k], re[k] + i im[k])`, repeated
/// positions summed (the wire's and the config's form of a [`SparseOp`]).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields)]
pub struct OpData {
    /// Row of each entry.
    pub rows: Vec<u32>,
    /// Column of each entry.
    pub cols: Vec<u32>,
    /// Real part of each entry.
    pub re: Vec<f64>,
    /// Imaginary part of each entry.
    pub im: Vec<f64>,
}

impl OpData {
    /// The entries of `op`.
    pub fn from_op(op: &SparseOp) -> Self {
        let mut d = Self::default();
        for (r, c, v) in op.triplets() {
            d.rows.push(r as u32);
            d.cols.push(c as u32);
            d.re.push(v.re);
            d.im.push(v.im);
        }
        d
    }

    /// Checks the entries (equal lengths, positions inside `dim`, finite values) and builds the
    /// operator; `what` names it in the error.
    pub fn to_op(&self, dim: usize, what: &str) -> Result<SparseOp> {
        let n = self.rows.len();
        if self.cols.len() != n || self.re.len() != n || self.im.len() != n {
            return Err(invalid(format!(
                "{what}: {} rows, {} columns, {} real and {} imaginary parts (they must be as many)",
                n,
                self.cols.len(),
                self.re.len(),
                self.im.len()
            )));
        }
        if n > MAX_ENTRIES.min(dim.saturating_mul(dim).saturating_mul(4)) {
            return Err(invalid(format!(
                "{what}: {n} entries for a {dim}x{dim} operator (at most {})",
                MAX_ENTRIES.min(dim.saturating_mul(dim).saturating_mul(4))
            )));
        }
        for k in 0..n {
            let (r, c) = (self.rows[k] as usize, self.cols[k] as usize);
            if r >= dim || c >= dim {
                return Err(invalid(format!(
                    "{what}: entry ({r}, {c}) outside a {dim}x{dim} operator"
                )));
            }
            if !self.re[k].is_finite() || !self.im[k].is_finite() {
                return Err(invalid(format!(
                    "{what}: entry ({r}, {c}) is not finite ({} + {}i)",
                    self.re[k], self.im[k]
                )));
            }
        }
        Ok(SparseOp::from_triplets(
            dim,
            (0..n).map(|k| {
                (
                    self.rows[k] as usize,
                    self.cols[k] as usize,
                    Complex64::new(self.re[k], self.im[k]),
                )
            }),
        ))
    }
}

/// One measured channel as data.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ChannelData {
    /// The measured operator `c`, its local-oscillator phase factor included.
    pub op: OpData,
    /// Detection efficiency in (0, 1].
    pub eta: f64,
}

/// One reported observable as data.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ObservableData {
    /// Its name (a report column).
    pub name: String,
    /// The Hermitian operator.
    pub op: OpData,
}

/// A model given by its operators.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CustomSpec {
    /// Its name (reports, logs).
    pub name: String,
    /// Hilbert-space dimension, `1..=`[`MAX_CUSTOM_DIM`].
    pub dim: usize,
    /// `H(0)`, Hermitian.
    pub h_drift: OpData,
    /// `dH / dlambda`, Hermitian.
    pub h_control: OpData,
    /// The Hamiltonians of controls 2.. (`dH / dlambda_k`), Hermitian, at most
    /// [`crate::MAX_CONTROLS`]` - 1`: a model with several controls.
    #[serde(default)]
    pub more_controls: Vec<OpData>,
    /// The measured channels, `1..=`[`MAX_CHANNELS`].
    pub channels: Vec<ChannelData>,
    /// Unmeasured dissipators, at most [`MAX_CHANNELS`].
    #[serde(default)]
    pub dissipators: Vec<OpData>,
    /// The reported observables, at least three (the first three are reported as the Bloch
    /// vector), at most [`MAX_OBSERVABLES`].
    pub observables: Vec<ObservableData>,
    /// The control whose Hamiltonian defines the reported energy (`None`: the applied one).
    pub energy_control: Option<f64>,
    /// Whether the first tensor factor is a qubit whose Pauli expectations are the first three
    /// observables, so that a Bloch-vector target (on the reduced qubit) makes sense.
    pub qubit: bool,
}

impl CustomSpec {
    /// Checks everything [`CustomModel::new`] needs: names, dimension, every operator's entries,
    /// Hermitian Hamiltonians and observables, efficiencies, counts.
    pub fn validate(&self) -> Result<()> {
        CustomModel::new(self).map(|_| ())
    }
}

fn invalid(msg: String) -> PhysicsError {
    PhysicsError::InvalidModel(msg)
}

fn check_name(what: &str, name: &str) -> Result<()> {
    if name.is_empty() || name.len() > MAX_NAME || name.chars().any(|c| c.is_control()) {
        return Err(invalid(format!(
            "{what} name {name:?} must have 1 to {MAX_NAME} bytes and no control characters"
        )));
    }
    Ok(())
}

fn check_hermitian(op: &SparseOp, what: &str) -> Result<()> {
    let scale = op.vals().iter().map(|v| v.norm()).fold(0.0, f64::max);
    let err = op.hermiticity_error();
    if err > HERMITIAN_TOLERANCE * scale.max(1.0) {
        return Err(invalid(format!(
            "{what} is not Hermitian (|A - A^dag| = {err:.3e})"
        )));
    }
    Ok(())
}

/// A model given by its operators, built.
#[derive(Clone, Debug)]
pub struct CustomModel {
    name: String,
    dim: usize,
    h_drift: SparseOp,
    h_control: SparseOp,
    more_controls: Vec<SparseOp>,
    channels: Vec<Channel>,
    dissipators: Vec<SparseOp>,
    observables: Vec<(String, SparseOp)>,
    energy_control: Option<f64>,
    qubit: bool,
}

impl CustomModel {
    /// Validates `spec` and builds its operators.
    pub fn new(spec: &CustomSpec) -> Result<Self> {
        check_name("model", &spec.name)?;
        let dim = spec.dim;
        if !(1..=MAX_CUSTOM_DIM).contains(&dim) {
            return Err(invalid(format!(
                "dimension {dim} outside 1..={MAX_CUSTOM_DIM}"
            )));
        }
        let h_drift = spec.h_drift.to_op(dim, "the drift Hamiltonian")?;
        check_hermitian(&h_drift, "the drift Hamiltonian")?;
        let h_control = spec.h_control.to_op(dim, "the control Hamiltonian")?;
        check_hermitian(&h_control, "the control Hamiltonian")?;
        if spec.more_controls.len() >= crate::MAX_CONTROLS {
            return Err(invalid(format!(
                "{} control Hamiltonians (at most {})",
                spec.more_controls.len() + 1,
                crate::MAX_CONTROLS
            )));
        }
        let more_controls = spec
            .more_controls
            .iter()
            .enumerate()
            .map(|(k, h)| {
                let what = format!("control Hamiltonian {}", k + 2);
                let op = h.to_op(dim, &what)?;
                check_hermitian(&op, &what)?;
                Ok(op)
            })
            .collect::<Result<Vec<_>>>()?;
        if spec.channels.is_empty() || spec.channels.len() > MAX_CHANNELS {
            return Err(invalid(format!(
                "{} measured channels (1 to {MAX_CHANNELS})",
                spec.channels.len()
            )));
        }
        let channels = spec
            .channels
            .iter()
            .enumerate()
            .map(|(j, ch)| {
                check_eta(ch.eta)?;
                Ok(Channel {
                    op: ch.op.to_op(dim, &format!("channel {j}"))?,
                    eta: ch.eta,
                })
            })
            .collect::<Result<Vec<_>>>()?;
        if spec.dissipators.len() > MAX_CHANNELS {
            return Err(invalid(format!(
                "{} dissipators (at most {MAX_CHANNELS})",
                spec.dissipators.len()
            )));
        }
        let dissipators = spec
            .dissipators
            .iter()
            .enumerate()
            .map(|(j, d)| d.to_op(dim, &format!("dissipator {j}")))
            .collect::<Result<Vec<_>>>()?;
        if spec.observables.len() < 3 || spec.observables.len() > MAX_OBSERVABLES {
            return Err(invalid(format!(
                "{} observables (3 to {MAX_OBSERVABLES}: the first three are reported as the Bloch vector)",
                spec.observables.len()
            )));
        }
        let mut observables = Vec::with_capacity(spec.observables.len());
        for o in &spec.observables {
            check_name("observable", &o.name)?;
            if observables
                .iter()
                .any(|(n, _): &(String, SparseOp)| *n == o.name)
            {
                return Err(invalid(format!("observable {:?} named twice", o.name)));
            }
            let what = format!("observable {}", o.name);
            let op = o.op.to_op(dim, &what)?;
            check_hermitian(&op, &what)?;
            observables.push((o.name.clone(), op));
        }
        if let Some(l) = spec.energy_control
            && !l.is_finite()
        {
            return Err(invalid(format!("energy control {l} is not finite")));
        }
        if spec.qubit && (!dim.is_multiple_of(2) || dim < 2) {
            return Err(invalid(format!(
                "a model whose first factor is a qubit has an even dimension, not {dim}"
            )));
        }
        Ok(Self {
            name: spec.name.clone(),
            dim,
            h_drift,
            h_control,
            more_controls,
            channels,
            dissipators,
            observables,
            energy_control: spec.energy_control,
            qubit: spec.qubit,
        })
    }

    /// The data form of `model`'s operators, named `name`: the same model, as a spec.
    pub fn spec_of(model: &dyn Model, name: &str) -> CustomSpec {
        CustomSpec {
            name: name.to_string(),
            dim: model.dim(),
            h_drift: OpData::from_op(model.h_drift()),
            h_control: OpData::from_op(model.h_control()),
            more_controls: model.more_controls().iter().map(OpData::from_op).collect(),
            channels: model
                .channels()
                .iter()
                .map(|ch| ChannelData {
                    op: OpData::from_op(&ch.op),
                    eta: ch.eta,
                })
                .collect(),
            dissipators: model.dissipators().iter().map(OpData::from_op).collect(),
            observables: model
                .observables()
                .iter()
                .map(|(n, o)| ObservableData {
                    name: n.clone(),
                    op: OpData::from_op(o),
                })
                .collect(),
            energy_control: model.energy_control(),
            qubit: model.has_qubit(),
        }
    }
}

impl Model for CustomModel {
    fn name(&self) -> &str {
        &self.name
    }
    fn dim(&self) -> usize {
        self.dim
    }
    fn h_drift(&self) -> &SparseOp {
        &self.h_drift
    }
    fn h_control(&self) -> &SparseOp {
        &self.h_control
    }
    fn more_controls(&self) -> &[SparseOp] {
        &self.more_controls
    }
    fn channels(&self) -> &[Channel] {
        &self.channels
    }
    fn dissipators(&self) -> &[SparseOp] {
        &self.dissipators
    }
    fn observables(&self) -> &[(String, SparseOp)] {
        &self.observables
    }
    fn energy_control(&self) -> Option<f64> {
        self.energy_control
    }
    fn has_qubit(&self) -> bool {
        self.qubit
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::models::{Qubit, QubitParams};

    #[test]
    fn a_builtin_model_as_data_is_the_same_model() {
        let q = Qubit::new(QubitParams {
            eps: 0.3,
            phi: 0.4,
            ..Default::default()
        })
        .unwrap();
        let spec = CustomModel::spec_of(&q, "qubit-as-data");
        let m = CustomModel::new(&spec).unwrap();
        assert_eq!(m.h_drift(), q.h_drift());
        assert_eq!(m.h_control(), q.h_control());
        assert_eq!(m.channels()[0].op, q.channels()[0].op);
        assert_eq!(m.observables()[1].1, q.observables()[1].1);
        assert!(m.has_qubit());
    }

    #[test]
    fn damaged_specs_are_refused_with_the_reason() {
        let q = Qubit::new(QubitParams::default()).unwrap();
        let good = CustomModel::spec_of(&q, "q");
        let refuse = |f: &dyn Fn(&mut CustomSpec), needle: &str| {
            let mut s = good.clone();
            f(&mut s);
            let err = s.validate().unwrap_err().to_string();
            assert!(err.contains(needle), "{err} lacks {needle:?}");
        };
        refuse(&|s| s.dim = 0, "dimension 0");
        refuse(&|s| s.dim = MAX_CUSTOM_DIM + 1, "dimension");
        refuse(&|s| s.h_control.rows[0] = 7, "outside a 2x2");
        refuse(&|s| s.h_control.re[0] = f64::NAN, "not finite");
        refuse(
            &|s| s.h_control.im.pop().map(|_| ()).unwrap_or(()),
            "as many",
        );
        refuse(&|s| s.h_control.im[0] = 0.5, "not Hermitian");
        refuse(
            &|s| {
                s.h_control = OpData {
                    rows: vec![0; 17],
                    cols: vec![0; 17],
                    re: vec![0.0; 17],
                    im: vec![0.0; 17],
                }
            },
            "at most 16",
        );
        refuse(&|s| s.channels.clear(), "0 measured channels");
        refuse(
            &|s| s.more_controls = vec![s.h_control.clone(); crate::MAX_CONTROLS],
            "control Hamiltonians (at most",
        );
        refuse(
            &|s| {
                let mut h = s.h_control.clone();
                h.im[0] = 0.5;
                s.more_controls = vec![h];
            },
            "control Hamiltonian 2 is not Hermitian",
        );
        refuse(&|s| s.channels[0].eta = 1.5, "eta");
        refuse(&|s| s.observables.truncate(2), "2 observables");
        refuse(&|s| s.observables[1].name = "sx".into(), "named twice");
        refuse(&|s| s.name = String::new(), "model name");
        refuse(
            &|s| s.energy_control = Some(f64::INFINITY),
            "energy control",
        );
        refuse(
            &|s| {
                s.dim = 3;
                s.observables
                    .iter_mut()
                    .for_each(|o| o.op = OpData::default());
                s.channels[0].op = OpData::default();
            },
            "even dimension",
        );
    }
}
