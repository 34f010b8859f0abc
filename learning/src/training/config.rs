//! The hyper-parameters of supervised training ([`TrainConfig`]) and where it runs
//! ([`TrainDevice`]).

use super::optim::OptimizerKind;
use crate::error::{LearningError, Result};
use candle_core::Device;
use serde::{Deserialize, Serialize};

/// Where training runs.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum TrainDevice {
    /// The CPU (the default, and what the tests use).
    #[default]
    Cpu,
    /// CUDA GPU number `n`: needs a build with the `cuda` feature and an NVIDIA GPU.
    Cuda(usize),
}

impl TrainDevice {
    /// The candle device; an error naming what is missing when CUDA is not available.
    pub fn device(self) -> Result<Device> {
        match self {
            TrainDevice::Cpu => Ok(Device::Cpu),
            TrainDevice::Cuda(n) => Device::new_cuda(n).map_err(|e| {
                LearningError::Config(format!(
                    "CUDA device {n} is not available ({e}); build with `--features cuda` on a machine with the CUDA toolkit and an NVIDIA GPU"
                ))
            }),
        }
    }
}

impl std::str::FromStr for TrainDevice {
    type Err = LearningError;

    /// `cpu`, `cuda` (GPU 0) or `cuda:N`.
    fn from_str(s: &str) -> Result<Self> {
        match s {
            "cpu" => Ok(TrainDevice::Cpu),
            "cuda" => Ok(TrainDevice::Cuda(0)),
            _ => s
                .strip_prefix("cuda:")
                .and_then(|n| n.parse().ok())
                .map(TrainDevice::Cuda)
                .ok_or_else(|| {
                    LearningError::Config(format!(
                        "unknown device {s:?} (expected cpu, cuda or cuda:N)"
                    ))
                }),
        }
    }
}

/// Training hyper-parameters (defaults after the source paper: RAdam, lr 1e-3, 100 epochs,
/// early stopping on validation loss, clipping at norm 1).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TrainConfig {
    /// Optimiser. Default RAdam.
    pub optimizer: OptimizerKind,
    /// Learning rate. Default 1e-3.
    pub lr: f64,
    /// Decoupled weight decay. Default 0.
    pub weight_decay: f64,
    /// Samples per batch ([`TrainNet::samples`](super::TrainNet::samples): trajectories for the
    /// transformer, (trajectory, step) pairs for the recurrent networks). Default 32.
    pub batch_size: usize,
    /// Most epochs. Default 100.
    pub epochs: usize,
    /// Stop after this many epochs without a better validation loss. Default 5.
    pub patience: usize,
    /// Fraction of trajectories held out for validation (the last ones). Default 0.1.
    pub val_fraction: f64,
    /// Global gradient-norm clip. Default 1.
    pub clip_norm: f64,
    /// Weight of the cross-entropy to the teacher's bins. Default 1.
    pub cross_entropy_weight: f64,
    /// Weight of the fidelity loss ([`crate::training::fidelity_loss`]) added to the
    /// objective; 0 (the default) leaves it out.
    pub fidelity_weight: f64,
    /// Weight of the regret loss against the optimum ([`crate::training::regret_loss`]) added
    /// to the objective; 0 (the default) leaves it out.
    pub regret_weight: f64,
    /// Weight of the rotation loss ([`crate::training::rotation_loss`]: the reduced fidelity
    /// each decision's held rotation gives up against the best bin, in the data's filter
    /// state) added to the objective; any stride, the qubit or the qubit and a cavity mode. 0
    /// (the default) leaves it out.
    pub rotation_weight: f64,
    /// Weight of the anchor: the cross-entropy to the bins of the controls the data applied.
    /// On data the network drove itself it keeps the network near the policy that drove
    /// (a trust region for the regret loss, whose gradient is small and leaves most of the
    /// network's behaviour unconstrained). 0 (the default) leaves it out.
    pub anchor_weight: f64,
    /// Feed the transformer's decoder its own previous controls instead of the data's: the
    /// argmax bins of a forward pass without gradient, shifted right, repeated this many times
    /// (pass `k` is exact for the last `k` controls), before the pass that is trained. A
    /// network trained on another policy's controls learns to lean on them (they carry that
    /// policy's knowledge of the state) and drifts in closed loop, where it reads its own.
    /// Default 0 (the data's applied controls).
    pub own_tokens: usize,
    /// Shards of each batch whose gradients are computed at once, each on its own thread,
    /// and summed in shard order (data parallelism; the result depends on the shards, not on
    /// the threads). Above 1, `threads` is not used for the steps. Default 1.
    pub shards: usize,
    /// Seed of the batch order. Default 0.
    pub seed: u64,
    /// Threads of the training pool. Default 1.
    pub threads: usize,
    /// Stop after this many seconds of training (checked after each step). Default none.
    pub max_seconds: Option<f64>,
    /// Stop after this many optimiser steps (deterministic, unlike `max_seconds`). Default
    /// none.
    pub max_steps: Option<u64>,
    /// Evaluate (and maybe stop) every this many optimiser steps as well as after each epoch;
    /// 0: after epochs only. Default 0.
    pub eval_every: usize,
    /// Show a progress bar on stderr. Default false.
    pub progress: bool,
    /// Where to train. Default the CPU.
    #[serde(default)]
    pub device: TrainDevice,
}

