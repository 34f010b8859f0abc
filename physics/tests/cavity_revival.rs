//! The qubit + cavity model against an exact result: the non-Markovian coherence revival.
//!
//! With `eps = lambda = kappa = 0`, `H = Omega a^dag a + g sz (a + a^dag)` keeps `sz`, and the
//! mode, starting in vacuum, follows the qubit branch `sz = +-1` as the coherent state
//! `alpha_+-(t) = -+(g / Omega)(1 - e^{-i Omega t})`. The qubit's coherence is the overlap of
//! the two branches:
//!
//! ```text
//! |rho_01(t)| = |rho_01(0)| |<alpha_-|alpha_+>| = |rho_01(0)| exp(-(4 g^2 / Omega^2)(1 - cos Omega t)),
//! ```
//!
//! which falls to `e^{-2}` of its initial value at `t = pi / Omega` (g = 0.5, Omega = 1) and
//! returns to it at `t = 2 pi / Omega`: memory that a Markovian (Lindblad) qubit cannot have.
//! The Lindblad solution of the truncated model must follow it; with damping `kappa > 0` the
//! revival is incomplete and the coherence at `2 pi / Omega` lies strictly below the initial.

use physics::models::{QubitCavity, QubitCavityParams};
use physics::{Keep, Lindblad, State, partial_trace};

fn coherence(kappa: f64, d: usize, times: &[f64]) -> Vec<f64> {
    let m = QubitCavity::new(QubitCavityParams {
        kappa,
        d,
        g: 0.5,
        omega: 1.0,
        eps: 0.0,
        ..Default::default()
    })
    .unwrap();
    let l = Lindblad::new(&m);
    // (|0> + |1>)/sqrt2: |rho_01(0)| = 1/2.
    let mut rho = State::from_bloch([1.0, 0.0, 0.0])
        .unwrap()
        .tensor(&State::basis(d, 0).unwrap())
        .to_density();
    let mut t = 0.0;
    let mut out = Vec::new();
    for &next in times {
        let steps = ((next - t) / 0.01).ceil().max(1.0) as usize;
        rho = l.evolve(&rho, 0.0, next - t, steps);
        t = next;
        let q = partial_trace(&rho, 2, d, Keep::First).unwrap();
        out.push(q[(0, 1)].norm());
    }
    out
}

#[test]
fn undamped_coherence_follows_the_exact_revival() {
    let pi = std::f64::consts::PI;
    let times: Vec<f64> = (1..=16).map(|k| k as f64 * pi / 8.0).collect();
    let exact = |t: f64| 0.5 * (-(4.0 * 0.25) * (1.0 - t.cos())).exp();
    // d = 12 holds the coherent states (|alpha|^2 <= 1) to far below 1e-6; d = 6, the paper's
    // truncation, to 5e-3 (its largest error, 3.6e-3, is near t = 13 pi / 8).
    for (d, tol) in [(12, 1e-6), (6, 5e-3)] {
        let got = coherence(0.0, d, &times);
        for (&t, &c) in times.iter().zip(&got) {
            assert!(
                (c - exact(t)).abs() < tol,
                "d = {d}, t = {t:.3}: coherence {c:.7}, exact {:.7}",
                exact(t)
            );
        }
        // The dip and the revival themselves.
        assert!((got[7] - 0.5 * (-2.0f64).exp()).abs() < tol, "t = pi");
        assert!((got[15] - 0.5).abs() < tol, "t = 2 pi");
    }
}

#[test]
fn damping_makes_the_revival_incomplete() {
    let pi = std::f64::consts::PI;
    let got = coherence(0.2, 6, &[pi, 2.0 * pi]);
    // Still a revival (the coherence rises from t = pi to 2 pi), but not a full one.
    assert!(got[1] > got[0] + 0.1, "{got:?}");
    assert!(got[1] < 0.5 - 0.02, "{got:?}");
}
