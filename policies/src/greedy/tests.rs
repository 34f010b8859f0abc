//! Tests of [`super`]: the greedy module's unit tests, apart so that the module reads at once.

use super::*;
use physics::models::{QubitCavity, QubitCavityParams};
use physics::{Model, TargetSpec};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn random_unit(rng: &mut ChaCha8Rng) -> [f64; 3] {
    loop {
        let v = [
            rng.random::<f64>() * 2.0 - 1.0,
            rng.random::<f64>() * 2.0 - 1.0,
            rng.random::<f64>() * 2.0 - 1.0,
        ];
        let l = dot(v, v).sqrt();
        if l > 0.1 && l <= 1.0 {
            return [v[0] / l, v[1] / l, v[2] / l];
        }
    }
}

/// The exact unitary `exp(-i theta H_c)` of a dense Hermitian `H_c`.
fn unitary(hc: &DMatrix<C>, theta: f64) -> DMatrix<C> {
    (hc * C::new(0.0, -theta)).exp()
}

fn exact_fidelity(hc: &DMatrix<C>, p: &DMatrix<C>, rho: &DMatrix<C>, theta: f64) -> f64 {
    let u = unitary(hc, theta);
    (p * &u * rho * u.adjoint()).trace().re
}

fn sx_half() -> DMatrix<C> {
    physics::operators::sigma_x()
        .scaled(C::new(0.5, 0.0))
        .to_dense()
}

fn projector(n: [f64; 3]) -> DMatrix<C> {
    State::pure_from_bloch(n).unwrap().to_density()
}

/// The closed form's theta is at least as good as every angle of a fine grid over the bounds,
/// each evaluated with the exact unitary: the sign of `atan2(B, A)` and the clipping rule.
#[test]
fn closed_form_beats_a_fine_grid_with_the_exact_unitary() {
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let hc = sx_half();
    let bounds = [
        (-0.12, 0.12),
        (-1.2, 1.2),
        (1.0, 2.0),
        (-2.5, -0.3),
        (-7.0, 7.0),
    ];
    for trial in 0..400 {
        let n = random_unit(&mut rng);
        let len = rng.random::<f64>();
        let r0 = random_unit(&mut rng);
        let r = [r0[0] * len, r0[1] * len, r0[2] * len];
        let p = projector(n);
        let rho = State::from_bloch(r).unwrap().to_density();
        let rot = BlochRotation::new(&hc, &p);
        let (lo, hi) = bounds[trial % bounds.len()];
        let theta = rot.best_angle(r, lo, hi);
        assert!((lo..=hi).contains(&theta), "{theta} outside [{lo}, {hi}]");
        let f = exact_fidelity(&hc, &p, &rho, theta);
        for i in 0..=2000 {
            let t = lo + (hi - lo) * i as f64 / 2000.0;
            let g = exact_fidelity(&hc, &p, &rho, t);
            assert!(
                f >= g - 1e-12,
                "trial {trial}: F({theta}) = {f} < F({t}) = {g}"
            );
        }
    }
}

/// Fixed example of the sign: target +y, state +z. Rotating by +theta about x takes z to
/// y' = -sin(theta) z, so the best rotation is theta = -pi/2 (clipped: the lower bound).
#[test]
fn sign_on_a_known_example() {
    let rot = BlochRotation::new(&sx_half(), &projector([0.0, 1.0, 0.0]));
    let t = rot.best_angle([0.0, 0.0, 1.0], -10.0, 10.0);
    assert!((t + std::f64::consts::FRAC_PI_2).abs() < 1e-15, "{t}");
    assert_eq!(rot.best_angle([0.0, 0.0, 1.0], -0.12, 0.12), -0.12);
    assert_eq!(rot.best_angle([0.0, 0.0, -1.0], -0.12, 0.12), 0.12);
    // Already at the target: no rotation.
    assert!(rot.best_angle([0.0, 1.0, 0.0], -0.12, 0.12).abs() < 1e-15);
}

