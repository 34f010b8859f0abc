//! Model files: the shipped files of the built-in models give the built-in models'
//! trajectories (to 1e-12 over a full episode, the file's model on the general sparse kernel,
//! the built-in on its own fast kernel); models that are not built in obey the Lindblad
//! equation on average; damaged files are refused with the reason.

mod common;

use common::assert_ensemble_matches_lindblad;
use physics::model_file::{ModelFile, StateChoice, overrides};
use physics::models::{
    IsingChain, IsingParams, MeasurementNorm, Qubit, QubitCavity, QubitCavityParams, QubitParams,
};
use physics::presets::PAPER_INITIAL_BLOCH;
use physics::{Model, Scheme, State, Stepper, WienerNoise, spectrum};
use std::path::PathBuf;

fn systems(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../systems")
        .join(name)
}

fn read(name: &str, params: &[(&str, f64)]) -> ModelFile {
    ModelFile::read(&systems(name), &overrides(params)).unwrap()
}

/// Steps `file_model` on the general kernel and `builtin` on its own through `steps` intervals
/// of the same noise under the controls `lambda(k)`, and returns the largest difference of the
/// states and of the records over the episode.
fn largest_difference(
    file_model: &dyn Model,
    builtin: &dyn Model,
    scheme: Scheme,
    init: &State,
    dt: f64,
    steps: usize,
    lambda: impl Fn(usize) -> f64,
) -> f64 {
    let mut general = Stepper::general(file_model, scheme, dt).unwrap();
    let mut fast = Stepper::new(builtin, scheme, dt).unwrap();
    let n = fast.channels();
    assert_eq!(general.channels(), n);
    let (mut a, mut b) = (init.clone(), init.clone());
    let mut noise = WienerNoise::new(11, 3, dt);
    let (mut dw, mut dr_a, mut dr_b) = (vec![0.0; n], vec![0.0; n], vec![0.0; n]);
    let mut worst: f64 = 0.0;
    for k in 0..steps {
        noise.fill(&mut dw);
        general.simulate(&mut a, lambda(k), &dw, &mut dr_a).unwrap();
        fast.simulate(&mut b, lambda(k), &dw, &mut dr_b).unwrap();
        let d = (a.to_density() - b.to_density()).map(|z| z.norm()).max();
        let r = dr_a
            .iter()
            .zip(&dr_b)
            .map(|(x, y)| (x - y).abs())
            .fold(0.0, f64::max);
        worst = worst.max(d).max(r);
    }
    worst
}

#[test]
fn the_qubit_file_is_the_qubit_model() {
    for (eps, kappa, eta, phi) in [(0.0, 1.0, 0.7, 0.0), (0.3, 1.3, 0.6, 0.4)] {
        let file = read(
            "qubit.toml",
            &[("eps", eps), ("kappa", kappa), ("eta", eta), ("phi", phi)],
        );
        let builtin = Qubit::new(QubitParams {
            eps,
            kappa,
            eta,
            phi,
        })
        .unwrap();
        let model = file.model().unwrap();
        assert!(model.has_qubit());
        assert_eq!(file.initial, Some(StateChoice::Bloch(PAPER_INITIAL_BLOCH)));
        assert_eq!(file.target, Some(StateChoice::Bloch([0.0, 1.0, 0.0])));
        assert_eq!(
            (
                file.dt,
                file.steps,
                file.controls[0].min,
                file.controls[0].max
            ),
            (Some(0.03), Some(100), -4.0, 4.0)
        );
        let init = State::from_bloch(PAPER_INITIAL_BLOCH).unwrap();
        for scheme in [Scheme::Rouchon, Scheme::Euler] {
            let d = largest_difference(&model, &builtin, scheme, &init, 0.03, 100, |k| {
                4.0 * (0.37 * k as f64).sin()
            });
            assert!(d < 1e-12, "qubit {scheme:?} eps {eps}: differs by {d:e}");
        }
    }
}

