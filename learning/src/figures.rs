//! Performance figures of the learned policies and of teacher datasets, shared by `qloop bench`
//! and `cargo bench`.

use crate::error::Result;
use crate::{FastRecurrent, RecurrentConfig, RecurrentKind, RecurrentNet, Simd, TransformerPolicy};
use physics::figures::{Figure, best_ns_per_call, figure};
use physics::{LANES, WienerNoise};
use policies::Policy;
use policies::figures::policy_ns_per_step;
use std::time::Instant;

/// The shipped transformer's step on each instruction set, and its ratio to `paqs_ns`, PaQS's
/// ns per act measured in the same run (the paper's timing comparison).
pub fn transformer_figures(scale: f64, paqs_ns: f64) -> Result<Vec<Figure>> {
    let mut out = Vec::new();
    let shipped = crate::registry::load_transformer(None)?;
    let cfg = shipped.net().config().clone();
    let size = format!(
        "{}+{} layers, d_model {}, ff {}",
        cfg.encoder_layers, cfg.decoder_layers, cfg.d_model, cfg.ff
    );
    let t_calls = ((2e4 * scale) as usize).max(100);
    let mut simd_ns = Vec::new();
    for simd in [Simd::Avx2Fma, Simd::Portable] {
        if !simd.available() {
            continue;
        }
        let net = shipped.net().clone().with_simd(simd)?;
        let data = shipped.trained_on().cloned();
        let make = || -> Box<dyn Policy> {
            Box::new(TransformerPolicy::new(net.clone()).with_training_data(data.clone()))
        };
        let ns = policy_ns_per_step("transformer", &make, t_calls)?;
        simd_ns.push((simd, ns));
        let (tag, goal) = match simd {
            Simd::Avx2Fma => ("", "; goal <= 20 us"),
            Simd::Portable => ("_portable", ""),
        };
        out.push(figure(
            &format!("transformer{tag}_us_per_step"),
            ns / 1e3,
            "us",
            &format!(
                "one act of the shipped transformer ({size}; {simd:?} kernels), mean over 100-step episodes{goal}"
            ),
        ));
    }
    if let Some((_, ns)) = simd_ns.first() {
        out.push(figure(
            "transformer_over_paqs_step_ratio",
            ns / paqs_ns,
            "x",
            "transformer act / PaQS act, same run (the paper's laptop: PaQS with a gradient solver 19.05 s vs transformer 0.23 s per 100 steps)",
        ));
    }
    Ok(out)
}

/// `transformer_two_drives_us_per_step`: one step of the transformer's fast path at the
/// default size with two record channels in and two controls out (the heterodyne example's
/// shape; seeded random weights), against the same network of one channel and one control in
/// the same run (`..._over_one_control_ratio`): the extra embeddings and head rows cost little
/// beside attention.
pub fn several_controls_figures(scale: f64) -> Result<Vec<Figure>> {
    use crate::transformer::{FastNet, ModelConfig, PolicyNet, StepInput};
    let steps = 100;
    let episodes = ((200.0 * scale) as usize).max(4);
    let ns_of = |cfg: &ModelConfig| -> Result<f64> {
        let varmap = candle_nn::VarMap::new();
        let vb = crate::training::init::seeded_var_builder(
            &varmap,
            7,
            crate::DTYPE,
            &candle_core::Device::Cpu,
        );
        PolicyNet::new(cfg, vb)?;
        let net = FastNet::from_varmap(cfg, &varmap)?;
        let (c, m) = (cfg.channels, cfg.controls());
        let mut noise = WienerNoise::new(5, 0, 0.03);
        let mut dr = vec![0.0; steps * c];
        noise.fill(&mut dr);
        let dr: Vec<f32> = dr.iter().map(|&d| d as f32).collect();
        let mut state = net.new_state();
        let mut failed = None;
        let ns = best_ns_per_call(episodes * steps, || {
            for _ in 0..episodes {
                net.start(&mut state, &[0.5, 0.0, 0.0, 0.5, 0.0, 0.0, 0.0, 0.0]);
                for k in 0..steps {
                    let tok = if k == 0 { cfg.bins.count as u32 } else { 7 };
                    let input = StepInput::new(&dr[k * c..(k + 1) * c], &[tok; 4][..m]);
                    match input.map(|i| net.step_input(&mut state, &i).map(|l| l[0])) {
                        Some(Ok(l)) => {
                            std::hint::black_box(l);
                        }
                        Some(Err(e)) => failed = Some(e),
                        None => {}
                    }
                }
            }
        });
        match failed {
            Some(e) => Err(e),
            None => Ok(ns),
        }
    };
    let one = ModelConfig::default();
    let two = ModelConfig {
        channels: 2,
        more_bins: vec![one.bins],
        ..one.clone()
    };
    let (ns_one, ns_two) = (ns_of(&one)?, ns_of(&two)?);
    Ok(vec![
        figure(
            "transformer_two_drives_us_per_step",
            ns_two / 1e3,
            "us",
            "one step of the transformer's fast path (default size, random weights) reading two record channels and answering two controls, mean over 100-step episodes",
        ),
        figure(
            "transformer_two_drives_over_one_control_ratio",
            ns_two / ns_one,
            "x",
            "the same step over that of one channel and one control, same size, same run",
        ),
    ])
}

