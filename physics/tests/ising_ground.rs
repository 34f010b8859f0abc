//! Exact ground energies of the mixed-field Ising chain at the paper's parameters
//! (docs/physics.md): E_0 / g = -6.5199 (N = 4), -9.7841 (N = 6), -13.0400 (N = 8) for H(lambda_T),
//! to 1e-4 (the reference values are rounded to 4 decimals).

use physics::models::{IsingChain, IsingParams, PAPER_G};
use physics::{Model, spectrum};

#[test]
fn paper_ground_energies() {
    for (n, want) in [(4, -6.5199), (6, -9.7841), (8, -13.0400)] {
        let chain = IsingChain::new(IsingParams {
            n,
            ..Default::default()
        })
        .unwrap();
        let s = spectrum::ground_state(&chain, chain.params().lambda_t).unwrap();
        let got = s.ground_energy / PAPER_G;
        eprintln!("N = {n}: E0/g = {got:.5}, gap/g = {:.5}", s.gap / PAPER_G);
        assert!(
            (got - want).abs() < 1e-4,
            "N = {n}: E0/g = {got}, want {want}"
        );
        assert!(s.gap > 0.0);
        // The ground state is an eigenvector: |H psi - E0 psi| small.
        let h = chain.hamiltonian(chain.params().lambda_t);
        let r = (h.mul_vec(&s.ground_state)
            - &s.ground_state * num_complex::Complex64::new(s.ground_energy, 0.0))
        .norm();
        assert!(r < 1e-9 * s.ground_energy.abs(), "residual {r}");
    }
}

#[test]
fn lanczos_handles_the_largest_chain() {
    // N = 12 (dim 4096) goes through Lanczos; its energy per bond must lie between the
    // N = 8 and N = 10 values' trend: check it against a dense N = 10 result extrapolated
    // linearly in N, within 0.5%, and that the residual is small.
    let e = |n| {
        let chain = IsingChain::new(IsingParams {
            n,
            ..Default::default()
        })
        .unwrap();
        let s = spectrum::ground_state(&chain, chain.params().lambda_t).unwrap();
        let h = chain.hamiltonian(chain.params().lambda_t);
        let r = (h.mul_vec(&s.ground_state)
            - &s.ground_state * num_complex::Complex64::new(s.ground_energy, 0.0))
        .norm();
        assert!(r < 1e-6 * s.ground_energy.abs(), "N = {n}: residual {r}");
        s.ground_energy
    };
    let (e8, e10, e12) = (e(8), e(10), e(12));
    let extrapolated = e10 + (e10 - e8);
    assert!(
        ((e12 - extrapolated) / e12).abs() < 5e-3,
        "E12 {e12} vs linear extrapolation {extrapolated}"
    );
}
