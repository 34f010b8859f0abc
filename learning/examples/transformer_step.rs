//! Per-step inference time of the `TransformerPolicy` (the incremental f32 path) for the
//! default small model (2 + 2 layers, d_model 64, 4 heads) on the paper's qubit scenario
//! (`physics::presets::FIG2`), and for comparison the time of one full candle forward pass over
//! the whole episode.
//!
//! `cargo run --release -p learning --example transformer_step [CHECKPOINT_DIR]`: with a
//! checkpoint folder its weights are used, else freshly initialised ones (the cost is the same).

use candle_core::{Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use learning::DTYPE;
use learning::{FastNet, ModelConfig, PolicyNet, TransformerPolicy};
use physics::{EpisodeSpec, State, StateData, presets};
use policies::episode::run_episode;
use policies::{Observation, Policy};
use std::time::Instant;

fn main() -> anyhow::Result<()> {
    let (mut policy, cfg, net) = match std::env::args().nth(1) {
        Some(dir) => {
            let p = TransformerPolicy::load(&dir)?;
            let cfg = p.net().config().clone();
            (p, cfg, None)
        }
        None => {
            let cfg = ModelConfig::default();
            let vm = VarMap::new();
            let net = PolicyNet::new(&cfg, VarBuilder::from_varmap(&vm, DTYPE, &Device::Cpu))?;
            (
                TransformerPolicy::new(FastNet::from_varmap(&cfg, &vm)?),
                cfg,
                Some(net),
            )
        }
    };
    let steps = 100.min(cfg.context);
    // The paper's scenario, its initial state as a pure state (the preset's is a density
    // matrix).
    let spec = EpisodeSpec {
        steps,
        seed: 1,
        initial: StateData::from_state(&State::pure_from_bloch(presets::paper_initial_bloch())?),
        ..presets::FIG2.spec()
    };
    // A recorded episode supplies the record; then the policy is timed on it, step by step.
    let run = run_episode(&spec, &mut policy)?;
    let episodes = 200;
    let mut times = Vec::with_capacity(episodes * steps);
    let mut resets = Vec::with_capacity(episodes);
    for _ in 0..episodes {
        let t0 = Instant::now();
        policy.reset(&spec)?;
        resets.push(t0.elapsed().as_secs_f64() * 1e6);
        for k in 0..steps {
            let applied = run.applied(&spec, k).unwrap_or(0.0);
            let obs = Observation {
                step: k as u64,
                dr: &run.dr[k],
                applied: applied.into(),
            };
            let t0 = Instant::now();
            let lambda = policy.act(&obs)?;
            times.push(t0.elapsed().as_secs_f64() * 1e6);
            std::hint::black_box(lambda);
        }
    }
    let q = |v: &mut Vec<f64>, p: f64| {
        v.sort_by(f64::total_cmp);
        v[((v.len() - 1) as f64 * p).round() as usize]
    };
    let mean = times.iter().sum::<f64>() / times.len() as f64;
    println!(
        "model: {}+{} layers, d_model {}, {} heads, ff {}, context {}; {episodes} episodes x {steps} steps",
        cfg.encoder_layers, cfg.decoder_layers, cfg.d_model, cfg.heads, cfg.ff, cfg.context
    );
    println!(
        "TransformerPolicy::act: p50 {:.2} us, p99 {:.2} us, mean {:.2} us; reset p50 {:.2} us",
        q(&mut times, 0.5),
        q(&mut times, 0.99),
        mean,
        q(&mut resets, 0.5)
    );
    if let Some(net) = net {
        let dev = Device::Cpu;
        let rho0 = Tensor::zeros((1, 8), DTYPE, &dev)?;
        let dr = Tensor::zeros((1, steps), DTYPE, &dev)?;
        let prev = Tensor::zeros((1, steps), candle_core::DType::U32, &dev)?;
        let mut full = Vec::new();
        for _ in 0..20 {
            let t0 = Instant::now();
            std::hint::black_box(net.forward(&rho0, &dr, &prev)?);
            full.push(t0.elapsed().as_secs_f64() * 1e3);
        }
        println!(
            "candle full forward over T = {steps}: p50 {:.2} ms (a step by recomputation would cost this)",
            q(&mut full, 0.5)
        );
    }
    Ok(())
}
