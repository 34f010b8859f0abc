//! Closed-loop properties of the policies: performance on the source paper's qubit scenario and
//! on the qubit-cavity model (stated statistical bounds), bounds, determinism, and the greedy
//! and PaQS filters tracking the true state.
//!
//! Statistics: each ensemble mean of the final fidelity comes with its standard error (s.e.,
//! unbiased sample variance over episodes); "A beats B" means `mean_A - mean_B > 5 *
//! sqrt(se_A^2 + se_B^2)`. The policies share noise seeds, which correlates their outcomes
//! positively, so the independent-samples combination overstates the s.e. of the difference:
//! the bound is conservative. Under zero control the paper scenario keeps `y = 0` exactly (real
//! Hamiltonian and channel), so zero's final fidelity is exactly 1/2 with s.e. 0.

use physics::models::{IsingParams, ModelSpec, QubitCavityParams};
use physics::{EpisodeSpec, Scheme, Simulator, State, StateData, TargetSpec, spectrum};
use policies::episode::{Estimate, run_ensemble, run_episode};
use policies::{Greedy, GreedyConfig, Paqs, PolicyConfig, build};
use policies::{Observation, Policy, PolicyError};

/// The paper's example initial state sqrt(7/12)|0> + sqrt(5/12)|1>: Bloch (2 sqrt(35)/12, 0, 1/6).
fn paper_bloch() -> [f64; 3] {
    physics::presets::paper_initial_bloch()
}

/// The source paper's qubit scenario (eta 0.7, kappa 1, eps 0; target +y; dt 0.03, 100 steps).
fn paper_spec(bound: f64) -> EpisodeSpec {
    EpisodeSpec {
        seed: 77,
        lambda_min: -bound,
        lambda_max: bound,
        ..physics::presets::FIG2.spec()
    }
}

/// The qubit-cavity model (defaults: g 0.5, d 6, Omega 1, kappa 0.2, eta 0.7), the paper's
/// qubit state times the vacuum, the reduced-qubit target +y.
fn cavity_spec(bound: f64) -> EpisodeSpec {
    let p = QubitCavityParams::default();
    let q = State::pure_from_bloch(paper_bloch()).unwrap();
    EpisodeSpec {
        initial: StateData::from_state(&q.tensor(&State::basis(p.d, 0).unwrap())),
        model: ModelSpec::QubitCavity(p),
        ..paper_spec(bound)
    }
}

/// A 3-spin Ising chain on the pure-state stepper, from the ground state of H(lambda_0) to that
/// of H(lambda_T).
fn ising_spec() -> EpisodeSpec {
    let p = IsingParams {
        n: 3,
        ..Default::default()
    };
    let m = ModelSpec::Ising(p.clone()).build().unwrap();
    let g0 = spectrum::ground_state(m.as_ref(), p.lambda_0)
        .unwrap()
        .ground_state;
    let gt = spectrum::ground_state(m.as_ref(), p.lambda_t)
        .unwrap()
        .ground_state;
    let steps = 100;
    EpisodeSpec {
        model: ModelSpec::Ising(p.clone()),
        scheme: Scheme::Sse,
        dt: p.duration / steps as f64,
        steps,
        seed: 5,
        episode: 0,
        initial: StateData::from_state(&State::Pure(g0)),
        target: TargetSpec::Pure {
            re: gt.iter().map(|z| z.re).collect(),
            im: gt.iter().map(|z| z.im).collect(),
        },
        lambda_min: -2.0 * p.g,
        lambda_max: 2.0 * p.g,
        initial_control: p.lambda_0,
        delay_steps: 0,
        detector_bandwidth: 0.0,
        more_controls: Vec::new(),
        target_follows_drift: false,
    }
}

fn ensemble(base: &EpisodeSpec, policy: &str, episodes: u64) -> Estimate {
    let cfg: PolicyConfig = policy.parse().unwrap();
    run_ensemble(
        |e| EpisodeSpec {
            episode: e,
            ..base.clone()
        },
        episodes,
        || build(&cfg),
        0,
    )
    .unwrap()
    .final_fidelity()
}

fn margin(a: Estimate, b: Estimate) -> f64 {
    (a.mean - b.mean) / a.sem.hypot(b.sem)
}

