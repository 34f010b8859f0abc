//! Mixed-field Ising chain with a collective measurement (docs/physics.md, system 3), open chain,
//! Pauli operators: `H(lambda) = lambda sum_i sz_i + g sum_{i<N} sx_i sx_{i+1} + h sum_i sx_i`,
//! `c = s_N sqrt(kappa) e^{-i phi} sum_i sz_i` with the normalisation `s_N` of
//! [`MeasurementNorm`]. Spin `i` is tensor factor `i` (spin 0 on the slowest index), so basis
//! index bit `N-1-i` is spin `i`, bit value 0 meaning `sz = +1`.

use super::{Channel, Model, channel_prefactor, check_eta, check_finite, check_rate};
use crate::error::{PhysicsError, Result};
use crate::sparse::SparseOp;
use num_complex::Complex64;
use serde::{Deserialize, Serialize};

/// Largest chain accepted.
pub const MAX_SPINS: usize = 12;

/// Normalisation `s_N` of the collective measurement operator `s_N sqrt(kappa) sum_i sz_i`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum MeasurementNorm {
    /// `s_N = 1`: the source paper's normalisation (the measurement rate grows as N^2).
    #[default]
    Collective,
    /// `s_N = 1/sqrt(N)`: kappa is a rate per spin.
    PerSpin,
    /// `s_N = 1/N`: the mean magnetisation is measured.
    Mean,
}

impl MeasurementNorm {
    /// The factor `s_N` for `n` spins.
    pub fn factor(self, n: usize) -> f64 {
        match self {
            MeasurementNorm::Collective => 1.0,
            MeasurementNorm::PerSpin => 1.0 / (n as f64).sqrt(),
            MeasurementNorm::Mean => 1.0 / n as f64,
        }
    }
}

/// Parameters of the Ising chain.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct IsingParams {
    /// Number of spins `N` in 1..=12.
    pub n: usize,
    /// Nearest-neighbour `sx sx` coupling `g`.
    pub g: f64,
    /// Longitudinal (x) field `h`.
    pub h: f64,
    /// Measurement strength `kappa`.
    pub kappa: f64,
    /// Detection efficiency (1 for the pure-state stepper).
    pub eta: f64,
    /// Local-oscillator phase `phi`.
    pub phi: f64,
    /// Normalisation of the collective measurement.
    pub norm: MeasurementNorm,
    /// Initial control `lambda_0` (the initial state is the ground state of `H(lambda_0)`).
    pub lambda_0: f64,
    /// Final control `lambda_T`, whose Hamiltonian defines the target energy.
    pub lambda_t: f64,
    /// Protocol duration `T`.
    pub duration: f64,
}

/// The source paper's coupling `g = 6.07`; the other parameters are multiples of it.
pub const PAPER_G: f64 = 6.07;

impl Default for IsingParams {
    /// The source paper's Table II scenario with N = 4: g = 6.07, h = 1.19 g, kappa = 0.148 g,
    /// lambda_0 = -0.097 g, lambda_T = 1.27 g, g T = 5.56, eta = 1.
    fn default() -> Self {
        let g = PAPER_G;
        Self {
            n: 4,
            g,
            h: 1.19 * g,
            kappa: 0.148 * g,
            eta: 1.0,
            phi: 0.0,
            norm: MeasurementNorm::Collective,
            lambda_0: -0.097 * g,
            lambda_t: 1.27 * g,
            duration: 5.56 / g,
        }
    }
}

impl IsingParams {
    /// Checks every parameter: `n` in `1..=`[`MAX_SPINS`], finite couplings, fields and
    /// controls, `kappa >= 0`, `eta` in (0, 1], `duration >= 0`.
    pub fn validate(&self) -> Result<()> {
        if !(1..=MAX_SPINS).contains(&self.n) {
            return Err(PhysicsError::InvalidParameter {
                name: "n",
                value: self.n as f64,
                reason: "chain length must lie in 1..=12",
            });
        }
        check_finite("g", self.g)?;
        check_finite("h", self.h)?;
        check_rate("kappa", self.kappa)?;
        check_eta(self.eta)?;
        check_finite("phi", self.phi)?;
        check_finite("lambda_0", self.lambda_0)?;
        check_finite("lambda_t", self.lambda_t)?;
        check_rate("duration", self.duration)
    }
}

/// The Ising chain with its operators built.
#[derive(Clone, Debug)]
pub struct IsingChain {
    params: IsingParams,
    h_drift: SparseOp,
    h_control: SparseOp,
    channels: Vec<Channel>,
    observables: Vec<(String, SparseOp)>,
}

fn real(v: f64) -> Complex64 {
    Complex64::new(v, 0.0)
}

/// `sum_i sz_i` as a diagonal, for `n` spins.
fn total_sz(n: usize) -> Vec<Complex64> {
    (0..1usize << n)
        .map(|b| real(n as f64 - 2.0 * b.count_ones() as f64))
        .collect()
}