#[test]
fn clipping_uses_the_circle_not_the_line() {
    // phi* = -3 with bounds [1, 2]: 2 is 1.28 from -3 + 2 pi, 1 is 2.28 from it.
    assert_eq!(best_phase(-3.0, 1.0, 2.0), 2.0);
    assert_eq!(best_phase(3.0, -0.12, 0.12), 0.12);
    assert_eq!(best_phase(-3.1, -0.12, 0.12), -0.12);
    // A feasible maximum of least |phi|.
    let p = best_phase(3.0, -10.0, 10.0);
    assert!((p - 3.0).abs() < 1e-15);
    let p = best_phase(3.0, 4.0, 20.0);
    assert!((p - (3.0 + std::f64::consts::TAU)).abs() < 1e-14);
}

/// The numeric path on the qubit reproduces the closed form within 1e-6 in theta.
#[test]
fn numeric_search_matches_closed_form_on_the_qubit() {
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let hc = sx_half();
    for trial in 0..500 {
        let n = random_unit(&mut rng);
        let r0 = random_unit(&mut rng);
        let len = 0.2 + 0.8 * rng.random::<f64>();
        let r = [r0[0] * len, r0[1] * len, r0[2] * len];
        let p = projector(n);
        let rot = BlochRotation::new(&hc, &p);
        // Skip nearly flat F (A = B = 0 up to 1e-2): the maximiser is ill-defined there.
        let (ur, nr) = (r[0], dot(n, r));
        let a = nr - n[0] * ur;
        let b = dot(n, cross([1.0, 0.0, 0.0], r));
        if a.hypot(b) < 1e-2 {
            continue;
        }
        let (lo, hi) = [(-0.12, 0.12), (-1.2, 1.2), (-3.0, 3.0)][trial % 3];
        let search_rho = State::from_bloch(r).unwrap();
        let mut s = NumericSearch::new(&hc, &p, 33, hi - lo).unwrap();
        s.load(&search_rho);
        let tn = s.maximise(lo, hi);
        let tc = rot.best_angle(r, lo, hi);
        assert!(
            (tn - tc).abs() < 1e-6,
            "trial {trial}: numeric {tn} vs closed form {tc}"
        );
        // F of the coefficients equals the exact-unitary fidelity.
        let f = exact_fidelity(&hc, &p, &search_rho.to_density(), 0.37);
        assert!((s.fidelity(0.37) - f).abs() < 1e-13);
    }
}

/// On the qubit-cavity model the numeric search finds the best angle of a fine grid evaluated
/// with the exact unitary, for both projectors and for pure and mixed states.
#[test]
fn numeric_search_on_qubit_cavity_beats_fine_grid() {
    let m = QubitCavity::new(QubitCavityParams {
        d: 4,
        ..Default::default()
    })
    .unwrap();
    let hc = m.h_control().to_dense();
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let dim = m.dim();
    for trial in 0..60 {
        let reduced = trial % 2 == 0;
        let p =
            target_projector(&m, &TargetSpec::Bloch(random_unit(&mut rng)), reduced, "t").unwrap();
        // A random state: pure, or a mixture of two pure states.
        let mut amp = || {
            let v: Vec<C> = (0..dim)
                .map(|_| C::new(rng.random::<f64>() - 0.5, rng.random::<f64>() - 0.5))
                .collect();
            let v = DVector::from_vec(v);
            let nrm = v.norm();
            v / C::new(nrm, 0.0)
        };
        let a = amp();
        let b = amp();
        let state = if trial % 3 == 0 {
            State::Pure(a)
        } else {
            State::density(
                (&a * a.adjoint()) * C::new(0.6, 0.0) + (&b * b.adjoint()) * C::new(0.4, 0.0),
            )
            .unwrap()
        };
        let (lo, hi) = (-1.2, 1.2);
        let mut s = NumericSearch::new(&hc, &p, 33, hi - lo).unwrap();
        assert_eq!(s.freqs.len(), 2, "sx/2 (x) I has frequencies 0 and 1");
        s.load(&state);
        let t = s.maximise(lo, hi);
        let rho = state.to_density();
        let f = exact_fidelity(&hc, &p, &rho, t);
        assert!((s.fidelity(t) - f).abs() < 1e-12);
        for i in 0..=1000 {
            let u = lo + (hi - lo) * i as f64 / 1000.0;
            let g = exact_fidelity(&hc, &p, &rho, u);
            assert!(f >= g - 1e-12, "trial {trial}: F({t}) = {f} < F({u}) = {g}");
        }
    }
}