/// Paper scenario, 400 episodes, bounds [-4, 4] and [-40, 40]: greedy and PaQS beat zero control
/// by more than 5 combined s.e., and random is below greedy by more than 5 combined s.e.
#[test]
fn greedy_and_paqs_beat_zero_on_the_paper_scenario() {
    for bound in [4.0, 40.0] {
        let base = paper_spec(bound);
        let zero = ensemble(&base, "zero", 400);
        assert!(
            (zero.mean - 0.5).abs() < 1e-12 && zero.sem < 1e-12,
            "{zero:?}"
        );
        let greedy = ensemble(&base, "greedy", 400);
        let paqs = ensemble(&base, "paqs", 400);
        let random = ensemble(&base, "random", 400);
        for (name, e) in [("greedy", greedy), ("paqs", paqs)] {
            let m = margin(e, zero);
            assert!(
                m > 5.0,
                "bound {bound}: {name} {e:?} vs zero {zero:?}: {m:.1} s.e."
            );
        }
        let m = margin(greedy, random);
        assert!(
            m > 5.0,
            "bound {bound}: greedy {greedy:?} vs random {random:?}: {m:.1} s.e."
        );
    }
}

/// Qubit-cavity model, reduced-qubit target, 200 episodes: greedy and PaQS beat zero control's
/// reduced fidelity by more than 5 combined s.e. (measured: about 0.57 vs 0.50, s.e. ~ 0.005).
#[test]
fn greedy_and_paqs_beat_zero_on_the_qubit_cavity_model() {
    let base = cavity_spec(4.0);
    let zero = ensemble(&base, "zero", 200);
    for name in ["greedy", "paqs"] {
        let e = ensemble(&base, name, 200);
        let m = margin(e, zero);
        assert!(m > 5.0, "{name} {e:?} vs zero {zero:?}: {m:.1} s.e.");
    }
}

const POLICIES: &[&str] = &[
    "zero",
    "constant=0.7",
    "constant=100",
    "random",
    "random=9",
    "linear",
    "linear=-3",
    "greedy",
    "paqs",
    "paqs=1e-6",
];

fn scenarios() -> Vec<(&'static str, EpisodeSpec)> {
    let mut asym = paper_spec(4.0);
    asym.lambda_min = 0.5;
    asym.lambda_max = 2.0;
    asym.initial_control = 1.0;
    let mut wide = paper_spec(40.0);
    wide.scheme = Scheme::Euler;
    let mut mixed = paper_spec(4.0);
    mixed.initial = StateData::from_state(&State::from_bloch([0.4, 0.0, -0.2]).unwrap());
    let mut cavity = cavity_spec(4.0);
    cavity.steps = 40;
    let mut ising = ising_spec();
    ising.steps = 40;
    vec![
        ("paper [-4, 4]", paper_spec(4.0)),
        ("paper [0.5, 2]", asym),
        ("paper [-40, 40] euler", wide),
        ("mixed initial", mixed),
        ("cavity", cavity),
        ("ising sse", ising),
    ]
}

/// Every policy's every control lies within the bounds (run_episode would also reject it),
/// over 5 episodes of each scenario, including asymmetric bounds that exclude 0.
#[test]
fn every_control_is_within_bounds() {
    for (label, base) in scenarios() {
        for name in POLICIES {
            let cfg: PolicyConfig = name.parse().unwrap();
            let mut p = build(&cfg);
            for e in 0..5 {
                let spec = EpisodeSpec {
                    episode: e,
                    ..base.clone()
                };
                let run = run_episode(&spec, p.as_mut())
                    .unwrap_or_else(|err| panic!("{label} {name}: {err}"));
                assert_eq!(run.controls.len(), spec.steps);
                for (k, &c) in run.controls.iter().enumerate() {
                    assert!(
                        c.is_finite() && c >= spec.lambda_min && c <= spec.lambda_max,
                        "{label} {name} step {k}: {c}"
                    );
                }
                assert!(run.fidelity.iter().all(|f| f.is_finite()));
            }
        }
    }
}

