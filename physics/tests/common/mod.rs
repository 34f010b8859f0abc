//! Helpers shared by the physics integration tests.
#![allow(dead_code)]

use nalgebra::DMatrix;
use num_complex::Complex64;
use physics::models::{Qubit, QubitParams};
use physics::{Lindblad, Model, Scheme, State, Stepper, WienerNoise};

/// The driven qubit at efficiency `eta` and detuning `eps` (`kappa = 1`, phase 0).
pub(crate) fn qubit(eta: f64, eps: f64) -> Qubit {
    Qubit::new(QubitParams {
        eps,
        kappa: 1.0,
        eta,
        phi: 0.0,
    })
    .unwrap()
}

/// Frobenius distance between two dense matrices.
pub(crate) fn dist(a: &DMatrix<Complex64>, b: &DMatrix<Complex64>) -> f64 {
    (a - b).norm()
}

/// The strong order: the least-squares slope of `log err` against `log dt` over refinement
/// `levels` (`dt = 2^-level`).
pub(crate) fn strong_order_slope(levels: &[u32], err: &[f64]) -> f64 {
    let xs: Vec<f64> = levels
        .iter()
        .map(|&l| -(l as f64) * std::f64::consts::LN_2)
        .collect();
    let ys: Vec<f64> = err.iter().map(|e| e.ln()).collect();
    let n = xs.len() as f64;
    let (mx, my) = (xs.iter().sum::<f64>() / n, ys.iter().sum::<f64>() / n);
    let sxy: f64 = xs.iter().zip(&ys).map(|(x, y)| (x - mx) * (y - my)).sum();
    let sxx: f64 = xs.iter().map(|x| (x - mx).powi(2)).sum();
    sxy / sxx
}

/// Compares the ensemble mean of rho with the Lindblad solution at `checkpoints` evenly spaced
/// times. Each real and imaginary part of each matrix element must lie within
/// `sigmas` standard errors of the mean plus `bias` (the scheme's weak O(dt) error allowance).
/// Also checks unit trace and hermiticity of every trajectory at every checkpoint.
/// Returns the largest deviation as a fraction of its bound (1 = at the bound).
#[allow(clippy::too_many_arguments)]
pub(crate) fn assert_ensemble_matches_lindblad(
    model: &dyn Model,
    scheme: Scheme,
    init: &State,
    lambda: &[f64],
    dt: f64,
    steps: usize,
    traj: usize,
    checkpoints: usize,
    sigmas: f64,
    bias: f64,
) -> f64 {
    let dim = model.dim();
    let every = steps / checkpoints;
    let mut sum = vec![DMatrix::<Complex64>::zeros(dim, dim); checkpoints];
    let mut sum_sq_re = vec![DMatrix::<f64>::zeros(dim, dim); checkpoints];
    let mut sum_sq_im = vec![DMatrix::<f64>::zeros(dim, dim); checkpoints];
    let mut stepper = Stepper::new(model, scheme, dt).unwrap();
    let mut dw = vec![0.0; stepper.channels()];
    let mut dr = vec![0.0; stepper.channels()];
    for k in 0..traj {
        let mut noise = WienerNoise::new(2024, k as u64, dt);
        let mut s = init.clone();
        for step in 1..=steps {
            noise.fill(&mut dw);
            stepper
                .simulate_controls(&mut s, lambda, &dw, &mut dr)
                .unwrap();
            if step % every == 0 && step / every <= checkpoints {
                let c = step / every - 1;
                assert!(
                    (s.trace() - 1.0).abs() < 1e-10,
                    "trace {} at step {step}",
                    s.trace()
                );
                assert!(
                    s.hermiticity_error() < 1e-12,
                    "hermiticity error {}",
                    s.hermiticity_error()
                );
                let rho = s.to_density();
                sum_sq_re[c] += rho.map(|z| z.re * z.re);
                sum_sq_im[c] += rho.map(|z| z.im * z.im);
                sum[c] += rho;
            }
        }
    }
    let l = Lindblad::new(model);
    let rho0 = init.to_density();
    let n = traj as f64;
    let mut worst: f64 = 0.0;
    for c in 0..checkpoints {
        let t = ((c + 1) * every) as f64 * dt;
        let exact = l.evolve_controls(&rho0, lambda, t, ((c + 1) * every) * 4);
        for i in 0..dim {
            for j in 0..dim {
                let mean = sum[c][(i, j)] / n;
                let var_re =
                    (sum_sq_re[c][(i, j)] / n - mean.re * mean.re).max(0.0) * n / (n - 1.0);
                let var_im =
                    (sum_sq_im[c][(i, j)] / n - mean.im * mean.im).max(0.0) * n / (n - 1.0);
                let (se_re, se_im) = ((var_re / n).sqrt(), (var_im / n).sqrt());
                let (d_re, d_im) = (
                    (mean.re - exact[(i, j)].re).abs(),
                    (mean.im - exact[(i, j)].im).abs(),
                );
                assert!(
                    d_re <= sigmas * se_re + bias && d_im <= sigmas * se_im + bias,
                    "{} {:?}: element ({i},{j}) at t = {t}: mean {mean} vs Lindblad {} (s.e. {se_re:.2e}, {se_im:.2e})",
                    model.name(),
                    scheme,
                    exact[(i, j)]
                );
                for (d, se) in [(d_re, se_re), (d_im, se_im)] {
                    worst = worst.max(d / (sigmas * se + bias));
                }
            }
        }
    }
    worst
}