/// A diagonal control with many frequencies (an Ising-like sum of sz) gets a denser grid and
/// still finds the global maximum.
#[test]
fn diagonal_control_with_many_frequencies() {
    let n = 16;
    let hc = DMatrix::from_fn(n, n, |i, j| {
        if i == j {
            C::new(i.count_ones() as f64 * 2.0 - 4.0, 0.0)
        } else {
            C::new(0.0, 0.0)
        }
    });
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let psi = DVector::from_fn(n, |_, _| {
        C::new(rng.random::<f64>() - 0.5, rng.random::<f64>() - 0.5)
    });
    let psi = &psi / C::new(psi.norm(), 0.0);
    let target = DVector::from_fn(n, |_, _| {
        C::new(rng.random::<f64>() - 0.5, rng.random::<f64>() - 0.5)
    });
    let target = &target / C::new(target.norm(), 0.0);
    let p = &target * target.adjoint();
    let (lo, hi) = (-3.0, 3.0);
    let mut s = NumericSearch::new(&hc, &p, 33, hi - lo).unwrap();
    assert!(s.v.is_none());
    assert!(s.grid() > 33, "grid {}", s.grid());
    let state = State::Pure(psi);
    s.load(&state);
    let t = s.maximise(lo, hi);
    let rho = state.to_density();
    let f = exact_fidelity(&hc, &p, &rho, t);
    for i in 0..=6000 {
        let u = lo + (hi - lo) * i as f64 / 6000.0;
        assert!(f >= exact_fidelity(&hc, &p, &rho, u) - 1e-10);
    }
}

fn qubit_spec(steps: usize) -> EpisodeSpec {
    EpisodeSpec {
        steps,
        seed: 1,
        ..physics::presets::FIG2.spec()
    }
}

/// On a recorded episode the forced-numeric policy gives the closed-form controls.
#[test]
fn forced_numeric_policy_matches_closed_form_policy() {
    let spec = qubit_spec(100);
    let mut closed = Greedy::default();
    let mut numeric = Greedy::new(GreedyConfig {
        force_numeric: true,
        ..Default::default()
    });
    closed.reset(&spec).unwrap();
    numeric.reset(&spec).unwrap();
    assert!(closed.uses_closed_form() && !numeric.uses_closed_form());
    let mut sim = physics::Simulator::new(spec.clone()).unwrap();
    let mut lambda = 0.0;
    for k in 0..spec.steps {
        let dr = sim.advance(lambda).unwrap().unwrap().to_vec();
        let obs = Observation {
            step: k as u64,
            dr: &dr,
            applied: lambda.into(),
        };
        let a = closed.act(&obs).unwrap();
        let b = numeric.act(&obs).unwrap();
        assert!((a - b).abs() * spec.dt < 1e-6, "step {k}: {a} vs {b}");
        lambda = a;
    }
}

#[test]
fn act_before_reset_is_an_error() {
    let mut g = Greedy::default();
    let err = g
        .act(&Observation {
            step: 0,
            dr: &[0.0],
            applied: (0.0).into(),
        })
        .unwrap_err();
    assert!(matches!(err, PolicyError::NotReset(_)));
}