/// `rnn_us_per_step` and `gru_us_per_step`: one step of [`FastRecurrent`] (the paper's sizes,
/// hidden 128, window 60, seeded random weights: none are shipped) with a full window, best of
/// three runs of a long episode; and the candle forward pass of the same window (batch 1).
pub fn recurrent_figures(scale: f64) -> Result<Vec<Figure>> {
    let steps = ((2e4 * scale) as usize).max(100);
    let mut out = Vec::new();
    for kind in [RecurrentKind::Rnn, RecurrentKind::Gru] {
        let cfg = RecurrentConfig::of(kind);
        let (vm, net) = RecurrentNet::seeded(&cfg, 1)?;
        let fast = FastRecurrent::from_varmap(&cfg, &vm)?;
        let w = cfg.window;
        let mut noise = WienerNoise::new(3, 0, 0.03);
        let mut dr = vec![0.0; 3 * steps + w];
        noise.fill(&mut dr);
        let dr: Vec<f32> = dr.iter().map(|&d| d as f32).collect();
        let mut state = fast.new_state();
        fast.start(&mut state, &[0.5, 0.0, 0.0, 0.5, 0.0, 0.0, 0.0, 0.0]);
        // Fill the window first; each timed run continues the episode with full windows.
        for &d in &dr[..w] {
            fast.step(&mut state, d, 0.0);
        }
        let mut run = 0;
        let ns = best_ns_per_call(steps, || {
            for &d in &dr[w + run * steps..w + (run + 1) * steps] {
                std::hint::black_box(fast.step(&mut state, d, 1.0));
            }
            run += 1;
        });
        let name = kind.name();
        out.push(figure(
            &format!("{name}_us_per_step"),
            ns / 1e3,
            "us",
            &format!(
                "one act of the {name} fast path (hidden {}, window {w}: every open window advanced each step; {:?} kernels), random weights",
                cfg.hidden,
                fast.simd()
            ),
        ));
        let rho0 = [0.5, 0.0, 0.0, 0.5, 0.0, 0.0, 0.0, 0.0];
        let applied = vec![1.0f32; w];
        let calls = (steps / 20).max(10);
        let mut failed = None;
        let candle_ns = best_ns_per_call(calls, || {
            for _ in 0..calls {
                match net.window_logits(&rho0, &dr[..w], &applied) {
                    Ok(l) => {
                        std::hint::black_box(l);
                    }
                    Err(e) => failed = Some(e),
                }
            }
        });
        if let Some(e) = failed {
            return Err(e);
        }
        out.push(figure(
            &format!("{name}_candle_us_per_step"),
            candle_ns / 1e3,
            "us",
            &format!(
                "the same window through the candle forward pass (batch 1), against {name}_us_per_step"
            ),
        ));
    }
    Ok(out)
}

