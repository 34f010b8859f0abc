//! The ensemble mean of the conditional state over open-loop trajectories obeys the Lindblad
//! equation: checked for every model at eta = 1 and eta = 0.7 (which catches a missing
//! `(1 - eta)` term of the Rouchon map) against an independent dense RK4 integration.
//!
//! Statistical bound: every real and imaginary part of every element at four checkpoints lies
//! within 5 standard errors of the mean (about 1e-3 of such deviations occur by chance over the
//! few hundred compared numbers) plus the scheme's weak discretisation error, allowed as
//! `bias` = 2 dt (weak order 1; measured deviations are well inside it).

mod common;

use common::assert_ensemble_matches_lindblad;
use physics::models::{
    IsingChain, IsingParams, MeasurementNorm, Qubit, QubitCavity, QubitCavityParams, QubitParams,
};
use physics::{Model, Scheme, State, spectrum};

fn qubit(eta: f64, phi: f64) -> Qubit {
    Qubit::new(QubitParams {
        eps: 0.5,
        kappa: 1.0,
        eta,
        phi,
    })
    .unwrap()
}

fn paper_initial_state() -> State {
    // sqrt(7/12)|0> + sqrt(5/12)|1>: Bloch (2 sqrt(35)/12, 0, 1/6).
    let x = 2.0 * (35.0f64).sqrt() / 12.0;
    State::from_bloch([x, 0.0, 1.0 / 6.0]).unwrap()
}

#[test]
fn qubit_rouchon_mean_is_lindblad() {
    for eta in [1.0, 0.7] {
        let worst = assert_ensemble_matches_lindblad(
            &qubit(eta, 0.0),
            Scheme::Rouchon,
            &paper_initial_state(),
            &[1.3],
            0.005,
            400,
            4000,
            4,
            5.0,
            2.0 * 0.005,
        );
        eprintln!("qubit rouchon eta={eta}: largest deviation {worst:.2} of its bound");
    }
}

#[test]
fn qubit_euler_mean_is_lindblad() {
    for eta in [1.0, 0.7] {
        let worst = assert_ensemble_matches_lindblad(
            &qubit(eta, 0.0),
            Scheme::Euler,
            &paper_initial_state(),
            &[1.3],
            0.005,
            400,
            4000,
            4,
            5.0,
            2.0 * 0.005,
        );
        eprintln!("qubit euler eta={eta}: largest deviation {worst:.2} of its bound");
    }
}

#[test]
fn qubit_mean_does_not_depend_on_the_local_oscillator_phase() {
    let worst = assert_ensemble_matches_lindblad(
        &qubit(0.7, std::f64::consts::FRAC_PI_2),
        Scheme::Rouchon,
        &paper_initial_state(),
        &[1.3],
        0.005,
        400,
        4000,
        4,
        5.0,
        2.0 * 0.005,
    );
    eprintln!("qubit rouchon phi=pi/2: largest deviation {worst:.2} of its bound");
}

#[test]
fn qubit_cavity_mean_is_lindblad() {
    for eta in [1.0, 0.7] {
        let m = QubitCavity::new(QubitCavityParams {
            eta,
            kappa: 1.0,
            d: 6,
            ..Default::default()
        })
        .unwrap();
        let init = State::from_bloch([0.6, 0.0, 0.8])
            .unwrap()
            .tensor(&State::basis(6, 0).unwrap());
        for scheme in [Scheme::Rouchon, Scheme::Euler] {
            let worst = assert_ensemble_matches_lindblad(
                &m,
                scheme,
                &init,
                &[0.8],
                0.005,
                400,
                1500,
                4,
                5.0,
                2.0 * 0.005,
            );
            eprintln!(
                "qubit-cavity {scheme:?} eta={eta}: largest deviation {worst:.2} of its bound"
            );
        }
    }
}

fn small_chain(eta: f64) -> IsingChain {
    IsingChain::new(IsingParams {
        n: 3,
        g: 1.0,
        h: 0.5,
        kappa: 0.6,
        eta,
        norm: MeasurementNorm::PerSpin,
        lambda_0: -0.2,
        lambda_t: 1.0,
        ..Default::default()
    })
    .unwrap()
}

#[test]
fn ising_density_matrix_mean_is_lindblad() {
    for eta in [1.0, 0.7] {
        let m = small_chain(eta);
        let init = State::Pure(
            spectrum::ground_state(&m, m.params().lambda_0)
                .unwrap()
                .ground_state,
        )
        .into_density();
        let worst = assert_ensemble_matches_lindblad(
            &m,
            Scheme::Rouchon,
            &init,
            &[0.4],
            0.005,
            400,
            1500,
            4,
            5.0,
            2.0 * 0.005,
        );
        eprintln!("ising rouchon eta={eta}: largest deviation {worst:.2} of its bound");
    }
}

#[test]
fn ising_sse_mean_is_lindblad() {
    let m = small_chain(1.0);
    let init = State::Pure(
        spectrum::ground_state(&m, m.params().lambda_0)
            .unwrap()
            .ground_state,
    );
    assert_eq!(init.dim(), m.dim());
    let worst = assert_ensemble_matches_lindblad(
        &m,
        Scheme::Sse,
        &init,
        &[0.4],
        0.005,
        400,
        1500,
        4,
        5.0,
        2.0 * 0.005,
    );
    eprintln!("ising sse: largest deviation {worst:.2} of its bound");
}