impl IsingChain {
    /// Validates `params` and builds the operators directly in sparse form.
    pub fn new(params: IsingParams) -> Result<Self> {
        params.validate()?;
        let n = params.n;
        let dim = 1usize << n;
        let bit = |i: usize| 1usize << (n - 1 - i);
        // g sum sx_i sx_{i+1} + h sum sx_i: bit flips.
        let mut drift = Vec::with_capacity(dim * (2 * n));
        for b in 0..dim {
            for i in 0..n {
                drift.push((b ^ bit(i), b, real(params.h)));
                if i + 1 < n {
                    drift.push((b ^ bit(i) ^ bit(i + 1), b, real(params.g)));
                }
            }
        }
        let h_drift = SparseOp::from_triplets(dim, drift);
        let sz_total = total_sz(n);
        let h_control = SparseOp::diagonal(&sz_total);
        let pref = channel_prefactor(params.kappa, params.phi) * params.norm.factor(n);
        let op = SparseOp::diagonal(&sz_total.iter().map(|z| z * pref).collect::<Vec<_>>());
        let inv_n = 1.0 / n as f64;
        let mean_sx = SparseOp::from_triplets(
            dim,
            (0..dim).flat_map(|b| (0..n).map(move |i| (b ^ bit(i), b, real(inv_n)))),
        );
        let mean_sy = SparseOp::from_triplets(
            dim,
            (0..dim).flat_map(|b| {
                (0..n).map(move |i| {
                    // sy|0> = i|1>, sy|1> = -i|0>.
                    let s = if b & bit(i) == 0 { 1.0 } else { -1.0 };
                    (b ^ bit(i), b, Complex64::new(0.0, s * inv_n))
                })
            }),
        );
        let mean_sz = SparseOp::diagonal(&sz_total.iter().map(|z| z * inv_n).collect::<Vec<_>>());
        Ok(Self {
            h_drift,
            h_control,
            channels: vec![Channel {
                op,
                eta: params.eta,
            }],
            observables: vec![
                ("sx".into(), mean_sx),
                ("sy".into(), mean_sy),
                ("sz".into(), mean_sz),
            ],
            params,
        })
    }

    /// The parameters.
    pub fn params(&self) -> &IsingParams {
        &self.params
    }
}

impl Model for IsingChain {
    fn name(&self) -> &str {
        "ising"
    }
    fn dim(&self) -> usize {
        1 << self.params.n
    }
    fn h_drift(&self) -> &SparseOp {
        &self.h_drift
    }
    fn h_control(&self) -> &SparseOp {
        &self.h_control
    }
    fn channels(&self) -> &[Channel] {
        &self.channels
    }
    fn observables(&self) -> &[(String, SparseOp)] {
        &self.observables
    }
    fn energy_control(&self) -> Option<f64> {
        Some(self.params.lambda_t)
    }
    fn has_qubit(&self) -> bool {
        self.params.n == 1
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::operators::{on_site, sigma_x, sigma_y, sigma_z};

    #[test]
    fn sparse_construction_matches_kronecker_products() {
        let p = IsingParams {
            n: 3,
            g: 1.3,
            h: -0.4,
            kappa: 0.5,
            ..Default::default()
        };
        let m = IsingChain::new(p.clone()).unwrap();
        let n = p.n;
        let mut h = SparseOp::zeros(8);
        for i in 0..n {
            h = h.add_scaled(&on_site(&sigma_z(), i, n), real(0.8));
            h = h.add_scaled(&on_site(&sigma_x(), i, n), real(p.h));
            if i + 1 < n {
                h = h.add_scaled(
                    &on_site(&sigma_x(), i, n).mul(&on_site(&sigma_x(), i + 1, n)),
                    real(p.g),
                );
            }
        }
        assert!((m.hamiltonian(0.8).to_dense() - h.to_dense()).norm() < 1e-13);
        let sy_mean = (0..n).fold(SparseOp::zeros(8), |acc, i| {
            acc.add_scaled(&on_site(&sigma_y(), i, n), real(1.0 / 3.0))
        });
        assert!((m.observables()[1].1.to_dense() - sy_mean.to_dense()).norm() < 1e-14);
    }

    #[test]
    fn rejects_out_of_range_chain() {
        assert!(
            IsingChain::new(IsingParams {
                n: 0,
                ..Default::default()
            })
            .is_err()
        );
        assert!(
            IsingChain::new(IsingParams {
                n: 13,
                ..Default::default()
            })
            .is_err()
        );
        assert!(
            IsingChain::new(IsingParams {
                kappa: -1.0,
                ..Default::default()
            })
            .is_err()
        );
    }

    #[test]
    fn normalisations_scale_the_channel() {
        for (norm, f) in [
            (MeasurementNorm::Collective, 1.0),
            (MeasurementNorm::PerSpin, 0.5),
            (MeasurementNorm::Mean, 0.25),
        ] {
            let m = IsingChain::new(IsingParams {
                n: 4,
                kappa: 1.0,
                norm,
                ..Default::default()
            })
            .unwrap();
            let c = m.channels()[0].op.to_dense();
            assert!((c[(0, 0)].re - 4.0 * f).abs() < 1e-14);
        }
    }
}