#[test]
fn the_cavity_file_is_the_cavity_model() {
    let params = QubitCavityParams {
        eps: 0.2,
        kappa: 0.3,
        eta: 0.8,
        phi: 0.3,
        omega: 1.1,
        g: 0.4,
        d: 5,
    };
    let file = read(
        "qubit-cavity.toml",
        &[
            ("eps", params.eps),
            ("kappa", params.kappa),
            ("eta", params.eta),
            ("phi", params.phi),
            ("omega", params.omega),
            ("g", params.g),
            ("d", params.d as f64),
        ],
    );
    let builtin = QubitCavity::new(params).unwrap();
    let model = file.model().unwrap();
    assert_eq!(model.dim(), 10);
    assert!(model.has_qubit());
    let init = file
        .product_state(PAPER_INITIAL_BLOCH)
        .unwrap()
        .into_density();
    let expected = State::from_bloch(PAPER_INITIAL_BLOCH)
        .unwrap()
        .tensor(&State::basis(5, 0).unwrap());
    assert!(
        (init.to_density() - expected.to_density())
            .map(|z| z.norm())
            .max()
            < 1e-15
    );
    let d = largest_difference(&model, &builtin, Scheme::Rouchon, &init, 0.03, 100, |k| {
        3.0 * (0.21 * k as f64).cos()
    });
    assert!(d < 1e-12, "cavity: differs by {d:e}");
}

#[test]
fn the_ising_file_is_the_ising_chain() {
    let file = read("ising.toml", &[("n", 5.0)]);
    let params = IsingParams {
        n: 5,
        norm: MeasurementNorm::Collective,
        ..Default::default()
    };
    let builtin = IsingChain::new(params.clone()).unwrap();
    let model = file.model().unwrap();
    assert!(!model.has_qubit());
    assert_eq!(model.energy_control(), Some(params.lambda_t));
    assert_eq!(file.scheme, Some(Scheme::Sse));
    assert_eq!(file.steps, Some(2000));
    assert!((file.dt.unwrap() - params.duration / 2000.0).abs() < 1e-18);
    assert_eq!(file.controls[0].initial, Some(params.lambda_0));
    let bound = params.lambda_0.abs().max(params.lambda_t.abs()) + 6.0;
    assert_eq!(
        (file.controls[0].min, file.controls[0].max),
        (-bound, bound)
    );
    let init = file.state(&model, file.initial.as_ref().unwrap()).unwrap();
    let ground = spectrum::ground_state(&builtin, params.lambda_0)
        .unwrap()
        .ground_state;
    assert!((init.fidelity_pure(&ground) - 1.0).abs() < 1e-12);
    let dt = params.duration / 2000.0;
    let sweep =
        |k: usize| params.lambda_0 + (params.lambda_t - params.lambda_0) * k as f64 / 2000.0;
    let d = largest_difference(&model, &builtin, Scheme::Sse, &init, dt, 2000, sweep);
    assert!(d < 1e-12, "ising sse: differs by {d:e}");
    let file = read("ising.toml", &[("n", 3.0), ("eta", 0.7), ("phi", 0.5)]);
    let builtin = IsingChain::new(IsingParams {
        n: 3,
        eta: 0.7,
        phi: 0.5,
        ..Default::default()
    })
    .unwrap();
    let model = file.model().unwrap();
    let init = State::Pure(
        spectrum::ground_state(&builtin, params.lambda_0)
            .unwrap()
            .ground_state,
    )
    .into_density();
    let d = largest_difference(&model, &builtin, Scheme::Rouchon, &init, dt, 2000, sweep);
    assert!(d < 1e-12, "ising rouchon: differs by {d:e}");
}

