//! The optimisers of training: RAdam ([`RAdam`], Liu et al., ICLR 2020) beside candle-nn's
//! AdamW ([`OptimizerKind`]), and gradient clipping at a global norm ([`clip_grad_norm`]).

use crate::error::Result;
use candle_core::backprop::GradStore;
use candle_core::{Tensor, Var};
use candle_nn::Optimizer;
use serde::{Deserialize, Serialize};

/// Hyper-parameters of [`RAdam`].
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct ParamsRAdam {
    /// Learning rate `alpha`.
    pub lr: f64,
    /// First-moment decay `beta1`.
    pub beta1: f64,
    /// Second-moment decay `beta2`.
    pub beta2: f64,
    /// Added to `sqrt(v_t)` in the adaptive step.
    pub eps: f64,
    /// Decoupled weight decay: `theta *= 1 - lr * weight_decay` before each step.
    pub weight_decay: f64,
}

impl Default for ParamsRAdam {
    /// The paper's and PyTorch's defaults: lr 1e-3, betas (0.9, 0.999), eps 1e-8, no decay.
    fn default() -> Self {
        Self {
            lr: 1e-3,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            weight_decay: 0.0,
        }
    }
}

/// Rectified Adam (Liu et al., "On the variance of the adaptive learning rate and beyond",
/// ICLR 2020, Algorithm 2). At step `t`:
///
/// ```text
/// m_t = b1 m + (1 - b1) g,   v_t = b2 v + (1 - b2) g^2,   m^_t = m_t / (1 - b1^t)
/// rho_inf = 2 / (1 - b2) - 1,   rho_t = rho_inf - 2 t b2^t / (1 - b2^t)
/// rho_t > 4:  r_t = sqrt((rho_t - 4)(rho_t - 2) rho_inf / ((rho_inf - 4)(rho_inf - 2) rho_t)),
///             theta -= lr r_t m^_t sqrt(1 - b2^t) / (sqrt(v_t) + eps)
/// else:       theta -= lr m^_t
/// ```
///
/// (the paper's threshold 4; PyTorch uses 5).
#[derive(Debug)]
pub struct RAdam {
    vars: Vec<(Var, Tensor, Tensor)>,
    step: u64,
    params: ParamsRAdam,
}

impl RAdam {
    /// The step count so far.
    pub fn steps(&self) -> u64 {
        self.step
    }
}

impl Optimizer for RAdam {
    type Config = ParamsRAdam;

    fn new(vars: Vec<Var>, params: ParamsRAdam) -> candle_core::Result<Self> {
        let vars = vars
            .into_iter()
            .filter(|v| v.dtype().is_float())
            .map(|v| {
                let m = v.zeros_like()?;
                let s = v.zeros_like()?;
                Ok((v, m, s))
            })
            .collect::<candle_core::Result<_>>()?;
        Ok(Self {
            vars,
            step: 0,
            params,
        })
    }

    fn step(&mut self, grads: &GradStore) -> candle_core::Result<()> {
        self.step += 1;
        let p = self.params;
        let t = self.step as f64;
        let bc1 = 1.0 - p.beta1.powf(t);
        let bc2 = 1.0 - p.beta2.powf(t);
        let rho_inf = 2.0 / (1.0 - p.beta2) - 1.0;
        let rho_t = rho_inf - 2.0 * t * p.beta2.powf(t) / bc2;
        let rect = if rho_t > 4.0 {
            Some(
                ((rho_t - 4.0) * (rho_t - 2.0) * rho_inf
                    / ((rho_inf - 4.0) * (rho_inf - 2.0) * rho_t))
                    .sqrt(),
            )
        } else {
            None
        };
        for (var, m, v) in self.vars.iter_mut() {
            let Some(g) = grads.get(var.as_tensor()) else {
                continue;
            };
            let theta = if p.weight_decay > 0.0 {
                (var.as_tensor() * (1.0 - p.lr * p.weight_decay))?
            } else {
                var.as_tensor().clone()
            };
            let m_new = ((&*m * p.beta1)? + (g * (1.0 - p.beta1))?)?;
            let v_new = ((&*v * p.beta2)? + (g.sqr()? * (1.0 - p.beta2))?)?;
            let m_hat = (&m_new / bc1)?;
            let update = match rect {
                Some(r) => {
                    let denom = (v_new.sqrt()? + p.eps)?;
                    ((m_hat / denom)? * (p.lr * r * bc2.sqrt()))?
                }
                None => (m_hat * p.lr)?,
            };
            var.set(&(theta - update)?)?;
            *m = m_new;
            *v = v_new;
        }
        Ok(())
    }