#[test]
fn greedy_that_assumes_no_bias_loses_to_greedy_that_knows_it() {
    use crate::episode::run_episode;
    use physics::models::{ModelSpec, QubitParams};
    let spec = EpisodeSpec {
        model: ModelSpec::Qubit(QubitParams {
            eps: 0.5,
            ..QubitParams::default()
        }),
        ..physics::presets::FIG2.spec()
    };
    let mut knows = Greedy::new(GreedyConfig::default());
    let mut blind: Greedy = crate::registry::Analytic::from_config(
        <Greedy as crate::registry::Analytic>::parse(Some("eps:0")).unwrap(),
    );
    assert_eq!(blind.name(), "greedy=eps:0");
    let diffs: Vec<f64> = (0..300)
        .map(|k| {
            let spec = EpisodeSpec {
                episode: k,
                ..spec.clone()
            };
            let a = run_episode(&spec, &mut knows).unwrap().final_fidelity();
            let b = run_episode(&spec, &mut blind).unwrap().final_fidelity();
            a - b
        })
        .collect();
    let (gain, sem) = physics::stats::mean_sem(diffs);
    assert!(gain > 3.0 * sem, "knowing the bias gains {gain} +- {sem}");
    // Its filter runs the assumed model: after an episode it no longer equals the truth.
    let run = run_episode(&spec, &mut blind).unwrap();
    let truth_y = 2.0 * run.fidelity[spec.steps] - 1.0;
    let filter_y = crate::common::qubit_bloch(blind.filter().unwrap().state())[1];
    assert!((truth_y - filter_y).abs() > 1e-6);
    let mut on_chain = Greedy::new(GreedyConfig {
        assume_eps: Some(0.0),
        ..GreedyConfig::default()
    });
    let ising = EpisodeSpec {
        model: ModelSpec::Ising(physics::models::IsingParams::default()),
        ..spec.clone()
    };
    assert!(on_chain.reset(&ising).is_err());
}

#[test]
fn greedy_with_hold_decides_once_per_hold_intervals_on_the_same_filter() {
    let spec = qubit_spec(30);
    let cfg = <Greedy as crate::registry::Analytic>::parse(Some("hold:3")).unwrap();
    assert_eq!(cfg.hold, 3);
    let mut held = Greedy::new(cfg);
    assert_eq!(held.name(), "greedy=hold:3");
    let mut every = Greedy::default();
    held.reset(&spec).unwrap();
    every.reset(&spec).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(4);
    let mut applied = 0.0_f64;
    let mut decided = 0;
    for step in 0..30u64 {
        let dr = [0.3 * (rng.random::<f64>() - 0.5)];
        let obs = Observation {
            step,
            dr: &dr,
            applied: applied.into(),
        };
        let h = held.act(&obs).unwrap();
        // Plain greedy on the same observations: the same filter, so the same rule.
        let e = every.act(&obs).unwrap();
        if (step + 1) % 3 == 0 {
            assert_eq!(h.to_bits(), e.to_bits(), "step {step}");
            decided += 1;
        } else {
            assert_eq!(h.to_bits(), applied.to_bits(), "step {step}: held");
        }
        applied = h;
    }
    assert_eq!(decided, 10);
    assert!(applied != 0.0, "the held policy acted");
    // Parts combine with '+' and print back the same way; a bad hold is refused.
    let parse = <Greedy as crate::registry::Analytic>::parse;
    let both = parse(Some("joint+hold:10")).unwrap();
    assert!(!both.reduced && both.hold == 10);
    assert_eq!(
        <Greedy as crate::registry::Analytic>::value(&both).as_deref(),
        Some("joint+hold:10")
    );
    assert!(parse(Some("hold:0")).unwrap_err().contains("hold"));
    assert!(parse(Some("hold:x")).is_err());
}

