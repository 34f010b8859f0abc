//! Models with several control Hamiltonians: `H = H_drift + sum_k lambda_k H_k` must be the
//! same system as the one-control model whose control Hamiltonian is that sum, under every
//! scheme, in the Lindblad equation and in its propagator; the spec's bounds of each control
//! are enforced.

use num_complex::Complex64;
use physics::episode::ControlAxis;
use physics::models::{ChannelData, CustomModel, CustomSpec, OpData, Qubit, QubitParams};
use physics::operators::{sigma_x, sigma_y, sigma_z};
use physics::{
    BadControl, EpisodeSpec, Lindblad, Model, ModelSpec, Propagator, Scheme, State, StateData,
    Stepper, TargetSpec, WienerNoise,
};
use std::sync::Arc;

fn re(x: f64) -> Complex64 {
    Complex64::new(x, 0.0)
}

/// A driven qubit with measured channels `channels` and the control Hamiltonians `controls`
/// (the first is `H_control`).
fn qubit_with(controls: &[physics::SparseOp], channels: Vec<ChannelData>) -> CustomModel {
    let q = Qubit::new(QubitParams {
        eps: 0.4,
        ..Default::default()
    })
    .unwrap();
    let mut spec: CustomSpec = CustomModel::spec_of(&q, "two-drives");
    spec.h_control = OpData::from_op(&controls[0]);
    spec.more_controls = controls[1..].iter().map(OpData::from_op).collect();
    spec.channels = channels;
    CustomModel::new(&spec).unwrap()
}

fn channel(op: physics::SparseOp, eta: f64) -> ChannelData {
    ChannelData {
        op: OpData::from_op(&op),
        eta,
    }
}

/// The drives `(a u, b u)` on `sx / 2` and `sy / 2` against the one drive `u` on
/// `(a sx + b sy) / 2`, on the same noise for `steps` steps: the largest difference of the
/// states and records.
fn sum_difference(channels: Vec<ChannelData>, scheme: Scheme, init: &State, steps: usize) -> f64 {
    let (a, b) = (0.8, -1.7);
    let hx = sigma_x().scaled(re(0.5));
    let hy = sigma_y().scaled(re(0.5));
    let two = qubit_with(&[hx.clone(), hy.clone()], channels.clone());
    let one = qubit_with(&[hx.scaled(re(a)).add_scaled(&hy, re(b))], channels);
    assert_eq!((two.controls(), one.controls()), (2, 1));
    let dt = 0.01;
    let mut s2 = Stepper::new(&two, scheme, dt).unwrap();
    let mut s1 = Stepper::general(&one, scheme, dt).unwrap();
    let n = s1.channels();
    let (mut x, mut y) = (init.clone(), init.clone());
    let mut noise = WienerNoise::new(3, 1, dt);
    let (mut dw, mut dr2, mut dr1) = (vec![0.0; n], vec![0.0; n], vec![0.0; n]);
    let mut worst: f64 = 0.0;
    for k in 0..steps {
        let u = 2.0 * (0.05 * k as f64).sin();
        noise.fill(&mut dw);
        s2.simulate_controls(&mut x, &[a * u, b * u], &dw, &mut dr2)
            .unwrap();
        s1.simulate(&mut y, u, &dw, &mut dr1).unwrap();
        let d = (x.to_density() - y.to_density()).map(|z| z.norm()).max();
        let r = dr2
            .iter()
            .zip(&dr1)
            .map(|(p, q)| (p - q).abs())
            .fold(0.0, f64::max);
        worst = worst.max(d).max(r);
    }
    worst
}

#[test]
fn several_controls_act_as_their_sum_under_every_scheme() {
    let sm = physics::operators::sigma_minus();
    let decay = || vec![channel(sm.clone(), 0.7)];
    let heterodyne = |eta: f64| {
        vec![
            channel(sm.scaled(re(0.5f64.sqrt())), eta),
            channel(sm.scaled(Complex64::new(0.0, -(0.5f64.sqrt()))), eta),
        ]
    };
    let mixed = State::from_bloch([0.3, -0.2, 0.5]).unwrap().into_density();
    let pure = State::pure_from_bloch([0.6, 0.0, 0.8]).unwrap();
    for (what, channels, scheme, init) in [
        ("rouchon, one channel", decay(), Scheme::Rouchon, &mixed),
        ("euler, one channel", decay(), Scheme::Euler, &mixed),
        (
            "rouchon, heterodyne",
            heterodyne(0.6),
            Scheme::Rouchon,
            &mixed,
        ),
        ("euler, heterodyne", heterodyne(0.6), Scheme::Euler, &mixed),
        ("sse, heterodyne", heterodyne(1.0), Scheme::Sse, &pure),
        (
            "sse-split, sz",
            vec![channel(sigma_z().scaled(re(0.5)), 1.0)],
            Scheme::SseSplit,
            &pure,
        ),
    ] {
        let d = sum_difference(channels, scheme, init, 500);
        assert!(
            d < 1e-12,
            "{what}: two drives differ from their sum by {d:e}"
        );
    }
}