impl Default for TrainConfig {
    fn default() -> Self {
        Self {
            optimizer: OptimizerKind::RAdam,
            lr: 1e-3,
            weight_decay: 0.0,
            batch_size: 32,
            epochs: 100,
            patience: 5,
            val_fraction: 0.1,
            clip_norm: 1.0,
            cross_entropy_weight: 1.0,
            fidelity_weight: 0.0,
            regret_weight: 0.0,
            rotation_weight: 0.0,
            anchor_weight: 0.0,
            own_tokens: 0,
            shards: 1,
            seed: 0,
            threads: 1,
            max_seconds: None,
            max_steps: None,
            eval_every: 0,
            progress: false,
            device: TrainDevice::Cpu,
        }
    }
}

/// A training objective: the weights of its terms, and what the transformer's decoder reads.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Loss {
    /// The cross-entropy to the teacher's bins.
    pub cross_entropy: f64,
    /// The fidelity loss through the simulated next state.
    pub fidelity: f64,
    /// The regret loss against the optimum.
    pub regret: f64,
    /// The rotation loss (the greedy rule's objective per bin).
    pub rotation: f64,
    /// The cross-entropy to the bins of the controls the data applied (the driver's).
    pub anchor: f64,
    /// Passes of the network's own argmax fed back as its decoder tokens (0: the data's
    /// applied controls); see [`TrainConfig::own_tokens`].
    pub own_tokens: usize,
}

impl Loss {
    /// The cross-entropy alone.
    pub const CROSS_ENTROPY: Loss = Loss {
        cross_entropy: 1.0,
        fidelity: 0.0,
        regret: 0.0,
        rotation: 0.0,
        anchor: 0.0,
        own_tokens: 0,
    };

    /// Whether the objective has any term beside the cross-entropy.
    pub fn beyond_cross_entropy(&self) -> bool {
        self.fidelity != 0.0 || self.regret != 0.0 || self.anchor != 0.0 || self.rotation != 0.0
    }

    /// Whether the objective has a term built for stride 1 only (the fidelity, regret and
    /// anchor losses; the cross-entropy and the rotation loss take any stride).
    pub fn needs_stride_one(&self) -> bool {
        self.fidelity != 0.0 || self.regret != 0.0 || self.anchor != 0.0
    }

    /// An error unless every weight is finite and non-negative and one is positive.
    pub fn validate(&self) -> Result<()> {
        for (what, w) in [
            ("cross_entropy_weight", self.cross_entropy),
            ("fidelity_weight", self.fidelity),
            ("regret_weight", self.regret),
            ("rotation_weight", self.rotation),
            ("anchor_weight", self.anchor),
        ] {
            if !(w.is_finite() && w >= 0.0) {
                return Err(LearningError::Config(format!(
                    "{what} must be finite and non-negative, got {w}"
                )));
            }
        }
        if self.cross_entropy + self.fidelity + self.regret + self.rotation + self.anchor <= 0.0 {
            return Err(LearningError::Config(
                "every loss weight is 0: the objective is empty".into(),
            ));
        }
        Ok(())
    }
}

impl TrainConfig {
    /// The weights of the training objective.
    pub fn loss(&self) -> Loss {
        Loss {
            cross_entropy: self.cross_entropy_weight,
            fidelity: self.fidelity_weight,
            regret: self.regret_weight,
            rotation: self.rotation_weight,
            anchor: self.anchor_weight,
            own_tokens: self.own_tokens,
        }
    }

    /// The weights of the validation loss (early stopping, the best checkpoint): the
    /// cross-entropy where training uses it, else the training objective.
    pub fn validation_loss(&self) -> Loss {
        if self.cross_entropy_weight > 0.0 {
            Loss::CROSS_ENTROPY
        } else {
            self.loss()
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn devices_parse_and_cuda_without_the_feature_is_a_clear_error() {
        assert_eq!("cpu".parse::<TrainDevice>().unwrap(), TrainDevice::Cpu);
        assert_eq!("cuda".parse::<TrainDevice>().unwrap(), TrainDevice::Cuda(0));
        assert_eq!(
            "cuda:2".parse::<TrainDevice>().unwrap(),
            TrainDevice::Cuda(2)
        );
        assert!("gpu".parse::<TrainDevice>().is_err());
        assert!("cuda:x".parse::<TrainDevice>().is_err());
        if !candle_core::utils::cuda_is_available() {
            let e = TrainDevice::Cuda(0).device().unwrap_err().to_string();
            assert!(e.contains("--features cuda"), "{e}");
        }
    }
}
