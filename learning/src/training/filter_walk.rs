//! The filter along a stored trajectory, shared by the losses that score every bin's control
//! from the state the network decides in ([`super::fidelity_loss`], [`super::regret_loss`],
//! [`super::rotation_loss`]).

use crate::data::dataset::Dataset;
use crate::error::{LearningError, Result};
use physics::models::{Model, ModelSpec, QubitParams};
use physics::{Filter, Keep, Scheme, State, partial_trace};

/// The bare qubit the filter of `data` assumes (its efficiency, bias and decay rate).
pub fn qubit_model(data: &Dataset) -> Result<Box<dyn Model>> {
    let cfg = &data.config;
    if cfg.cavity.is_some() {
        return Err(LearningError::Config(
            "this loss follows the bare qubit's filter; the data are of the qubit and a cavity"
                .into(),
        ));
    }
    Ok(ModelSpec::Qubit(QubitParams {
        eps: cfg.eps,
        kappa: cfg.kappa,
        eta: cfg.eta,
        ..QubitParams::default()
    })
    .build()?)
}

/// The model the data were generated on, for the filters of the built-in qubit and of the
/// qubit and a cavity mode (a model file's data are refused: its control need not be the
/// qubit's `sx / 2`).
pub fn data_model(data: &Dataset) -> Result<Box<dyn Model>> {
    if data.config.custom.is_some() {
        return Err(LearningError::Config(
            "this loss follows the built-in qubit's or qubit-cavity's filter; the data are of a model file"
                .into(),
        ));
    }
    Ok(data.config.model().build()?)
}

/// The reduced qubit's Bloch vector of `state`: the qubit's own on the bare qubit, the first
/// factor's (the mode traced out) on the qubit and a cavity mode.
pub fn reduced_bloch(state: &State) -> Result<[f64; 3]> {
    let d = state.dim();
    if d == 2 {
        return Ok(state.bloch_vector()?);
    }
    let rho = partial_trace(&state.to_density(), 2, d / 2, Keep::First)?;
    Ok(State::Density(rho).bloch_vector()?)
}

/// The initial state of the stored features ([`crate::data::dataset::rho_features`]): `Re rho`
/// row-major then `Im rho`, as a Bloch vector shortened to the unit ball (f32 rounding).
pub fn state_of_features(f: &[f32]) -> Result<State> {
    let mut r = [
        2.0 * f[1] as f64,
        -2.0 * f[5] as f64,
        f[0] as f64 - f[3] as f64,
    ];
    let len = (r[0] * r[0] + r[1] * r[1] + r[2] * r[2]).sqrt();
    if len > 1.0 {
        r.iter_mut().for_each(|v| *v /= len);
    }
    Ok(State::from_bloch(r)?)
}

/// Runs the filter of `model` (Rouchon, the data's step) along trajectory `i` of `data`: from
/// the stored initial state (the qubit's, with the rest of the system as the data's episodes
/// start it, [`crate::data::dataset::DatasetConfig::with_the_rest`]), with the controls applied
/// (0 over interval 0) and the stored record, calling `visit(t, rho_{t+1})` after the record of
/// interval `t`, the state control `t` is decided in.
pub fn walk(
    data: &Dataset,
    model: &dyn Model,
    i: usize,
    mut visit: impl FnMut(usize, &State) -> Result<()>,
) -> Result<()> {
    if i >= data.len() {
        return Err(LearningError::Config(format!(
            "trajectory {i} out of range ({} in the dataset)",
            data.len()
        )));
    }
    if data.channels() != 1 || data.controls() != 1 {
        return Err(LearningError::Config(
            "the filter walk follows data of one record channel and one control".into(),
        ));
    }
    let t_len = data.steps;
    let rho0 = data
        .config
        .with_the_rest(state_of_features(&data.rho0[8 * i..8 * i + 8])?)?;
    let mut filter = Filter::new(model, Scheme::Rouchon, data.config.dt, rho0)?;
    for t in 0..t_len {
        let applied = if t == 0 {
            0.0
        } else {
            data.applied[i * t_len + t - 1] as f64
        };
        filter.update(&[applied], &[data.dr[i * t_len + t] as f64])?;
        visit(t, filter.state())?;
    }
    Ok(())
}
