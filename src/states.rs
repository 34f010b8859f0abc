//! Initial states and targets named on the command line (`x,y,z` Bloch vectors or `ground`).

use crate::flags::parse_bloch;
use anyhow::{Result, bail};
use physics::ensemble::Target;
use physics::model_file::{ModelFile, StateChoice};
use physics::{Model, ModelSpec, Scheme, State, TargetSpec, spectrum};

pub use physics::presets::paper_initial_bloch;

/// The product state of `n` copies of a qubit state.
fn product(one: &State, n: usize) -> State {
    (1..n).fold(one.clone(), |acc, _| acc.tensor(one))
}

/// The initial state named by `init` for `model`, in the representation `scheme` integrates:
/// `ground` is the ground state of `H(lambda_0)` (the Ising chain's `lambda_0`, else `lambda`);
/// `x,y,z` is a qubit Bloch vector (with the cavity in vacuum; on every spin of a chain).
/// Defaults: the paper's example state for the qubit models, `ground` for the chain. Under a
/// model file, `x,y,z` puts every qubit and spin in that state and every mode in vacuum, and
/// the default is the file's `[initial]` (else `0,0,1`).
pub fn initial_state(
    spec: &ModelSpec,
    file: Option<&ModelFile>,
    model: &dyn Model,
    init: Option<&str>,
    lambda: f64,
    scheme: Scheme,
) -> Result<State> {
    if let Some(f) = file {
        let state = match init {
            Some("ground") => State::Pure(spectrum::ground_state(model, lambda)?.ground_state),
            Some(s) => f.product_state(parse_bloch(s)?)?,
            None => match &f.initial {
                Some(choice) => f.state(model, choice)?,
                None => f.product_state([0.0, 0.0, 1.0])?,
            },
        };
        return in_scheme(state, scheme);
    }
    let init = init.unwrap_or(match spec {
        ModelSpec::Ising(_) => "ground",
        _ => "",
    });
    let state = if init == "ground" {
        let l0 = match spec {
            ModelSpec::Ising(p) => p.lambda_0,
            _ => lambda,
        };
        State::Pure(spectrum::ground_state(model, l0)?.ground_state)
    } else {
        let r = if init.is_empty() {
            paper_initial_bloch()
        } else {
            parse_bloch(init)?
        };
        let qubit = State::qubit_from_bloch(r)?;
        match spec {
            ModelSpec::Qubit(_) => qubit,
            ModelSpec::QubitCavity(p) => qubit.tensor(&State::basis(p.d, 0)?),
            ModelSpec::Ising(p) => product(&qubit, p.n),
            ModelSpec::Custom(_) => bail!("a model given by its operators needs its model file"),
        }
    };
    in_scheme(state, scheme)
}

/// `state` in the representation `scheme` integrates (a mixed state refused by the
/// pure-state schemes).
fn in_scheme(state: State, scheme: Scheme) -> Result<State> {
    Ok(match (scheme, state) {
        (scheme, s @ State::Pure(_)) if scheme.pure_states() => s,
        (scheme, State::Density(_)) if scheme.pure_states() => bail!(
            "the {} scheme needs a pure initial state (a unit Bloch vector or ground)",
            scheme.name()
        ),
        (_, s) => s.into_density(),
    })
}

/// The fidelity target named by `target`: a unit Bloch vector `x,y,z` of the (reduced) qubit,
/// or `ground`, the ground state of `H(lambda_T)` (Ising chain). Defaults: `0,1,0` (the
/// paper's `(|0> + i|1>)/sqrt2`) for the qubit models, `ground` for the chain. Under a model
/// file: its `[target]` by default, `ground` the ground state of `H(lambda)` at the file's
/// target control, `x,y,z` the reduced qubit's state (or the product state of every qubit and
/// spin in it where the model has no leading qubit).
pub fn target(
    spec: &ModelSpec,
    file: Option<&ModelFile>,
    model: &dyn Model,
    target: Option<&str>,
) -> Result<Target> {
    if let Some(f) = file {
        let choice = match target {
            None => f.target.clone().ok_or_else(|| {
                anyhow::anyhow!("the model file names no [target]: give --target x,y,z or add one")
            })?,
            Some("ground") => match model.energy_control() {
                Some(l) => StateChoice::Ground(l),
                None => bail!(
                    "target ground needs the model file's target control ([target] ground = <lambda>)"
                ),
            },
            Some(s) => StateChoice::Bloch(parse_bloch(s)?),
        };
        return Ok(match f.target_spec(model, &choice)? {
            TargetSpec::Bloch(n) => Target::Bloch(n),
            t @ TargetSpec::Pure { .. } => t.to_target(),
        });
    }
    match (spec, target) {
        (ModelSpec::Ising(p), None | Some("ground")) => Ok(Target::Pure(
            spectrum::ground_state(model, p.lambda_t)?.ground_state,
        )),
        (ModelSpec::Ising(p), Some(s)) => {
            let State::Pure(one) = State::pure_from_bloch(parse_bloch(s)?)? else {
                unreachable!()
            };
            let State::Pure(v) = product(&State::Pure(one), p.n) else {
                unreachable!()
            };
            Ok(Target::Pure(v))
        }
        (_, None) => Ok(Target::Bloch([0.0, 1.0, 0.0])),
        (_, Some("ground")) => {
            bail!("target ground is for the ising chain; give a qubit Bloch vector x,y,z")
        }
        (_, Some(s)) => Ok(Target::Bloch(parse_bloch(s)?)),
    }
}
