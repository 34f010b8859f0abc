//! The quantum filter, driven by the record alone, reproduces the true conditional state when
//! it knows the model and the initial state, and forgets a wrong initial state.

mod common;

use common::dist;
use physics::models::{Qubit, QubitCavity, QubitCavityParams, QubitParams};
use physics::{Filter, Lindblad, Model, Scheme, State, Stepper, WienerNoise};

/// Runs truth and filter side by side; returns the final distances (filter, unconditioned
/// Lindblad mean) to the true state.
fn track(
    model: &dyn Model,
    scheme: Scheme,
    truth0: &State,
    filter0: &State,
    dt: f64,
    steps: usize,
    seed: u64,
) -> (f64, f64) {
    let mut sim = Stepper::new(model, scheme, dt).unwrap();
    let mut filter = Filter::new(model, scheme, dt, filter0.clone()).unwrap();
    let mut truth = truth0.clone();
    let mut noise = WienerNoise::new(seed, 0, dt);
    let (mut dw, mut dr) = ([0.0], [0.0]);
    let lambda = |k: usize| 1.5 * ((k as f64) * dt).sin();
    let l = Lindblad::new(model);
    let mut mean = truth0.to_density();
    for k in 0..steps {
        noise.fill(&mut dw);
        sim.simulate(&mut truth, lambda(k), &dw, &mut dr).unwrap();
        filter.update(&[lambda(k)], &dr).unwrap();
        mean = l.evolve(&mean, lambda(k), dt, 1);
    }
    let t = truth.to_density();
    (dist(&filter.state().to_density(), &t), dist(&mean, &t))
}

#[test]
fn filter_with_correct_model_equals_truth() {
    let q = Qubit::new(QubitParams::default()).unwrap();
    let init = State::from_bloch([0.3, 0.4, 0.5]).unwrap();
    for scheme in [Scheme::Rouchon, Scheme::Euler] {
        let (d, _) = track(&q, scheme, &init, &init, 0.01, 500, 3);
        assert!(
            d < 1e-12,
            "qubit {scheme:?}: filter differs from truth by {d}"
        );
    }
    let m = QubitCavity::new(QubitCavityParams::default()).unwrap();
    let init = State::from_bloch([0.6, 0.0, 0.8])
        .unwrap()
        .tensor(&State::basis(6, 0).unwrap());
    let (d, _) = track(&m, Scheme::Rouchon, &init, &init, 0.01, 300, 4);
    assert!(d < 1e-12, "cavity: filter differs from truth by {d}");
}

#[test]
fn filter_from_a_wrong_initial_state_converges_and_beats_the_unconditioned_mean() {
    // Truth starts pure, the filter maximally mixed. After t = 12 / kappa the filter's mean
    // distance to the truth over 40 records is below 1e-2, and far below that of the
    // unconditioned (Lindblad) state, which knows the initial state but not the record.
    let q = Qubit::new(QubitParams {
        eta: 0.7,
        kappa: 1.0,
        ..Default::default()
    })
    .unwrap();
    let truth0 = State::from_bloch([0.0, 0.6, -0.8]).unwrap();
    let wrong = State::maximally_mixed(2);
    let (mut filt, mut unc) = (0.0, 0.0);
    for seed in 0..40 {
        let (f, u) = track(&q, Scheme::Rouchon, &truth0, &wrong, 0.01, 1200, seed);
        filt += f / 40.0;
        unc += u / 40.0;
    }
    eprintln!("mean distance to truth: filter {filt:.2e}, unconditioned {unc:.2e}");
    assert!(filt < 1e-2, "filter did not converge: {filt}");
    assert!(
        filt < 0.1 * unc,
        "filter {filt} is no better than the unconditioned mean {unc}"
    );
}

#[test]
fn filter_rejects_states_of_the_wrong_dimension() {
    let q = Qubit::new(QubitParams::default()).unwrap();
    assert!(Filter::new(&q, Scheme::Rouchon, 0.01, State::maximally_mixed(3)).is_err());
    let mut f = Filter::new(&q, Scheme::Rouchon, 0.01, State::maximally_mixed(2)).unwrap();
    assert!(f.update(&[0.0], &[0.1, 0.2]).is_err());
    assert!(f.update(&[0.0, 1.0], &[0.1]).is_err());
}

/// Through a detector of finite bandwidth (the spec's), the simulator publishes the low-passed
/// record; a filter that reads through the same detector recovers the record and equals the
/// truth to rounding, while one that takes the published values for the record drifts away.
#[test]
fn a_filter_reading_through_the_detector_undoes_its_bandwidth() {
    let spec = physics::EpisodeSpec {
        detector_bandwidth: 5.0,
        more_controls: Vec::new(),
        target_follows_drift: false,
        steps: 100,
        ..physics::presets::FIG2.spec()
    };
    let model = spec.model.build().unwrap();
    let mut sim = physics::Simulator::new(spec.clone()).unwrap();
    let initial = spec.initial.to_state().unwrap();
    let mut knows = Filter::new(model.as_ref(), spec.scheme, spec.dt, initial.clone())
        .unwrap()
        .reading_through(&spec);
    let mut naive = Filter::new(model.as_ref(), spec.scheme, spec.dt, initial).unwrap();
    let (mut d_knows, mut d_naive): (f64, f64) = (0.0, 0.0);
    for k in 0..spec.steps {
        let lambda = 3.0 * (0.3 * k as f64).sin();
        let y = sim.advance(lambda).unwrap().unwrap().to_vec();
        knows.update(&[lambda], &y).unwrap();
        naive.update(&[lambda], &y).unwrap();
        let t = sim.state().to_density();
        d_knows = d_knows.max(dist(&knows.state().to_density(), &t));
        d_naive = d_naive.max(dist(&naive.state().to_density(), &t));
    }
    assert!(
        d_knows < 1e-10,
        "the detector-aware filter is {d_knows} off"
    );
    assert!(d_naive > 0.05, "the naive filter is at most {d_naive} off");
    // Restarting the filter restarts its detector.
    knows.reset(spec.initial.to_state().unwrap()).unwrap();
    let mut sim = physics::Simulator::new(spec.clone()).unwrap();
    for k in 0..spec.steps {
        let lambda = 3.0 * (0.3 * k as f64).sin();
        let y = sim.advance(lambda).unwrap().unwrap().to_vec();
        knows.update(&[lambda], &y).unwrap();
    }
    assert!(dist(&knows.state().to_density(), &sim.state().to_density()) < 1e-10);
}