#[test]
fn models_not_built_in_obey_the_lindblad_equation_on_average() {
    for (name, lambda) in [
        ("qubit-dispersive.toml", &[0.7][..]),
        // Both drives on: the sum of the two control Hamiltonians is in the equation.
        ("qubit-heterodyne.toml", &[1.3, -0.9][..]),
    ] {
        let file = read(name, &[]);
        let model = file.model().unwrap();
        let init = file
            .state(&model, file.initial.as_ref().unwrap())
            .unwrap()
            .into_density();
        let worst = assert_ensemble_matches_lindblad(
            &model,
            Scheme::Rouchon,
            &init,
            lambda,
            0.005,
            400,
            3000,
            4,
            5.0,
            2.0 * 0.005,
        );
        eprintln!("{name}: largest deviation {worst:.2} of its bound");
    }
    let heterodyne = read("qubit-heterodyne.toml", &[]).model().unwrap();
    assert_eq!(heterodyne.channels().len(), 2);
    assert_eq!(heterodyne.controls(), 2);
    // The dispersive file's T1 and dephasing are unmeasured dissipators: part of the Lindblad
    // check above, refused by the pure-state schemes.
    let dispersive = read("qubit-dispersive.toml", &[("eta", 1.0)])
        .model()
        .unwrap();
    assert_eq!(dispersive.dissipators().len(), 2);
    let err = Stepper::new(&dispersive, Scheme::Sse, 0.01)
        .unwrap_err()
        .to_string();
    assert!(err.contains("unmeasured dissipators"), "{err}");
}

/// An unmeasured dissipator does what the master equation says: T1 decay of the excited state,
/// `rho_11(t) = e^{-gamma1 t}`, with the measurement switched off (`k = 0`: the record is pure
/// noise and moves nothing), so that one trajectory is the ensemble.
#[test]
fn an_unmeasured_t1_decays_the_populations_at_its_rate() {
    let file = read(
        "qubit-dispersive.toml",
        &[
            ("omega", 0.0),
            ("gamma1", 0.8),
            ("gamma_phi", 0.3),
            ("k", 0.0),
        ],
    );
    let model = file.model().unwrap();
    let (dt, steps) = (0.005, 400);
    let mut stepper = Stepper::new(&model, Scheme::Rouchon, dt).unwrap();
    let mut noise = WienerNoise::new(5, 0, dt);
    let mut s = State::from_bloch([0.0, 0.0, -1.0]).unwrap();
    let (mut dw, mut dr) = ([0.0], [0.0]);
    for _ in 0..steps {
        noise.fill(&mut dw);
        stepper.simulate(&mut s, 0.0, &dw, &mut dr).unwrap();
    }
    let p1 = s.to_density()[(1, 1)].re;
    let exact = (-0.8 * dt * steps as f64).exp();
    assert!(
        (p1 - exact).abs() < 2.0 * 0.8 * dt,
        "rho_11 = {p1}, e^(-gamma1 t) = {exact}"
    );
}

#[test]
fn damaged_model_files_are_refused_with_the_reason() {
    let good = std::fs::read_to_string(systems("qubit.toml")).unwrap();
    let cases: [(&str, &str, &str); 9] = [
        ("eps / 2 * sz\"", "eps / 2 * sz + 1e400\"", "bad number"),
        (
            "eps / 2 * sz\"",
            "eps / 2 * sz + sy * sx\"",
            "not Hermitian",
        ),
        (
            "eps / 2 * sz\"",
            "eps / 2 * sz(r)\"",
            "no subsystem or parameter \"r\"",
        ),
        (
            "eps / 2 * sz\"",
            "eps / 2 * a\"",
            "no subsystem has the operator a",
        ),
        ("eps = 0.0", "eps = \"2 * zeta\"", "cannot be evaluated"),
        ("kind = \"qubit\"", "kind = \"qutrit\"", "unknown kind"),
        ("eta = \"eta\"", "eta = 1.5", "eta"),
        ("min = -4", "min = 5", "above control.max"),
        ("steps = 100", "steps = 100\nspeed = 3", "unknown field"),
    ];
    for (from, to, needle) in cases {
        assert!(good.contains(from), "{from}");
        let text = good.replacen(from, to, 1);
        let err = ModelFile::parse(&text, &[]).unwrap_err().to_string();
        assert!(err.contains(needle), "{to}: {err}");
    }
    let err = ModelFile::parse(&good, &overrides(&[("zeta", 1.0)]))
        .unwrap_err()
        .to_string();
    assert!(err.contains("no parameter \"zeta\""), "{err}");
    let err = ModelFile::read(&systems("missing.toml"), &[])
        .unwrap_err()
        .to_string();
    assert!(err.contains("cannot read"), "{err}");
    let cycle = good.replacen("eps = 0.0", "eps = \"kappa\"", 1).replacen(
        "kappa = 1.0",
        "kappa = \"eps\"",
        1,
    );
    assert!(
        ModelFile::parse(&cycle, &[])
            .unwrap_err()
            .to_string()
            .contains("cycle")
    );
    assert!(ModelFile::parse("\u{0}garbage", &[]).is_err());
}