/// The same spec gives the same controls bit for bit: fresh policies, and a policy reused after
/// other episodes (its caches must not leak state between episodes).
#[test]
fn policies_are_deterministic() {
    for (label, base) in scenarios() {
        for name in POLICIES {
            let cfg: PolicyConfig = name.parse().unwrap();
            let bits = |p: &mut dyn Policy, e: u64| -> Vec<u64> {
                let spec = EpisodeSpec {
                    episode: e,
                    ..base.clone()
                };
                run_episode(&spec, p)
                    .unwrap()
                    .controls
                    .iter()
                    .map(|c| c.to_bits())
                    .collect()
            };
            let a = bits(build(&cfg).as_mut(), 3);
            let b = bits(build(&cfg).as_mut(), 3);
            let mut reused = build(&cfg);
            let other = bits(reused.as_mut(), 4);
            let c = bits(reused.as_mut(), 3);
            assert_eq!(a, b, "{label} {name}: two fresh policies differ");
            assert_eq!(a, c, "{label} {name}: a reused policy differs");
            if name.starts_with("random") {
                assert_ne!(a, other, "{label} {name}: episodes 3 and 4 share controls");
            }
        }
    }
}

/// Drives a policy by hand and checks after every step that its filter equals the simulator's
/// true state (the spec announces the true initial state and model).
fn assert_filter_tracks_truth<P: Policy>(
    spec: &EpisodeSpec,
    policy: &mut P,
    filter: impl Fn(&P) -> State,
) {
    let mut sim = Simulator::new(spec.clone()).unwrap();
    policy.reset(spec).unwrap();
    let mut lambda = spec.initial_control;
    let mut worst: f64 = 0.0;
    for k in 0..spec.steps {
        let dr = sim.advance(lambda).unwrap().unwrap().to_vec();
        lambda = policy
            .act(&Observation {
                step: k as u64,
                dr: &dr,
                applied: lambda.into(),
            })
            .unwrap();
        let f = filter(policy);
        let d = match (&f, sim.state()) {
            (State::Pure(a), State::Pure(b)) => (a - b).norm(),
            (a, b) => (a.to_density() - b.to_density()).norm(),
        };
        worst = worst.max(d);
    }
    assert!(
        worst < 1e-12,
        "filter differs from the true state by {worst}"
    );
}

#[test]
fn filters_equal_the_true_state_when_the_spec_is_correct() {
    let greedy_state = |p: &Greedy| p.filter().unwrap().state().clone();
    let paqs_state = |p: &Paqs| p.filter().unwrap().state().clone();
    for spec in [
        paper_spec(4.0),
        paper_spec(40.0),
        cavity_spec(4.0),
        ising_spec(),
    ] {
        assert_filter_tracks_truth(&spec, &mut Greedy::default(), greedy_state);
        assert_filter_tracks_truth(&spec, &mut Paqs::default(), paqs_state);
    }
    let numeric = GreedyConfig {
        force_numeric: true,
        ..Default::default()
    };
    assert_filter_tracks_truth(&paper_spec(4.0), &mut Greedy::new(numeric), greedy_state);
}

/// The non-reduced projector (overlap with |psi_T> (x) |0>) also runs on the cavity model and
/// gives different controls from the reduced one; a Bloch target on a chain is unsupported.
#[test]
fn projector_variants_and_unsupported_targets() {
    let spec = cavity_spec(4.0);
    let mut reduced = Greedy::default();
    let mut full = Greedy::new(GreedyConfig {
        reduced: false,
        ..Default::default()
    });
    let a = run_episode(&spec, &mut reduced).unwrap();
    let b = run_episode(&spec, &mut full).unwrap();
    assert_ne!(a.controls, b.controls);
    let mut chain = ising_spec();
    chain.target = TargetSpec::Bloch([0.0, 1.0, 0.0]);
    for mut p in [
        build(&"greedy".parse().unwrap()),
        build(&"paqs".parse().unwrap()),
    ] {
        let err = p.reset(&chain).unwrap_err();
        assert!(matches!(err, PolicyError::Unsupported { .. }), "{err}");
    }
}

/// The ensemble of a filter-based policy does not depend on the thread count.
#[test]
fn greedy_ensemble_is_thread_count_independent() {
    let base = paper_spec(4.0);
    let run = |threads| {
        run_ensemble(
            |e| EpisodeSpec {
                episode: e,
                ..base.clone()
            },
            100,
            || Box::new(Greedy::default()),
            threads,
        )
        .unwrap()
    };
    assert_eq!(run(1), run(2));
}
