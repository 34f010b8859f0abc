//! Tests of the decision transformer's episode bookkeeping and network that need the
//! training side (the Ising task of [`crate::training::refine`], the seeded initialisation of
//! [`crate::training::init`]): they live here so that [`crate::decision`] does not depend on
//! training, not even in tests.

use crate::DTYPE;
use crate::decision::{DtConfig, DtEpisode, DtNet, ising_endpoints};
use candle_core::{Device, Tensor};
use candle_nn::VarMap;

#[test]
fn knots_interpolate_with_pinned_endpoints_and_zero_offsets_are_the_sweep() {
    let cfg = DtConfig::tiny();
    let spec = crate::training::refine::IsingTask {
        steps: 16,
        ..crate::training::refine::IsingTask::tiny(2)
    }
    .spec(0, 0)
    .unwrap();
    let (l0, lt, _) = ising_endpoints(&spec).unwrap();
    let mut ep = DtEpisode::new(&spec, &cfg).unwrap();
    let mut decisions = 0;
    for j in 0..spec.steps {
        if ep.observe(j, 0.1) {
            ep.decide(cfg.sweep_bin());
            decisions += 1;
        }
        let want = l0 + (lt - l0) * (j + 1) as f64 / spec.steps as f64;
        assert!(
            (ep.control(j + 1) - want.min(lt)).abs() < 1e-12,
            "interval {}",
            j + 1
        );
    }
    assert_eq!(decisions, cfg.decisions());
    assert_eq!(ep.control(0), l0);
    assert_eq!(ep.control(spec.steps), lt);
    // Records sum dr over the intervals since the previous decision, scaled by
    // 1/sqrt(m dt): the first covers interval 0 only, the others m = 2 intervals.
    let s = 1.0 / (2.0 * spec.dt).sqrt();
    assert!((ep.records[0] as f64 - 0.1 * s).abs() < 1e-5);
    assert!((ep.records[1] as f64 - 0.2 * s).abs() < 1e-5);
}

fn net(cfg: &DtConfig, seed: u64) -> DtNet {
    let vm = VarMap::new();
    DtNet::new(
        cfg,
        crate::training::init::seeded_var_builder(&vm, seed, DTYPE, &Device::Cpu),
    )
    .unwrap()
}

#[test]
fn logits_of_token_k_ignore_later_tokens() {
    let cfg = DtConfig::tiny();
    let net = net(&cfg, 1);
    let l = cfg.decisions();
    let rtg = vec![vec![0.3f32; l]];
    let rec: Vec<Vec<f32>> = vec![(0..l).map(|k| (k as f32 * 0.7).sin()).collect()];
    let prev: Vec<Vec<u32>> = vec![(0..l).map(|k| (k % 5) as u32).collect()];
    let run = |rtg: &[Vec<f32>], rec: &[Vec<f32>], prev: &[Vec<u32>]| -> Vec<Vec<f32>> {
        let b = Tensor::from_vec(rtg[0].clone(), (1, l), &Device::Cpu).unwrap();
        let r = Tensor::from_vec(rec[0].clone(), (1, l), &Device::Cpu).unwrap();
        let p = Tensor::from_vec(prev[0].clone(), (1, l), &Device::Cpu).unwrap();
        net.forward(&b, &r, &p)
            .unwrap()
            .squeeze(0)
            .unwrap()
            .to_vec2()
            .unwrap()
    };
    let base = run(&rtg, &rec, &prev);
    for j in [0usize, 3, l - 1] {
        let mut rec2 = rec.clone();
        rec2[0][j] += 3.0;
        let mut prev2 = prev.clone();
        prev2[0][j] = (prev2[0][j] + 2) % 6;
        let out = run(&rtg, &rec2, &prev2);
        for k in 0..l {
            let diff = base[k]
                .iter()
                .zip(&out[k])
                .map(|(a, b)| (a - b).abs())
                .fold(0.0f32, f32::max);
            if k < j {
                assert!(
                    diff <= 1e-6,
                    "token {j} changed the logits of {k} by {diff}"
                );
            } else if k == j {
                assert!(diff > 1e-4, "token {j} did not reach its own logits");
            }
        }
    }
}
