//! The split SSE scheme (`sse-split`) against independent results: the exact unitary (dense
//! eigendecomposition) when nothing is measured, the exact measurement map when nothing
//! rotates, the ensemble mean against Lindblad, and its strong error against a fine reference
//! on one record, below the first-order Kraus map's at an eighth of its steps.

mod common;

use nalgebra::{DMatrix, DVector};
use num_complex::Complex64;
use physics::models::{IsingChain, IsingParams, MeasurementNorm, Qubit, QubitParams};
use physics::{Model, Scheme, State, Stepper, spectrum};

type C = Complex64;

fn chain(n: usize, g: f64, h: f64, kappa: f64) -> IsingChain {
    IsingChain::new(IsingParams {
        n,
        g,
        h,
        kappa,
        ..Default::default()
    })
    .unwrap()
}

fn ground(m: &IsingChain) -> State {
    State::Pure(
        spectrum::ground_state(m, m.params().lambda_0)
            .unwrap()
            .ground_state,
    )
}

fn vector(s: &State) -> &DVector<C> {
    match s {
        State::Pure(v) => v,
        State::Density(_) => panic!("a state vector"),
    }
}

fn infidelity(a: &State, b: &State) -> f64 {
    1.0 - vector(a).dotc(vector(b)).norm_sqr()
}

#[test]
fn without_measurement_it_is_the_exact_unitary() {
    // kappa = 0: exp(-i H T) psi from the dense eigendecomposition of H, whatever the step
    // (here ||H||_1 dt up to about 4, so several substeps per step).
    let m = chain(4, 6.07, 7.2, 0.0);
    let (lambda, t) = (3.0, 0.9);
    let init = ground(&m);
    let h = m.hamiltonian(lambda).to_dense();
    let eig = nalgebra::SymmetricEigen::new(h);
    let phases = DMatrix::from_diagonal(&eig.eigenvalues.map(|e| C::new(0.0, -e * t).exp()));
    let u = &eig.eigenvectors * phases * eig.eigenvectors.adjoint();
    let exact = State::Pure(u * vector(&init));
    for steps in [4, 16, 64] {
        let mut st = Stepper::new(&m, Scheme::SseSplit, t / steps as f64).unwrap();
        let mut s = init.clone();
        for _ in 0..steps {
            st.step(&mut s, lambda, &[0.0]).unwrap();
        }
        let err = infidelity(&s, &exact);
        assert!(err.abs() < 1e-12, "{steps} steps: infidelity {err:e}");
    }
}

#[test]
fn without_rotation_it_is_the_exact_measurement_map() {
    // g = h = lambda = 0: the record R = sum dr acts as exp(c R - c^2 T) on the amplitudes,
    // exactly, for any split of R into steps.
    let m = chain(3, 0.0, 0.0, 0.7);
    let init = State::Pure(DVector::from_element(8, C::new(8f64.sqrt().recip(), 0.0)));
    let t = 0.5;
    let c = m.channels()[0].op.to_dense();
    let record = [0.31, -0.12, 0.05, 0.4, -0.22, 0.08, 0.0, 0.17];
    let total: f64 = record.iter().sum();
    let want = State::Pure({
        let mut v = vector(&init).clone();
        for (i, z) in v.iter_mut().enumerate() {
            let ci = c[(i, i)];
            *z *= (ci * total - ci * ci * t).exp();
        }
        let n = v.norm();
        v / C::new(n, 0.0)
    });
    let mut st = Stepper::new(&m, Scheme::SseSplit, t / record.len() as f64).unwrap();
    let mut s = init;
    for r in record {
        st.step(&mut s, 0.0, &[r]).unwrap();
    }
    let err = infidelity(&s, &want);
    assert!(err.abs() < 1e-14, "infidelity {err:e}");
}

#[test]
fn its_ensemble_mean_is_lindblad() {
    let m = IsingChain::new(IsingParams {
        n: 3,
        g: 1.0,
        h: 0.5,
        kappa: 0.6,
        norm: MeasurementNorm::PerSpin,
        lambda_0: -0.2,
        lambda_t: 1.0,
        ..Default::default()
    })
    .unwrap();
    let init = ground(&m);
    let worst = common::assert_ensemble_matches_lindblad(
        &m,
        Scheme::SseSplit,
        &init,
        &[0.4],
        0.005,
        400,
        1500,
        4,
        5.0,
        2.0 * 0.005,
    );
    eprintln!("ising sse-split: largest deviation {worst:.2} of its bound");
}

#[test]
fn an_eighth_of_the_steps_beats_the_first_order_map() {
    // The paper's chain (N = 4, collective measurement, lambda_T held over T): the first-order
    // map at 2048 steps against the split scheme at 128, 256 and 512 on the same records; the
    // split scheme at an eighth of the steps has less than half the error, and its error falls
    // with the step (measured 5.3e-3 for the map; 5.4e-3, 1.1e-3, 5.2e-4 for the split).
    let m = IsingChain::new(IsingParams::default()).unwrap();
    let runs = [
        (Scheme::Sse, 2048),
        (Scheme::SseSplit, 128),
        (Scheme::SseSplit, 256),
        (Scheme::SseSplit, 512),
    ];
    let e: Vec<f64> = physics::figures::strong_errors(&m, &runs, 15, 6)
        .unwrap()
        .into_iter()
        .map(|(err, _)| err)
        .collect();
    eprintln!(
        "infidelities: sse 2048 {:.2e}, split 128 {:.2e}, 256 {:.2e}, 512 {:.2e}",
        e[0], e[1], e[2], e[3]
    );
    assert!(
        e[2] < 0.5 * e[0],
        "split at 256 steps {:e} vs sse at 2048 {:e}",
        e[2],
        e[0]
    );
    assert!(
        e[1] > e[2] && e[2] > e[3],
        "the split error does not fall with the step: {e:?}"
    );
}

#[test]
fn the_split_scheme_needs_diagonal_measurements_and_pure_states() {
    let q = Qubit::new(QubitParams {
        eta: 1.0,
        ..Default::default()
    })
    .unwrap();
    let e = Stepper::new(&q, Scheme::SseSplit, 0.01).unwrap_err();
    assert!(e.to_string().contains("diagonal"), "{e}");
    let lossy = IsingChain::new(IsingParams {
        eta: 0.7,
        ..Default::default()
    })
    .unwrap();
    assert!(Stepper::new(&lossy, Scheme::SseSplit, 0.01).is_err());
    let m = chain(2, 1.0, 1.0, 1.0);
    let mut st = Stepper::new(&m, Scheme::SseSplit, 0.01).unwrap();
    let mut rho = ground(&m).into_density();
    assert!(st.step(&mut rho, 0.0, &[0.0]).is_err());
    assert_eq!("sse-split".parse::<Scheme>().unwrap(), Scheme::SseSplit);
}
