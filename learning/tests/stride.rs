//! A transformer of stride `s` (`ModelConfig::stride`): one encoder token per `s` record
//! increments (their sum), one decision per token at steps `s - 1, 2 s - 1, ...`, held in
//! between. The policy's decisions and logits equal the full candle forward pass on the
//! summed tokens, with the decoder fed the bins of the held decisions; the training batch
//! builds the same tokens from a dataset, with the mean of the teacher's controls over each
//! held stride as the target.

use candle_core::{DType, Device, Tensor};
use candle_nn::VarMap;
use learning::dataset::generate;
use learning::training::batch;
use learning::training::init::seeded_var_builder;
use learning::{DatasetConfig, FastNet, ModelConfig, PolicyNet, TransformerPolicy};
use physics::models::{ModelSpec, QubitParams};
use physics::{EpisodeSpec, Scheme, State, StateData, TargetSpec};
use policies::{Observation, Policy};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

const STRIDE: usize = 3;
const STEPS: usize = 20;

fn spec() -> EpisodeSpec {
    EpisodeSpec {
        model: ModelSpec::Qubit(QubitParams::default()),
        scheme: Scheme::Rouchon,
        dt: 0.03,
        steps: STEPS,
        seed: 1,
        episode: 0,
        initial: StateData::from_state(&State::from_bloch([0.3, -0.2, 0.5]).unwrap()),
        target: TargetSpec::Bloch([0.0, 1.0, 0.0]),
        lambda_min: -4.0,
        lambda_max: 4.0,
        initial_control: 0.5,
        delay_steps: 0,
        detector_bandwidth: 0.0,
        more_controls: Vec::new(),
        target_follows_drift: false,
    }
}

#[test]
fn strided_policy_equals_the_forward_pass_on_summed_tokens() {
    let cfg = ModelConfig {
        stride: STRIDE,
        context: 8,
        ..ModelConfig::tiny()
    };
    let vm = VarMap::new();
    let net = PolicyNet::new(&cfg, seeded_var_builder(&vm, 5, DType::F32, &Device::Cpu)).unwrap();
    let mut policy = TransformerPolicy::new(FastNet::from_varmap(&cfg, &vm).unwrap());
    let spec = spec();
    policy.reset(&spec).unwrap();
    let rho0 = learning::dataset::rho_features(&spec.initial.to_state().unwrap()).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(9);
    let dr: Vec<f64> = (0..STEPS)
        .map(|_| 0.2 * Distribution::<f64>::sample(&StandardNormal, &mut rng))
        .collect();
    let bins = cfg.bins;
    let (mut tokens, mut prev) = (Vec::<f32>::new(), vec![bins.count as u32]);
    let mut applied = spec.initial_control;
    let mut held = spec.initial_control;
    let mut decisions = 0;
    for (k, &d) in dr.iter().enumerate() {
        let control = policy
            .act(&Observation {
                step: k as u64,
                dr: &[d],
                applied: applied.into(),
            })
            .unwrap();
        if (k + 1) % STRIDE != 0 {
            assert_eq!(control, held, "step {k} holds the last decision");
        } else {
            let j = k / STRIDE;
            let sum: f64 = dr[j * STRIDE..=k].iter().sum();
            tokens.push(sum as f32);
            let t = tokens.len();
            let logits = net
                .forward(
                    &Tensor::from_vec(rho0.to_vec(), (1, 8), &Device::Cpu).unwrap(),
                    &Tensor::from_vec(tokens.clone(), (1, t), &Device::Cpu).unwrap(),
                    &Tensor::from_vec(prev.clone(), (1, t), &Device::Cpu).unwrap(),
                )
                .unwrap()
                .get(0)
                .unwrap()
                .get(t - 1)
                .unwrap()
                .to_vec1::<f32>()
                .unwrap();
            let fast = policy.last_logits();
            let off = logits
                .iter()
                .zip(fast)
                .map(|(a, b)| (a - b).abs())
                .fold(0.0f32, f32::max);
            assert!(off < 1e-5, "decision {j}: logits differ by {off}");
            let best = (0..logits.len())
                .max_by(|&a, &b| logits[a].total_cmp(&logits[b]))
                .unwrap();
            assert_eq!(control, bins.centre(best).clamp(-4.0, 4.0));
            held = control;
            prev.push(bins.index(held) as u32);
            decisions += 1;
        }
        applied = control;
    }
    // 20 steps at stride 3: decisions at steps 2, 5, ..., 17; steps 18 and 19 hold.
    assert_eq!(decisions, STEPS / STRIDE);
    // A wrong step number is refused.
    assert!(
        policy
            .act(&Observation {
                step: 3,
                dr: &[0.0],
                applied: applied.into(),
            })
            .is_err()
    );
}

#[test]
fn strided_batches_sum_the_record_and_target_the_mean_held_control() {
    let data = generate(
        &DatasetConfig {
            trajectories: 3,
            steps: 12,
            seed: 4,
            ..DatasetConfig::default()
        },
        false,
    )
    .unwrap();
    let [_, dr, prev, target] = batch(&data, &[2, 0], STRIDE, &Device::Cpu).unwrap();
    let dr = dr.to_vec2::<f32>().unwrap();
    let prev = prev.to_vec2::<u32>().unwrap();
    let target = target.to_vec1::<u32>().unwrap();
    for (row, &i) in [2usize, 0].iter().enumerate() {
        for j in 0..4 {
            let sum: f32 = data.dr[i * 12 + j * STRIDE..i * 12 + (j + 1) * STRIDE]
                .iter()
                .sum();
            assert!((dr[row][j] - sum).abs() < 1e-6);
            // The decision at step k = 3 j + 2 is held where the teacher applied its controls
            // k .. k + 2 (k .. 11 for the last token): the target is their mean's bin.
            let k = (j + 1) * STRIDE - 1;
            let held = &data.control[i * 12 + k..i * 12 + (k + STRIDE).min(12)];
            let mean = held.iter().map(|&c| c as f64).sum::<f64>() / held.len() as f64;
            assert_eq!(target[row * 4 + j], data.config.bins.index(mean) as u32);
            let want_prev = if j == 0 {
                data.config.bins.count as u32
            } else {
                target[row * 4 + j - 1]
            };
            assert_eq!(prev[row][j], want_prev);
        }
    }
}
