//! At eta = 1 the pure-state stepper (SSE) and the density-matrix Rouchon map fed with the same
//! record give the same state, `rho = |psi><psi|`, for every model (to 1e-10 over the whole
//! trajectory). For the qubit this also checks the fixed-size kernel against the sparse one.

use physics::models::{
    IsingChain, IsingParams, MeasurementNorm, Qubit, QubitCavity, QubitCavityParams, QubitParams,
};
use physics::{Model, Scheme, State, Stepper, WienerNoise, spectrum};

fn compare(model: &dyn Model, psi0: State, dt: f64, steps: usize) {
    let mut dm_stepper = Stepper::new(model, Scheme::Rouchon, dt).unwrap();
    let mut sse = Stepper::new(model, Scheme::Sse, dt).unwrap();
    let mut rho = psi0.clone().into_density();
    let mut psi = psi0;
    let mut noise = WienerNoise::new(17, 0, dt);
    let (mut dw, mut dr) = ([0.0], [0.0]);
    let mut worst: f64 = 0.0;
    for k in 0..steps {
        let lambda = 0.7 * (k as f64 * dt * 3.0).cos();
        noise.fill(&mut dw);
        dm_stepper.simulate(&mut rho, lambda, &dw, &mut dr).unwrap();
        sse.step(&mut psi, lambda, &dr).unwrap();
        worst = worst.max((rho.to_density() - psi.to_density()).norm());
    }
    eprintln!("{}: largest |rho - |psi><psi|| = {worst:.2e}", model.name());
    assert!(
        worst < 1e-10,
        "{}: SSE and density matrix differ by {worst}",
        model.name()
    );
}

#[test]
fn sse_matches_density_matrix_at_unit_efficiency() {
    let q = Qubit::new(QubitParams {
        eta: 1.0,
        eps: 0.4,
        ..Default::default()
    })
    .unwrap();
    compare(
        &q,
        State::pure_from_bloch([0.6, 0.0, 0.8]).unwrap(),
        0.01,
        1000,
    );
    let m = QubitCavity::new(QubitCavityParams {
        eta: 1.0,
        kappa: 0.5,
        d: 5,
        ..Default::default()
    })
    .unwrap();
    compare(
        &m,
        State::pure_from_bloch([0.0, 1.0, 0.0])
            .unwrap()
            .tensor(&State::basis(5, 0).unwrap()),
        0.01,
        1000,
    );
    let chain = IsingChain::new(IsingParams {
        n: 4,
        norm: MeasurementNorm::Mean,
        ..Default::default()
    })
    .unwrap();
    let g = spectrum::ground_state(&chain, chain.params().lambda_0)
        .unwrap()
        .ground_state;
    compare(&chain, State::Pure(g), 1e-4, 1500);
}

#[test]
fn sse_refuses_inefficient_detection_and_density_matrices() {
    let q = Qubit::new(QubitParams {
        eta: 0.7,
        ..Default::default()
    })
    .unwrap();
    assert!(Stepper::new(&q, Scheme::Sse, 0.01).is_err());
    let q1 = Qubit::new(QubitParams {
        eta: 1.0,
        ..Default::default()
    })
    .unwrap();
    let mut sse = Stepper::new(&q1, Scheme::Sse, 0.01).unwrap();
    let mut rho = State::maximally_mixed(2);
    assert!(sse.step(&mut rho, 0.0, &[0.0]).is_err());
    let mut rouchon = Stepper::new(&q1, Scheme::Rouchon, 0.01).unwrap();
    let mut psi = State::basis(2, 0).unwrap();
    assert!(rouchon.step(&mut psi, 0.0, &[0.0]).is_err());
    assert!(Stepper::new(&q1, Scheme::Rouchon, 0.0).is_err());
    assert!(Stepper::new(&q1, Scheme::Rouchon, f64::NAN).is_err());
}
