//! Gauss-Hermite quadrature for the standard normal distribution (the record's noise).

use nalgebra::{DMatrix, SymmetricEigen};

/// `n` nodes `x_j` and weights `w_j` with `sum_j w_j f(x_j) = E[f(X)]`, `X ~ N(0, 1)`, exact for
/// polynomials of degree `< 2n` (Golub-Welsch: the eigenvalues of the Jacobi matrix of the
/// probabilists' Hermite polynomials, off-diagonal `sqrt(k)`, and the squared first
/// components of its eigenvectors). Sorted by node.
pub fn gauss_hermite(n: usize) -> Vec<(f64, f64)> {
    let n = n.max(1);
    let mut jacobi = DMatrix::<f64>::zeros(n, n);
    for k in 1..n {
        let b = (k as f64).sqrt();
        jacobi[(k - 1, k)] = b;
        jacobi[(k, k - 1)] = b;
    }
    let eig = SymmetricEigen::new(jacobi);
    let mut out: Vec<(f64, f64)> = (0..n)
        .map(|j| {
            let v0 = eig.eigenvectors[(0, j)];
            (eig.eigenvalues[j], v0 * v0)
        })
        .collect();
    out.sort_by(|a, b| a.0.total_cmp(&b.0));
    // Symmetrise: the rule is symmetric about 0, the eigen-solver's rounding not quite.
    for j in 0..n / 2 {
        let (a, b) = (out[j], out[n - 1 - j]);
        let (x, w) = ((b.0 - a.0) / 2.0, (a.1 + b.1) / 2.0);
        out[j] = (-x, w);
        out[n - 1 - j] = (x, w);
    }
    if n % 2 == 1 {
        out[n / 2].0 = 0.0;
    }
    let total: f64 = out.iter().map(|p| p.1).sum();
    out.iter_mut().for_each(|p| p.1 /= total);
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_rule_integrates_the_normal_moments_exactly() {
        // E[X^2k] = (2k - 1)!!, odd moments 0.
        let double_factorial = |k: u32| (1..=k).map(|i| (2 * i - 1) as f64).product::<f64>();
        for n in [1, 2, 3, 5, 7, 9] {
            let rule = gauss_hermite(n);
            assert_eq!(rule.len(), n);
            for degree in 0..(2 * n as u32) {
                let got: f64 = rule.iter().map(|(x, w)| w * x.powi(degree as i32)).sum();
                let want = if degree % 2 == 1 {
                    0.0
                } else {
                    double_factorial(degree / 2)
                };
                assert!(
                    (got - want).abs() < 1e-10 * want.max(1.0),
                    "n {n}, degree {degree}: {got} vs {want}"
                );
            }
        }
        // Three nodes: 0 and +-sqrt(3), weights 2/3 and 1/6.
        let r = gauss_hermite(3);
        assert!((r[2].0 - 3f64.sqrt()).abs() < 1e-12 && (r[1].1 - 2.0 / 3.0).abs() < 1e-12);
    }
}
