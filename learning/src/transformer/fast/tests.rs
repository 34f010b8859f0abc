//! The fast path against the candle model: the same logits within 1e-5, batched steps bit for
//! bit equal to single ones.

use super::*;
use crate::DTYPE;
use crate::transformer::PolicyNet;
use candle_core::{Device, Tensor};
use candle_nn::VarBuilder;

#[test]
fn incremental_path_equals_the_full_forward_pass() {
    let mut sets = vec![Simd::Portable];
    if Simd::detect() == Simd::Avx2Fma {
        sets.push(Simd::Avx2Fma);
    } else {
        eprintln!("this CPU has no AVX2 + FMA: only the portable path is checked");
    }
    for (positions, control_input) in [
        (Positions::Learned, true),
        (Positions::Sinusoidal, true),
        (Positions::Learned, false),
    ] {
        let cfg = ModelConfig {
            context: 40,
            positions,
            control_input,
            ..ModelConfig::default()
        };
        let vm = VarMap::new();
        let net = PolicyNet::new(&cfg, VarBuilder::from_varmap(&vm, DTYPE, &Device::Cpu)).unwrap();
        let t = 40;
        let f = |k: usize| (((k as f64) * 0.754_877_7).fract() - 0.5) as f32;
        let rho0: [f32; 8] = std::array::from_fn(|k| f(k + 3));
        let dr: Vec<f32> = (0..t).map(|k| 0.4 * f(k + 50)).collect();
        let prev: Vec<u32> = std::iter::once(51)
            .chain((1..t).map(|k| ((k * 13) % 51) as u32))
            .collect();
        let dev = Device::Cpu;
        let full = net
            .forward(
                &Tensor::from_vec(rho0.to_vec(), (1, 8), &dev).unwrap(),
                &Tensor::from_vec(dr.clone(), (1, t), &dev).unwrap(),
                &Tensor::from_vec(prev.clone(), (1, t), &dev).unwrap(),
            )
            .unwrap();
        let full: Vec<Vec<f32>> = full.squeeze(0).unwrap().to_vec2().unwrap();
        // Other decoder tokens change the logits only with the control input.
        let other: Vec<u32> = prev.iter().map(|&p| (p + 7) % 51).collect();
        let full_other: Vec<Vec<f32>> = net
            .forward(
                &Tensor::from_vec(rho0.to_vec(), (1, 8), &dev).unwrap(),
                &Tensor::from_vec(dr.clone(), (1, t), &dev).unwrap(),
                &Tensor::from_vec(other, (1, t), &dev).unwrap(),
            )
            .unwrap()
            .squeeze(0)
            .unwrap()
            .to_vec2()
            .unwrap();
        assert_eq!(full == full_other, !control_input);
        for &simd in &sets {
            let fast = FastNet::from_varmap(&cfg, &vm)
                .unwrap()
                .with_simd(simd)
                .unwrap();
            let mut s = fast.new_state();
            fast.start(&mut s, &rho0);
            let mut worst = 0.0f32;
            for k in 0..t {
                let logits = fast.step(&mut s, dr[k], prev[k]).unwrap();
                for (a, b) in logits.iter().zip(&full[k]) {
                    worst = worst.max((a - b).abs());
                }
            }
            assert!(
                worst <= 1e-5,
                "{positions:?} {simd:?} control input {control_input}: max |logit difference| = {worst}"
            );
            // Past the context is an error, not a panic.
            assert!(fast.step(&mut s, 0.0, 0).is_err());
        }
    }
}

/// Seven episodes at different positions stepped together give the logits of stepping
/// each alone, bit for bit, on every instruction set this CPU has; a bad input is refused
/// before any state changes.
#[test]
fn batched_steps_equal_single_steps_bit_for_bit() {
    let cfg = ModelConfig {
        context: 30,
        ..ModelConfig::default()
    };
    let vm = VarMap::new();
    PolicyNet::new(&cfg, VarBuilder::from_varmap(&vm, DTYPE, &Device::Cpu)).unwrap();
    let mut sets = vec![Simd::Portable];
    if Simd::detect() == Simd::Avx2Fma {
        sets.push(Simd::Avx2Fma);
    }
    let f = |k: usize| (((k as f64) * 0.618_034).fract() - 0.5) as f32;
    for simd in sets {
        let net = FastNet::from_varmap(&cfg, &vm)
            .unwrap()
            .with_simd(simd)
            .unwrap();
        let n = 7;
        let mut alone: Vec<FastState> = (0..n).map(|_| net.new_state()).collect();
        let mut together: Vec<FastState> = (0..n).map(|_| net.new_state()).collect();
        for e in 0..n {
            let rho0: [f32; 8] = std::array::from_fn(|k| f(k + 10 * e));
            net.start(&mut alone[e], &rho0);
            net.start(&mut together[e], &rho0);
            // Episode e is e steps ahead.
            for k in 0..e {
                let tok = if k == 0 { 51 } else { (k * 7 % 51) as u32 };
                net.step(&mut alone[e], f(k + 100 * e), tok).unwrap();
                net.step(&mut together[e], f(k + 100 * e), tok).unwrap();
            }
        }
        let mut scratch = BatchScratch::default();
        for round in 0..5 {
            let inputs: Vec<(f32, u32)> = (0..n)
                .map(|e| {
                    let k = e + round;
                    (
                        f(k + 100 * e),
                        if k == 0 { 51 } else { (k * 7 % 51) as u32 },
                    )
                })
                .collect();
            for e in 0..n {
                net.step(&mut alone[e], inputs[e].0, inputs[e].1).unwrap();
            }
            let mut refs: Vec<&mut FastState> = together.iter_mut().collect();
            net.step_batch(&mut refs, &inputs, &mut scratch).unwrap();
            for e in 0..n {
                assert_eq!(
                    net.logits(&alone[e]),
                    net.logits(&together[e]),
                    "{simd:?} episode {e} round {round}"
                );
            }
        }
        let mut refs: Vec<&mut FastState> = together.iter_mut().collect();
        let before: Vec<usize> = refs.iter().map(|s| net.steps(s)).collect();
        let bad: Vec<(f32, u32)> = (0..n)
            .map(|e| (0.0, if e == 3 { 999 } else { 0 }))
            .collect();
        assert!(net.step_batch(&mut refs, &bad, &mut scratch).is_err());
        let after: Vec<usize> = refs.iter().map(|s| net.steps(s)).collect();
        assert_eq!(before, after);
    }
}
