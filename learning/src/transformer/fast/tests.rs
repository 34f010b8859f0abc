//! The fast path against the candle model: the same logits within 1e-5, batched steps bit for
//! bit equal to single ones.

use super::*;
use crate::DTYPE;
use crate::data::bins::Bins;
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
            let inputs: Vec<StepInput> = (0..n)
                .map(|e| {
                    let k = e + round;
                    StepInput::one(
                        f(k + 100 * e),
                        if k == 0 { 51 } else { (k * 7 % 51) as u32 },
                    )
                })
                .collect();
            for e in 0..n {
                net.step_input(&mut alone[e], &inputs[e]).unwrap();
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
        let bad: Vec<StepInput> = (0..n)
            .map(|e| StepInput::one(0.0, if e == 3 { 999 } else { 0 }))
            .collect();
        assert!(net.step_batch(&mut refs, &bad, &mut scratch).is_err());
        let after: Vec<usize> = refs.iter().map(|s| net.steps(s)).collect();
        assert_eq!(before, after);
    }
}

/// A network of two record channels and three controls (a model file's): the fast path gives
/// the candle model's logits within 1e-5, one block of bins per control, and batched steps
/// equal single ones bit for bit; a step with another number of increments or tokens is
/// refused.
#[test]
fn several_channels_and_controls_match_the_full_forward_pass() {
    let more = Bins {
        count: 11,
        min: -2.0,
        max: 2.0,
    };
    let cfg = ModelConfig {
        context: 24,
        channels: 2,
        bins: Bins {
            count: 11,
            min: -4.0,
            max: 4.0,
        },
        more_bins: vec![more, more],
        ..ModelConfig::tiny()
    };
    let (c, m, n) = (2, 3, 11);
    let vm = VarMap::new();
    let net = PolicyNet::new(&cfg, VarBuilder::from_varmap(&vm, DTYPE, &Device::Cpu)).unwrap();
    let t = 24;
    let f = |k: usize| (((k as f64) * 0.754_877_7).fract() - 0.5) as f32;
    let rho0: [f32; 8] = std::array::from_fn(|k| f(k + 3));
    let dr: Vec<f32> = (0..t * c).map(|k| 0.4 * f(k + 50)).collect();
    let prev: Vec<u32> = (0..t * m)
        .map(|k| {
            if k < m {
                n as u32
            } else {
                ((k * 13) % n) as u32
            }
        })
        .collect();
    let dev = Device::Cpu;
    let full = net
        .forward(
            &Tensor::from_vec(rho0.to_vec(), (1, 8), &dev).unwrap(),
            &Tensor::from_vec(dr.clone(), (1, t, c), &dev).unwrap(),
            &Tensor::from_vec(prev.clone(), (1, t, m), &dev).unwrap(),
        )
        .unwrap();
    assert_eq!(full.dims(), &[1, t, m * n]);
    let full: Vec<Vec<f32>> = full.squeeze(0).unwrap().to_vec2().unwrap();
    let fast = FastNet::from_varmap(&cfg, &vm).unwrap();
    let input = |k: usize| StepInput::new(&dr[k * c..(k + 1) * c], &prev[k * m..(k + 1) * m]);
    let mut s = fast.new_state();
    let mut other = fast.new_state();
    fast.start(&mut s, &rho0);
    fast.start(&mut other, &rho0);
    let mut scratch = BatchScratch::default();
    let mut worst = 0.0f32;
    for (k, want) in full.iter().enumerate() {
        let step = input(k).unwrap();
        let logits = fast.step_input(&mut s, &step).unwrap();
        for (a, b) in logits.iter().zip(want) {
            worst = worst.max((a - b).abs());
        }
        fast.step_batch(&mut [&mut other], &[step], &mut scratch)
            .unwrap();
        assert_eq!(fast.logits(&s), fast.logits(&other), "step {k}");
    }
    assert!(worst <= 1e-5, "max |logit difference| = {worst}");
    let mut fresh = fast.new_state();
    fast.start(&mut fresh, &rho0);
    assert!(fast.step(&mut fresh, 0.1, n as u32).is_err(), "one channel");
    let short = StepInput::new(&[0.1, 0.2], &[n as u32; 2]).unwrap();
    assert!(fast.step_input(&mut fresh, &short).is_err(), "two tokens");
    assert!(StepInput::new(&[], &[0]).is_none());
    assert!(StepInput::new(&[0.0], &[0; 5]).is_none());
}