/// The dispersive file's target follows the drift: with the measurement and the dissipation
/// off, the Rabi drive alone carries |0> exactly along the target, so the simulator reports
/// fidelity 1 at every step; with the measurement on, the phase diffuses and the fidelity of a
/// trajectory wanders off. Stopped (omega = 0) the target is fixed and equals the start.
#[test]
fn a_target_that_follows_the_drift_is_where_the_drive_alone_carries_the_state() {
    let spec_of = |params: &[(&str, f64)]| {
        let file = read("qubit-dispersive.toml", params);
        assert!(file.target_follows_drift);
        let spec = file.episode().unwrap();
        assert!(spec.target_follows_drift);
        physics::EpisodeSpec { seed: 2, ..spec }
    };
    let worst_at = |params: &[(&str, f64)], dt: f64| {
        let mut spec = spec_of(params);
        spec.steps = (4.0 / dt).round() as usize;
        spec.dt = dt;
        let mut sim = physics::Simulator::new(spec).unwrap();
        let mut lowest: f64 = 1.0;
        let mut z_moved: f64 = 0.0;
        while sim.advance(0.0).unwrap().is_some() {
            let t = sim.truth();
            lowest = lowest.min(t.fidelity);
            z_moved = z_moved.max(1.0 - t.bloch[2]);
        }
        (lowest, z_moved)
    };
    // Rouchon's first-order Kraus map rotates by atan(omega dt / 2) * 2 per step: the gap
    // is the scheme's, and shrinks as dt^2 (a frame turning at the wrong rate would not).
    let off = [("k", 0.0), ("gamma1", 0.0), ("gamma_phi", 0.0)];
    let (coarse, z_moved) = worst_at(&off, 0.01);
    let (fine, _) = worst_at(&off, 0.005);
    assert!(
        1.0 - coarse < 1e-3,
        "the drive alone left the target: F = {coarse}"
    );
    assert!(
        (1.0 - coarse) > 3.0 * (1.0 - fine),
        "no convergence: 1 - F = {} at dt, {} at dt / 2",
        1.0 - coarse,
        1.0 - fine
    );
    assert!(
        z_moved > 1.5,
        "the drive did not rotate the qubit ({z_moved})"
    );
    let (measured, _) = worst_at(&[("gamma1", 0.0), ("gamma_phi", 0.0)], 0.01);
    assert!(
        measured < 0.9,
        "the measurement moved nothing: F >= {measured}"
    );
    // A fixed target is held where the drive is stopped.
    let mut spec = spec_of(&[
        ("omega", 0.0),
        ("k", 0.0),
        ("gamma1", 0.0),
        ("gamma_phi", 0.0),
    ]);
    spec.target_follows_drift = false;
    let mut sim = physics::Simulator::new(spec).unwrap();
    sim.advance(0.0).unwrap();
    assert!((sim.truth().fidelity - 1.0).abs() < 1e-12);
}
