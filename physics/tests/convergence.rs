//! Strong convergence order of both density-matrix schemes on one refined Brownian path.
//!
//! For each of 64 paths, the Wiener increments at the finest step `2^-13` are summed pairwise to
//! give the same path at coarser steps; each scheme's final state at `T = 1` is compared with a
//! Rouchon reference on the finest grid. The slope of `log E|rho_dt - rho_ref|` against `log dt`
//! is the strong order: 1/2 for Euler-Maruyama (multiplicative noise), 1 for the Rouchon-Ralph
//! map (its `c^2 (dy^2 - dt)` term is the Milstein correction). At these step sizes Euler's
//! order-1 drift error still adds to its order-1/2 noise error, so its fitted slope sits between
//! 1/2 and 1 (measured 0.61 for the qubit, 0.67 for the cavity). Bounds: Euler in [0.4, 0.75],
//! Rouchon in [0.85, 1.2] (measured 1.00, 1.02): disjoint, so each scheme's order is told apart.

mod common;

use common::{dist, strong_order_slope};
use physics::models::{Qubit, QubitCavity, QubitCavityParams, QubitParams};
use physics::{Model, Scheme, State, Stepper, WienerNoise};

const FINE_LEVEL: u32 = 13;
const PATHS: usize = 64;

fn final_state(
    model: &dyn Model,
    scheme: Scheme,
    init: &State,
    lambda: f64,
    fine_dw: &[f64],
    level: u32,
) -> State {
    let factor = 1usize << (FINE_LEVEL - level);
    let dt = 1.0 / (1u64 << level) as f64;
    let mut stepper = Stepper::new(model, scheme, dt).unwrap();
    let mut s = init.clone();
    let mut dr = [0.0];
    for chunk in fine_dw.chunks(factor) {
        let dw = [chunk.iter().sum::<f64>()];
        stepper.simulate(&mut s, lambda, &dw, &mut dr).unwrap();
    }
    s
}

/// Least-squares slope of log(err) against log(dt) over the coarse levels.
fn strong_order(
    model: &dyn Model,
    scheme: Scheme,
    init: &State,
    lambda: f64,
    levels: &[u32],
) -> f64 {
    let fine_dt = 1.0 / (1u64 << FINE_LEVEL) as f64;
    let mut err = vec![0.0; levels.len()];
    for p in 0..PATHS {
        let mut noise = WienerNoise::new(99, p as u64, fine_dt);
        let mut fine = vec![0.0; 1 << FINE_LEVEL];
        noise.fill(&mut fine);
        let reference =
            final_state(model, Scheme::Rouchon, init, lambda, &fine, FINE_LEVEL).to_density();
        for (e, &level) in err.iter_mut().zip(levels) {
            *e += dist(
                &final_state(model, scheme, init, lambda, &fine, level).to_density(),
                &reference,
            ) / PATHS as f64;
        }
    }
    eprintln!("{} {scheme:?}: mean errors {err:?}", model.name());
    strong_order_slope(levels, &err)
}

#[test]
fn qubit_strong_orders() {
    let q = Qubit::new(QubitParams {
        eps: 0.5,
        kappa: 1.0,
        eta: 0.7,
        phi: 0.0,
    })
    .unwrap();
    let init = State::from_bloch([0.0, 0.6, -0.8]).unwrap();
    let euler = strong_order(&q, Scheme::Euler, &init, 1.0, &[5, 6, 7, 8, 9]);
    let rouchon = strong_order(&q, Scheme::Rouchon, &init, 1.0, &[5, 6, 7, 8, 9]);
    eprintln!("qubit strong orders: euler {euler:.3}, rouchon {rouchon:.3}");
    assert!((0.4..=0.75).contains(&euler), "Euler strong order {euler}");
    assert!(
        (0.85..=1.2).contains(&rouchon),
        "Rouchon strong order {rouchon}"
    );
}

#[test]
fn cavity_strong_orders() {
    let m = QubitCavity::new(QubitCavityParams {
        kappa: 1.0,
        eta: 0.7,
        d: 4,
        ..Default::default()
    })
    .unwrap();
    let init = State::from_bloch([0.6, 0.0, 0.8])
        .unwrap()
        .tensor(&State::basis(4, 0).unwrap());
    let euler = strong_order(&m, Scheme::Euler, &init, 0.5, &[5, 6, 7, 8, 9]);
    let rouchon = strong_order(&m, Scheme::Rouchon, &init, 0.5, &[5, 6, 7, 8, 9]);
    eprintln!("cavity strong orders: euler {euler:.3}, rouchon {rouchon:.3}");
    assert!((0.4..=0.75).contains(&euler), "Euler strong order {euler}");
    assert!(
        (0.85..=1.2).contains(&rouchon),
        "Rouchon strong order {rouchon}"
    );
}