/// Seconds to generate (all cores) and write a teacher dataset of the paper's scale, 200
/// initial states x 1000 trajectories x 1000 steps, extrapolated from a measured slice of
/// `trajectories` trajectories of 1000 steps, generated and written on the batched path
/// (`dataset_paper_scale_s`), then generated one by one (`dataset_paper_scale_one_by_one_s`, a
/// tenth of the slice, at least 20 trajectories) in the same run.
pub fn dataset_figures(trajectories: usize) -> Result<Vec<Figure>> {
    let n = trajectories;
    let cfg = crate::DatasetConfig {
        trajectories: n,
        steps: 1000,
        seed: 5,
        ..crate::DatasetConfig::default()
    };
    let tmp = tempfile::tempdir().map_err(|e| crate::LearningError::io("a temporary folder", e))?;
    let dir = tmp.path().join("data");
    let start = Instant::now();
    let data = crate::dataset::generate(&cfg, false)?;
    let generated = start.elapsed().as_secs_f64();
    data.save(&dir)?;
    let total = start.elapsed().as_secs_f64();
    drop(data);
    let factor = 200_000.0 / n as f64;
    let slice = (n / 10).max(20);
    let alone_cfg = crate::DatasetConfig {
        trajectories: slice,
        ..cfg
    };
    let start = Instant::now();
    crate::dataset::generate_one_by_one(&alone_cfg, None, false)?;
    let alone = start.elapsed().as_secs_f64() * 200_000.0 / slice as f64;
    Ok(vec![
        figure(
            "dataset_paper_scale_s",
            total * factor,
            "s",
            &format!(
                "qloop dataset at 200 x 1000 trajectories x 1000 steps (greedy, all cores, {LANES} trajectories side by side), extrapolated from {n} trajectories: generation {:.1} s + writing {:.1} s; {:.1} GB; goal <= 15 s",
                generated * factor,
                (total - generated) * factor,
                200_000.0 * 1000.0 * 16.0 / 1e9
            ),
        ),
        figure(
            "dataset_paper_scale_one_by_one_s",
            alone,
            "s",
            &format!(
                "the same generation with every trajectory alone (--one-by-one), extrapolated from {slice} trajectories, same run; one by one / batched generation {:.2}x",
                alone / (generated * factor)
            ),
        ),
    ])
}

/// Open-loop label episodes of the decision transformer per second on one core, on the
/// paper's chain (N = 8, collective measurement, 2000 steps): `episodes` random knot strings
/// played on the batched path ([`physics::LANES`] episodes side by side, `dt_label_episodes_per_s`) and
/// the same episodes simulated alone (`dt_label_episodes_one_by_one_per_s`), same run; the
/// rollouts are checked equal.
pub fn label_figures(episodes: usize) -> Result<Vec<Figure>> {
    use crate::refine::{Actor, IsingTask, random_strings, rollouts_with};
    let task = IsingTask {
        params: physics::models::IsingParams {
            n: 8,
            ..Default::default()
        },
        ..IsingTask::default()
    };
    let eps = task.episodes()?;
    let cfg = crate::DtConfig::default();
    let strings = random_strings(&cfg, 1, episodes);
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .map_err(|e| crate::LearningError::Config(format!("cannot build a pool: {e}")))?;
    let timed = |batched| {
        pool.install(|| {
            let start = Instant::now();
            let runs = rollouts_with(&eps, &cfg, Actor::Fixed(&strings), 3, 0, episodes, batched)?;
            Ok::<_, crate::LearningError>((episodes as f64 / start.elapsed().as_secs_f64(), runs))
        })
    };
    let (batched, a) = timed(true)?;
    let (alone, b) = timed(false)?;
    if a != b {
        return Err(crate::LearningError::Config(
            "the batched label episodes differ from the episodes simulated alone".into(),
        ));
    }
    Ok(vec![
        figure(
            "dt_label_episodes_per_s",
            batched,
            "episodes/s",
            &format!(
                "decision-transformer label episodes (open-loop knot strings), Ising N = 8, {} steps, 1 core, {LANES} episodes side by side",
                task.steps
            ),
        ),
        figure(
            "dt_label_episodes_one_by_one_per_s",
            alone,
            "episodes/s",
            &format!(
                "the same {episodes} episodes simulated alone, same run (identical rollouts); batched / alone {:.2}x",
                batched / alone
            ),
        ),
    ])
}
