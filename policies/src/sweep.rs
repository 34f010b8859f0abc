//! The linear sweep, the adiabatic baseline of ground-state preparation on the Ising chain
//! (docs/physics.md, system 3): interval `j` of `steps` holds
//! `lambda_j = lambda_0 + (lambda_T - lambda_0) j / steps`, so interval 0 holds `lambda_0` and
//! the control reaches `lambda_T` at the end (open loop; the record is ignored).

use crate::{Observation, Policy, PolicyError, Result};
use physics::{EpisodeSpec, ModelSpec};

/// The linear sweep from `lambda_0` to `lambda_T` of the episode's chain.
#[derive(Clone, Debug, Default)]
pub struct Sweep {
    episode: Option<(f64, f64, usize, f64, f64)>,
}

impl Sweep {
    /// The sweep policy.
    pub fn new() -> Self {
        Self::default()
    }

    /// The control held over interval `j` of an episode of `steps` intervals.
    pub fn control(lambda_0: f64, lambda_t: f64, steps: usize, j: usize) -> f64 {
        if j >= steps {
            lambda_t
        } else {
            lambda_0 + (lambda_t - lambda_0) * j as f64 / steps as f64
        }
    }
}

impl Policy for Sweep {
    fn name(&self) -> &str {
        "sweep"
    }

    fn reset(&mut self, spec: &EpisodeSpec) -> Result<()> {
        self.episode = None;
        spec.validate()?;
        let ModelSpec::Ising(p) = &spec.model else {
            return Err(PolicyError::Unsupported {
                policy: "sweep".into(),
                reason: format!(
                    "sweeps lambda_0 -> lambda_T of the ising chain, got {}",
                    spec.model.name()
                ),
            });
        };
        self.episode = Some((
            p.lambda_0,
            p.lambda_t,
            spec.steps,
            spec.lambda_min,
            spec.lambda_max,
        ));
        Ok(())
    }

    fn act(&mut self, obs: &Observation<'_>) -> Result<f64> {
        let (l0, lt, steps, lo, hi) = self
            .episode
            .ok_or_else(|| PolicyError::NotReset("sweep".into()))?;
        Ok(Self::control(l0, lt, steps, obs.step as usize + 1).clamp(lo, hi))
    }
}

impl crate::registry::Analytic for Sweep {
    type Config = ();
    const NAME: &'static str = "sweep";
    fn parse(value: Option<&str>) -> std::result::Result<(), String> {
        crate::registry::no_value(Self::NAME, value)
    }
    fn value(_: &()) -> Option<String> {
        None
    }
    fn from_config(_: ()) -> Self {
        Sweep::new()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::episode::run_episode;
    use nalgebra::{DMatrix, DVector};
    use num_complex::Complex64;
    use physics::models::IsingParams;
    use physics::operators::{on_site, sigma_x, sigma_z};
    use physics::{Scheme, State, StateData, TargetSpec, WienerNoise, spectrum};

    type C = Complex64;

    /// The sweep's final energy against a dense SSE loop written out here: Kronecker-product
    /// operators, `M = 1 + dt (-i H - c^2 / 2) + c dy + c^2 (dy^2 - dt) / 2` with the Hermitian
    /// `c = sqrt(kappa) sum sz`, `dy = 2 <c> dt + dW` from the simulator's noise streams, the
    /// control of interval `j` computed from the formula, and `<H(lambda_T)>` at the end.
    #[test]
    fn sweep_energy_matches_a_dense_sse_loop() {
        let p = IsingParams {
            n: 3,
            ..IsingParams::default()
        };
        let n = p.n;
        let dim = 1 << n;
        let dense = |op: &physics::SparseOp| op.to_dense();
        let mut sx_sum = DMatrix::<C>::zeros(dim, dim);
        let mut sz_sum = DMatrix::<C>::zeros(dim, dim);
        let mut xx = DMatrix::<C>::zeros(dim, dim);
        for i in 0..n {
            sx_sum += dense(&on_site(&sigma_x(), i, n));
            sz_sum += dense(&on_site(&sigma_z(), i, n));
            if i + 1 < n {
                xx += dense(&on_site(&sigma_x(), i, n)) * dense(&on_site(&sigma_x(), i + 1, n));
            }
        }
        let h = |l: f64| &sz_sum * C::from(l) + &xx * C::from(p.g) + &sx_sum * C::from(p.h);
        let c = &sz_sum * C::from(p.kappa.sqrt());
        let c2 = &c * &c;
        let model = physics::ModelSpec::Ising(p.clone()).build().unwrap();
        let psi0 = spectrum::ground_state(model.as_ref(), p.lambda_0)
            .unwrap()
            .ground_state;
        let steps = 400;
        let dt = p.duration / steps as f64;
        let spec = EpisodeSpec {
            model: physics::ModelSpec::Ising(p.clone()),
            scheme: Scheme::Sse,
            dt,
            steps,
            seed: 4,
            episode: 2,
            initial: StateData::from_state(&State::Pure(psi0.clone())),
            target: TargetSpec::Pure {
                re: vec![1.0; 1].into_iter().chain(vec![0.0; dim - 1]).collect(),
                im: vec![0.0; dim],
            },
            lambda_min: -20.0,
            lambda_max: 20.0,
            initial_control: p.lambda_0,
            delay_steps: 0,
            detector_bandwidth: 0.0,
            more_controls: Vec::new(),
            target_follows_drift: false,
        };
        let run = run_episode(&spec, &mut Sweep::new()).unwrap();
        let mut noise = WienerNoise::new(4, 2, dt);
        let mut dw = [0.0];
        let mut psi: DVector<C> = psi0;
        let id = DMatrix::<C>::identity(dim, dim);
        for j in 0..steps {
            let l = p.lambda_0 + (p.lambda_t - p.lambda_0) * j as f64 / steps as f64;
            noise.fill(&mut dw);
            let mean_c = (psi.adjoint() * &c * &psi)[(0, 0)].re;
            let dy = 2.0 * mean_c * dt + dw[0];
            let m = &id
                + (h(l) * C::new(0.0, -1.0) - &c2 * C::from(0.5)) * C::from(dt)
                + &c * C::from(dy)
                + &c2 * C::from(0.5 * (dy * dy - dt));
            psi = &m * psi;
            let norm = psi.norm();
            psi.unscale_mut(norm);
        }
        let e = (psi.adjoint() * h(p.lambda_t) * &psi)[(0, 0)].re;
        assert!(
            (run.final_energy() - e).abs() < 1e-9 * e.abs().max(1.0),
            "sweep {} vs dense {e}",
            run.final_energy()
        );
        assert_eq!(run.controls[steps - 1], p.lambda_t);
    }

    #[test]
    fn sweep_needs_the_chain() {
        let spec = EpisodeSpec {
            model: physics::ModelSpec::Qubit(Default::default()),
            scheme: Scheme::Rouchon,
            dt: 0.03,
            steps: 3,
            seed: 0,
            episode: 0,
            initial: StateData::from_state(&State::from_bloch([0.0, 0.0, 1.0]).unwrap()),
            target: TargetSpec::Bloch([0.0, 1.0, 0.0]),
            lambda_min: -4.0,
            lambda_max: 4.0,
            initial_control: 0.0,
            delay_steps: 0,
            detector_bandwidth: 0.0,
            more_controls: Vec::new(),
            target_follows_drift: false,
        };
        assert!(Sweep::new().reset(&spec).is_err());
    }
}