#[test]
fn the_phase_rounding_is_f64_round() {
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let halves = (-6..=6).map(|k| k as f64 + 0.5);
    let randoms: Vec<f64> = (0..10_000)
        .map(|_| 40.0 * rng.random::<f64>() - 20.0)
        .collect();
    for v in halves.chain(randoms).chain([
        0.0,
        -0.0,
        0.49999999999999994,
        -0.49999999999999994,
        1e17,
        f64::NAN,
        f64::INFINITY,
    ]) {
        for ulps in -2i64..=2 {
            let v = if v.is_finite() && v != 0.0 {
                f64::from_bits((v.to_bits() as i64 + ulps) as u64)
            } else {
                v
            };
            let (got, want) = (super::round(v), v.round());
            assert!(
                got.to_bits() == want.to_bits() || (got.is_nan() && want.is_nan()),
                "{v}: {got} vs {want}"
            );
        }
    }
}

/// `greedy=hold:S+whole` decides once per `S` intervals, on the same filter as plain greedy,
/// the control whose rotation over all `S` intervals is best: at every decision its `S lambda
/// dt` is at least as good as every angle of a fine grid over `S [lambda_min dt, lambda_max dt]`,
/// each evaluated with the exact unitary on that filter's state (the closed form on the qubit,
/// the numeric search on the cavity); and somewhere it chooses less than the bound, where
/// `hold:S` alone would hold the bound and overshoot.
#[test]
fn a_whole_hold_rotates_best_over_the_held_interval() {
    let s = 5usize;
    let cavity = EpisodeSpec {
        model: physics::ModelSpec::QubitCavity(QubitCavityParams {
            d: 4,
            ..Default::default()
        }),
        initial: physics::StateData::from_state(
            &State::from_bloch([0.0, 0.0, 1.0])
                .unwrap()
                .tensor(&State::basis(4, 0).unwrap()),
        ),
        steps: 60,
        ..qubit_spec(60)
    };
    for spec in [qubit_spec(60), cavity] {
        let cfg = <Greedy as crate::registry::Analytic>::parse(Some("hold:5+whole")).unwrap();
        assert!(cfg.whole && cfg.hold == s);
        let mut whole = Greedy::new(cfg);
        assert_eq!(whole.name(), "greedy=hold:5+whole");
        let mut plain = Greedy::default();
        whole.reset(&spec).unwrap();
        plain.reset(&spec).unwrap();
        let model = spec.model.build().unwrap();
        let hc = model.h_control().to_dense();
        let p = target_projector(model.as_ref(), &spec.target, true, "t").unwrap();
        let (lo, hi) = (
            spec.lambda_min * spec.dt * s as f64,
            spec.lambda_max * spec.dt * s as f64,
        );
        let mut rng = ChaCha8Rng::seed_from_u64(8);
        let (mut applied, mut inside) = (0.0_f64, 0);
        for step in 0..60u64 {
            let dr = [0.3 * (rng.random::<f64>() - 0.5)];
            let obs = Observation {
                step,
                dr: &dr,
                applied: applied.into(),
            };
            let w = whole.act(&obs).unwrap();
            plain.act(&obs).unwrap();
            if (step + 1) % s as u64 != 0 {
                assert_eq!(w.to_bits(), applied.to_bits(), "step {step}: held");
            } else {
                let rho = plain.filter().unwrap().state().to_density();
                let f = exact_fidelity(&hc, &p, &rho, w * spec.dt * s as f64);
                for i in 0..=400 {
                    let u = lo + (hi - lo) * i as f64 / 400.0;
                    let g = exact_fidelity(&hc, &p, &rho, u);
                    assert!(f >= g - 1e-9, "step {step}: F({w}) = {f} < {g} at {u}");
                }
                if w.abs() < spec.lambda_max - 1e-9 {
                    inside += 1;
                }
            }
            applied = w;
        }
        assert!(inside > 0, "{}: never inside the bounds", model.name());
    }
    let parse = <Greedy as crate::registry::Analytic>::parse;
    let mut lone = Greedy::new(parse(Some("whole")).unwrap());
    assert!(
        lone.reset(&qubit_spec(10))
            .unwrap_err()
            .to_string()
            .contains("S >= 2")
    );
}