    fn learning_rate(&self) -> f64 {
        self.params.lr
    }

    fn set_learning_rate(&mut self, lr: f64) {
        self.params.lr = lr;
    }
}

/// Scales the gradients of `vars` in `grads` so that their global L2 norm is at most
/// `max_norm`; returns the norm before clipping.
pub fn clip_grad_norm(grads: &mut GradStore, vars: &[Var], max_norm: f64) -> Result<f64> {
    let mut sum = 0.0f64;
    for v in vars {
        if let Some(g) = grads.get(v.as_tensor()) {
            sum += g
                .sqr()?
                .sum_all()?
                .to_dtype(candle_core::DType::F64)?
                .to_scalar::<f64>()?;
        }
    }
    let norm = sum.sqrt();
    if norm > max_norm && norm.is_finite() {
        let scale = max_norm / norm;
        for v in vars {
            if let Some(g) = grads.remove(v.as_tensor()) {
                grads.insert(v.as_tensor(), (g * scale)?);
            }
        }
    }
    Ok(norm)
}

/// Which optimiser to train with.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum OptimizerKind {
    /// candle-nn's AdamW.
    AdamW,
    /// [`RAdam`], the source paper's choice.
    #[default]
    RAdam,
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    /// RAdam against the hand-computed steps of `L = |w|^2` from `w = (1, -2)`, lr 0.1: steps
    /// 1-4 are un-rectified (`rho_t` = 1.0, 2.0, 3.0, 3.997), so `w_1 = w_0 - lr g = (0.8, -1.6)`;
    /// step 5 (`rho_5` = 4.996) is the first rectified one. The values were computed with an
    /// independent scalar script of the paper's Algorithm 2.
    #[test]
    fn radam_matches_hand_computed_steps() {
        let w = Var::new(&[1.0f32, -2.0], &Device::Cpu).unwrap();
        let mut opt = RAdam::new(
            vec![w.clone()],
            ParamsRAdam {
                lr: 0.1,
                ..ParamsRAdam::default()
            },
        )
        .unwrap();
        let expect = [
            (1, [0.8, -1.6]),
            (4, [0.32282963331003045, -0.6456592666200609]),
            (5, [0.3212968315684456, -0.6441264647992041]),
            (6, [0.31909110651202366, -0.6419203009636433]),
        ];
        let mut k = 0;
        for t in 1..=6u64 {
            let loss = w.as_tensor().sqr().unwrap().sum_all().unwrap();
            opt.backward_step(&loss).unwrap();
            assert_eq!(opt.steps(), t);
            if expect[k].0 == t {
                let got: Vec<f32> = w.as_tensor().to_vec1().unwrap();
                for (g, e) in got.iter().zip(expect[k].1) {
                    assert!(
                        (*g as f64 - e).abs() < 1e-6,
                        "step {t}: {got:?} vs {:?}",
                        expect[k].1
                    );
                }
                k += 1;
            }
        }
        assert_eq!(k, expect.len());
    }

    #[test]
    fn clipping_scales_to_the_global_norm() {
        let a = Var::new(&[3.0f32], &Device::Cpu).unwrap();
        let b = Var::new(&[4.0f32], &Device::Cpu).unwrap();
        // L = a^2 / 2 + b^2 / 2: gradients (3, 4), global norm 5.
        let loss = ((a.as_tensor().sqr().unwrap() + b.as_tensor().sqr().unwrap()).unwrap() * 0.5)
            .unwrap()
            .sum_all()
            .unwrap();
        let mut g = loss.backward().unwrap();
        let vars = vec![a.clone(), b.clone()];
        let n = clip_grad_norm(&mut g, &vars, 1.0).unwrap();
        assert!((n - 5.0).abs() < 1e-6);
        let ga: Vec<f32> = g.get(a.as_tensor()).unwrap().to_vec1().unwrap();
        let gb: Vec<f32> = g.get(b.as_tensor()).unwrap().to_vec1().unwrap();
        assert!((ga[0] - 0.6).abs() < 1e-6 && (gb[0] - 0.8).abs() < 1e-6);
        // Below the threshold nothing changes.
        let n2 = clip_grad_norm(&mut g, &vars, 10.0).unwrap();
        assert!((n2 - 1.0).abs() < 1e-6);
        let ga: Vec<f32> = g.get(a.as_tensor()).unwrap().to_vec1().unwrap();
        assert!((ga[0] - 0.6).abs() < 1e-6);
    }
}