#[test]
fn the_lindblad_equation_and_its_propagator_take_every_control() {
    let hx = sigma_x().scaled(re(0.5));
    let hy = sigma_y().scaled(re(0.5));
    let channels = vec![channel(physics::operators::sigma_minus(), 0.5)];
    let two = qubit_with(&[hx.clone(), hy.clone()], channels.clone());
    let one = qubit_with(&[hx.scaled(re(1.5)).add_scaled(&hy, re(-0.5))], channels);
    let rho = State::from_bloch([0.0, 0.0, 1.0]).unwrap().to_density();
    let exact = Lindblad::new(&one).evolve(&rho, 1.0, 0.7, 70);
    let two_l = Lindblad::new(&two).evolve_controls(&rho, &[1.5, -0.5], 0.7, 70);
    assert!((&exact - &two_l).norm() < 1e-13);
    let mut p = Propagator::new(Lindblad::new(&two));
    let mut r = rho.clone();
    p.evolve_controls(&mut r, &[1.5, -0.5], 0.7, 70);
    assert!((&exact - &r).norm() < 1e-12);
    // The drive about y moves the state out of the y-z plane: the second control is there.
    assert!(exact[(1, 0)].re.abs() > 0.05, "{exact}");
}

/// An episode of the two-drive qubit: control 1 in [-1, 1] from 0.5, control 2 in [0, 3]
/// from 2.
fn two_control_spec() -> EpisodeSpec {
    let hx = sigma_x().scaled(re(0.5));
    let hy = sigma_y().scaled(re(0.5));
    let model = qubit_with(
        &[hx, hy],
        vec![channel(physics::operators::sigma_minus(), 0.5)],
    );
    EpisodeSpec {
        model: ModelSpec::Custom(Arc::new(CustomModel::spec_of(&model, "two-drives"))),
        scheme: Scheme::Rouchon,
        dt: 0.01,
        steps: 10,
        seed: 0,
        episode: 0,
        initial: StateData::from_state(&State::from_bloch([0.0, 0.0, 1.0]).unwrap()),
        target: TargetSpec::Bloch([0.0, 1.0, 0.0]),
        lambda_min: -1.0,
        lambda_max: 1.0,
        initial_control: 0.5,
        delay_steps: 0,
        detector_bandwidth: 0.0,
        more_controls: vec![ControlAxis {
            min: 0.0,
            max: 3.0,
            initial: 2.0,
        }],
        target_follows_drift: false,
    }
}

#[test]
fn every_control_of_a_spec_has_its_bounds() {
    let spec = two_control_spec();
    spec.validate().unwrap();
    assert_eq!(spec.controls(), 2);
    assert_eq!(&*spec.initial_controls(), &[0.5, 2.0]);
    assert_eq!(&*spec.check_controls(&[1.0, 3.0]).unwrap(), &[1.0, 3.0]);
    for (bad, why) in [
        (&[1.0][..], BadControl::Arity),
        (&[1.0, 1.0, 1.0][..], BadControl::Arity),
        (&[0.0, -0.1][..], BadControl::OutOfBounds),
        (&[1.1, 1.0][..], BadControl::OutOfBounds),
        (&[0.0, f64::NAN][..], BadControl::NonFinite),
    ] {
        assert_eq!(spec.check_controls(bad), Err(why), "{bad:?}");
    }
    assert_eq!(spec.control_value(&[0.0]), Err(BadControl::Arity));
    assert_eq!(
        &*spec.clip_controls(physics::Controls::from_slice(&[5.0, -5.0]).unwrap()),
        &[1.0, 0.0]
    );
    // Bounds for as many extra controls as the model has, each ordered and holding its start.
    let mut missing = spec.clone();
    missing.more_controls.clear();
    assert!(missing.validate().is_err());
    let mut outside = spec.clone();
    outside.more_controls[0].initial = 4.0;
    assert!(outside.validate().is_err());
    let mut reversed = spec.clone();
    reversed.more_controls[0].min = 5.0;
    assert!(reversed.validate().is_err());
    // A simulator holds one value per control: a single value is refused, not padded.
    let mut sim = physics::Simulator::new(spec).unwrap();
    assert!(sim.advance(0.5).is_err());
    assert!(sim.advance_controls(&[0.5, 1.0]).unwrap().is_some());
}
