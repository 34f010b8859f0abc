//! At a large time step the Rouchon-Ralph map keeps rho a state (positive, unit trace) by
//! construction, while Euler-Maruyama loses positivity on some trajectories.

use physics::models::{Qubit, QubitCavity, QubitCavityParams, QubitParams};
use physics::{Model, Scheme, State, Stepper, WienerNoise};

/// Smallest eigenvalue seen over `traj` trajectories of `steps` steps, and the largest trace error.
fn extremes(
    model: &dyn Model,
    scheme: Scheme,
    init: &State,
    dt: f64,
    steps: usize,
    traj: usize,
) -> (f64, f64) {
    let mut stepper = Stepper::new(model, scheme, dt).unwrap();
    let (mut min_eig, mut trace_err) = (f64::INFINITY, 0.0f64);
    let mut dw = [0.0];
    let mut dr = [0.0];
    for k in 0..traj {
        let mut noise = WienerNoise::new(5, k as u64, dt);
        let mut s = init.clone();
        for _ in 0..steps {
            noise.fill(&mut dw);
            stepper.simulate(&mut s, 1.0, &dw, &mut dr).unwrap();
            min_eig = min_eig.min(s.min_eigenvalue());
            trace_err = trace_err.max((s.trace() - 1.0).abs());
        }
    }
    (min_eig, trace_err)
}

#[test]
fn rouchon_stays_positive_where_euler_does_not() {
    let dt = 0.2;
    let q = Qubit::new(QubitParams {
        kappa: 1.0,
        eta: 1.0,
        ..Default::default()
    })
    .unwrap();
    let init = State::from_bloch([0.0, 0.0, -1.0]).unwrap();
    let (euler_min, _) = extremes(&q, Scheme::Euler, &init, dt, 50, 20);
    let (rouchon_min, rouchon_tr) = extremes(&q, Scheme::Rouchon, &init, dt, 50, 20);
    eprintln!("qubit dt = {dt}: min eigenvalue euler {euler_min:.3e}, rouchon {rouchon_min:.3e}");
    assert!(
        euler_min < -0.05,
        "Euler unexpectedly stayed positive ({euler_min})"
    );
    assert!(
        rouchon_min > -1e-12,
        "Rouchon lost positivity ({rouchon_min})"
    );
    // Rouchon normalises every step (Euler's trace is checked where it stays bounded, in the
    // Lindblad tests: once it has lost positivity its entries grow without bound).
    assert!(rouchon_tr < 1e-12);

    let m = QubitCavity::new(QubitCavityParams {
        kappa: 2.0,
        eta: 0.7,
        d: 4,
        ..Default::default()
    })
    .unwrap();
    let init = State::from_bloch([0.0, 0.0, -1.0])
        .unwrap()
        .tensor(&State::basis(4, 1).unwrap());
    let (euler_min, _) = extremes(&m, Scheme::Euler, &init, dt, 50, 20);
    let (rouchon_min, rouchon_tr) = extremes(&m, Scheme::Rouchon, &init, dt, 50, 20);
    eprintln!("cavity dt = {dt}: min eigenvalue euler {euler_min:.3e}, rouchon {rouchon_min:.3e}");
    assert!(
        euler_min < -0.05,
        "Euler unexpectedly stayed positive ({euler_min})"
    );
    assert!(
        rouchon_min > -1e-12 && rouchon_tr < 1e-12,
        "Rouchon lost positivity ({rouchon_min})"
    );
}
