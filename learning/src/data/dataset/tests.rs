//! Tests of generation, storage and the initial states of teacher datasets.

use super::*;
use physics::State;
use policies::episode::run_episode;
use policies::{Observation, PolicyConfig, build};

fn small() -> DatasetConfig {
    DatasetConfig {
        trajectories: 24,
        steps: 30,
        shard_size: 10,
        seed: 5,
        ..DatasetConfig::default()
    }
}

#[test]
fn generation_is_thread_independent_and_round_trips() {
    let cfg = small();
    let one = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .unwrap()
        .install(|| generate(&cfg, false))
        .unwrap();
    let two = rayon::ThreadPoolBuilder::new()
        .num_threads(2)
        .build()
        .unwrap()
        .install(|| generate(&cfg, false))
        .unwrap();
    assert_eq!(one, two);
    assert_eq!(one.len(), 24);
    assert_eq!(one.dr.len(), 24 * 30);
    let dir = std::env::temp_dir().join(format!("qloop-dataset-test-{}", std::process::id()));
    let meta = one.save(&dir).unwrap();
    assert_eq!(meta.shards.len(), 3);
    assert_eq!(meta.shards[2].trajectories, 4);
    let back = Dataset::load(&dir).unwrap();
    assert_eq!(back, one);
    std::fs::remove_dir_all(&dir).unwrap();
    // Bins are the nearest centres of the teacher's controls, which lie within bounds.
    for (&c, &b) in one.control.iter().zip(&one.bin) {
        assert!(c.abs() <= 4.0);
        assert!((cfg.bins.centre(b as usize) - c as f64).abs() <= cfg.bins.width() / 2.0 + 1e-6);
    }
    // The greedy teacher acts: not all controls are zero.
    assert!(one.control.iter().any(|&c| c.abs() > 0.1));
}

/// Asserts that trajectory `i` of `data` holds the record and applied controls of `run` (its
/// episode replayed alone) and, at every step, the label and bin that a fresh teacher of `cfg`
/// computes from that record and those controls.
fn assert_labels_are_the_teachers(
    data: &Dataset,
    cfg: &DatasetConfig,
    i: usize,
    run: &policies::episode::EpisodeRun,
) {
    let t = cfg.steps;
    let spec = cfg.spec(i as u64, cfg.initial_bloch(i as u64)).unwrap();
    let mut teacher = build(&cfg.teacher);
    teacher.reset(&spec).unwrap();
    let mut lambda = spec.initial_control;
    for k in 0..t {
        assert_eq!(data.dr[i * t + k], run.dr[k][0] as f32);
        assert_eq!(data.applied[i * t + k], run.controls[k] as f32);
        let label = teacher
            .act(&Observation {
                step: k as u64,
                dr: &run.dr[k],
                applied: lambda.into(),
            })
            .unwrap();
        assert_eq!(
            data.control[i * t + k],
            label as f32,
            "trajectory {i} step {k}"
        );
        assert_eq!(data.bin[i * t + k], cfg.bins.index(label) as u32);
        lambda = run.controls[k];
    }
}

/// The batched path (the bare qubit under the greedy or PaQS teacher, blocks of `LANES`) gives
/// the one-by-one data bit for bit: a trajectory count that is not a whole number of blocks, on
/// one and two threads, at the default efficiency and at eta = 1, with a detuning and another
/// target and bounds, under a teacher whose filter assumes no detuning where there is one, and
/// under PaQS.
#[test]
fn the_batched_qubit_dataset_is_the_one_by_one_dataset() {
    for cfg in [
        DatasetConfig {
            trajectories: 21,
            ..small()
        },
        DatasetConfig {
            trajectories: 9,
            eta: 1.0,
            eps: 0.5,
            lambda_max: 2.5,
            bins: crate::Bins {
                count: 21,
                min: -2.5,
                max: 2.5,
            },
            target: [1.0, 0.0, 0.0],
            ..small()
        },
        // A teacher whose filter assumes another bias: the batched filter of its model.
        DatasetConfig {
            trajectories: 21,
            eps: 0.5,
            teacher: "greedy=eps:0".parse::<PolicyConfig>().unwrap(),
            ..small()
        },
        // The PaQS teacher, on the paper's qubit and on a biased one with other bounds.
        DatasetConfig {
            trajectories: 21,
            teacher: PolicyConfig::Paqs(Default::default()),
            ..small()
        },
        DatasetConfig {
            trajectories: 9,
            eps: 0.5,
            lambda_max: 2.5,
            bins: crate::Bins {
                count: 21,
                min: -2.5,
                max: 2.5,
            },
            teacher: "paqs=0.05".parse::<PolicyConfig>().unwrap(),
            ..small()
        },
    ] {
        let alone = generate_one_by_one(&cfg, None, false).unwrap();
        // The batched path serves every case here (it is not the one-by-one path again).
        let hidden = indicatif::ProgressBar::hidden();
        assert!(
            super::batched::dataset(&cfg, &hidden).unwrap().is_some(),
            "{cfg:?}"
        );
        for threads in [1, 2] {
            let batched = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap()
                .install(|| generate(&cfg, false))
                .unwrap();
            assert_eq!(batched, alone, "{threads} threads, {cfg:?}");
        }
        assert!(alone.control.iter().any(|&c| c.abs() > 0.1));
    }
}

/// The cavity's batched path ([`LANES`] episodes side by side, each lane's greedy teacher deciding
/// on the lane's true state) gives the one-by-one data bit for bit: 21 trajectories (a full and a
/// partial block), one and two threads, the teacher deciding every step and once per 3 steps, and a
/// teacher whose filter assumes another bias, which the path refuses (it runs one by one); and
/// the bare qubit under a held teacher, on the qubit's block.
#[test]
fn the_batched_cavity_dataset_is_the_one_by_one_dataset() {
    let cavity = Some(super::CavityMode {
        d: 4,
        ..Default::default()
    });
    let greedy = |text: &str| text.parse::<PolicyConfig>().unwrap();
    let cases = [
        ("greedy", cavity.clone()),
        ("greedy=hold:3", cavity.clone()),
        ("greedy=eps:0.3", cavity.clone()),
        // The bare qubit where its lane rule does not serve: the block on the qubit's kernel.
        ("greedy=hold:3", None),
    ];
    for (teacher, cavity) in cases {
        let cfg = DatasetConfig {
            trajectories: 21,
            steps: 24,
            cavity,
            teacher: greedy(teacher),
            ..small()
        };
        let alone = generate_one_by_one(&cfg, None, false).unwrap();
        for threads in [1, 2] {
            let batched = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap()
                .install(|| generate(&cfg, false))
                .unwrap();
            assert_eq!(batched, alone, "{teacher}, {threads} threads");
        }
        assert!(alone.control.iter().any(|&c| c.abs() > 0.1), "{teacher}");
    }
}

/// A driven dataset applies the driver's controls and labels each step with what the
/// teacher computes from the same record and those controls: replaying the driver alone
/// (same seed, so the same record) and feeding a fresh teacher its observations gives the
/// stored labels. It round-trips with `applied`, joins a teacher dataset of the same
/// system and refuses one of another (that it cannot train a transformer that reads controls
/// is tested in `training::transformer`).
#[test]
fn driven_datasets_label_the_drivers_path_with_the_teacher() {
    let driver = PolicyConfig::Constant(policies::ConstantConfig { lambda: 1.5 });
    let cfg = DatasetConfig {
        driver: Some(Driver {
            policy: driver.to_string(),
            weights: None,
        }),
        ..small()
    };
    let make = || build(&driver);
    let data = generate_driven(&cfg, Some(&make), false).unwrap();
    assert!(generate_driven(&cfg, None, false).is_err());
    assert!(generate_driven(&small(), Some(&make), false).is_err());
    for i in [0usize, 7, 23] {
        let spec = cfg.spec(i as u64, cfg.initial_bloch(i as u64)).unwrap();
        let run = run_episode(&spec, build(&driver).as_mut()).unwrap();
        assert_labels_are_the_teachers(&data, &cfg, i, &run);
        assert_eq!(data.final_fidelity[i], run.final_fidelity() as f32);
    }
    // The constant driver applies 1.5 throughout; the greedy labels vary.
    assert!(data.applied.iter().all(|&c| c == 1.5));
    assert!(data.control.iter().any(|&c| (c - 1.5).abs() > 0.1));
    let dir = std::env::temp_dir().join(format!("qloop-driven-test-{}", std::process::id()));
    data.save(&dir).unwrap();
    let back = Dataset::load(&dir).unwrap();
    std::fs::remove_dir_all(&dir).unwrap();
    assert_eq!(back, data);
    let taught = generate(&small(), false).unwrap();
    assert_eq!(taught.applied, taught.control);
    let joined = Dataset::concat(&[taught.clone(), data.clone()]).unwrap();
    assert_eq!(joined.len(), 48);
    assert_eq!(joined.config.trajectories, 48);
    assert_eq!(joined.config.driver, cfg.driver);
    let mut first_driven = data.select(&[0]);
    first_driven.config = joined.config.clone();
    assert_eq!(joined.select(&[24]), first_driven);
    let other = generate(
        &DatasetConfig {
            eta: 0.5,
            trajectories: 2,
            ..small()
        },
        false,
    )
    .unwrap();
    // The refusal names what differs, and nothing else.
    let err = Dataset::concat(&[taught, other]).unwrap_err().to_string();
    assert!(err.contains("eta: 0.7 vs 0.5"), "{err}");
    assert!(!err.contains("kappa"), "{err}");
}

/// An explored dataset applies the explored teacher's controls (replayed alone: the same
/// controls and record) and labels every step with a plain teacher fed that record and those
/// controls; for a teacher that holds, its label between decisions is its own last decision,
/// not the random control applied. It is driven data: `applied` round-trips.
#[test]
fn explored_datasets_label_the_explored_path_with_the_teacher() {
    let teacher: PolicyConfig = "greedy=hold:5".parse().unwrap();
    let explore = policies::ExploreConfig {
        probability: 0.4,
        every: 5,
        draw: policies::Draw::Bounds,
    };
    let cfg = DatasetConfig {
        teacher: teacher.clone(),
        explore: Some(explore),
        steps: 60,
        ..small()
    };
    assert!(cfg.driven());
    let data = generate(&cfg, false).unwrap();
    let t = cfg.steps;
    let mut departures = 0;
    for i in [0usize, 9, 23] {
        let spec = cfg.spec(i as u64, cfg.initial_bloch(i as u64)).unwrap();
        let mut alone = policies::Explored::new(build(&teacher), explore).unwrap();
        let run = run_episode(&spec, &mut alone).unwrap();
        assert_labels_are_the_teachers(&data, &cfg, i, &run);
        for k in 4..t {
            let decision = k - (k + 1) % 5;
            assert_eq!(data.control[i * t + k], data.control[i * t + decision]);
        }
        departures += (0..t)
            .filter(|&k| data.applied[i * t + k] != data.control[i * t + k])
            .count();
    }
    assert!(departures > 0, "some decisions explore at p = 0.4");
    let dir = std::env::temp_dir().join(format!("qloop-explored-test-{}", std::process::id()));
    data.save(&dir).unwrap();
    let back = Dataset::load(&dir).unwrap();
    std::fs::remove_dir_all(&dir).unwrap();
    assert_eq!(back, data);
    let bad = DatasetConfig {
        explore: Some(policies::ExploreConfig {
            probability: 2.0,
            every: 5,
            draw: policies::Draw::Uniform,
        }),
        ..small()
    };
    assert!(generate(&bad, false).is_err());
}

#[test]
fn initial_states_are_valid_and_mixed_as_configured() {
    let cfg = DatasetConfig {
        mixed_fraction: 0.5,
        ..small()
    };
    let (mut pure, mut mixed) = (0, 0);
    let mut mean = [0.0; 3];
    let n = 4000;
    for i in 0..n {
        let r = cfg.initial_bloch(i);
        let len = (r[0] * r[0] + r[1] * r[1] + r[2] * r[2]).sqrt();
        assert!(len <= 1.0 + 1e-12);
        if (len - 1.0).abs() < 1e-12 {
            pure += 1;
        } else {
            mixed += 1;
        }
        for k in 0..3 {
            mean[k] += r[k] / n as f64;
        }
        let f = rho_features(&State::from_bloch(r).unwrap()).unwrap();
        // Tr rho = 1, Hermitian: rho01 = conj(rho10).
        assert!((f[0] + f[3] - 1.0).abs() < 1e-6);
        assert!((f[1] - f[2]).abs() < 1e-6 && (f[5] + f[6]).abs() < 1e-6);
    }
    // Binomial(4000, 1/2): 5 standard deviations are ~158.
    assert!((pure as i64 - mixed as i64).abs() < 316, "{pure} {mixed}");
    // Isotropic: each mean component has standard error < 1/sqrt(3 n) ~ 0.009.
    for m in mean {
        assert!(m.abs() < 0.05, "{mean:?}");
    }
    let all_pure = DatasetConfig {
        mixed_fraction: 0.0,
        ..small()
    };
    let r = all_pure.initial_bloch(7);
    assert!(((r[0] * r[0] + r[1] * r[1] + r[2] * r[2]).sqrt() - 1.0).abs() < 1e-12);
}

#[test]
fn bad_configs_are_rejected() {
    for cfg in [
        DatasetConfig {
            teacher: PolicyConfig::Sweep,
            ..small()
        },
        DatasetConfig {
            mixed_fraction: 1.5,
            ..small()
        },
        DatasetConfig {
            dt: -1.0,
            ..small()
        },
        DatasetConfig {
            shard_size: 0,
            ..small()
        },
    ] {
        assert!(generate(&cfg, false).is_err(), "{cfg:?}");
    }
}

/// A two-level model file with two record channels and two drives (the heterodyne example's
/// operators, the second drive on other bounds).
pub(crate) fn two_channel_config() -> DatasetConfig {
    let file = physics::model_file::ModelFile::parse(
        r#"
name = "two-quadratures"
hamiltonian = "0.3 * sz"
[[subsystems]]
name = "q"
kind = "qubit"
[[controls]]
hamiltonian = "sx / 2"
min = -4
max = 4
[[controls]]
hamiltonian = "sy / 2"
min = -2
max = 2
[[channels]]
op = "sqrt(0.5) * sm"
eta = 0.8
phase = 0
[[channels]]
op = "sqrt(0.5) * sm"
eta = 0.8
phase = "pi / 2"
"#,
        &[],
    )
    .unwrap();
    DatasetConfig {
        custom: Some(std::sync::Arc::new(file.spec)),
        target: [0.0, 0.0, -1.0],
        more_bins: vec![crate::Bins {
            count: 51,
            min: -2.0,
            max: 2.0,
        }],
        ..small()
    }
}

/// Data on two channels and two controls: every step holds both channels' increments and both
/// controls' labels, which are a fresh greedy teacher's answers to that record (each control
/// binned on its own bounds); the episodes' second control axis is the data's; the files
/// round-trip with `[n, steps, 2]` tensors; explored data depart on both controls; and a
/// count of extra bins that does not match the model's controls is refused.
#[test]
fn two_channel_two_control_data_hold_every_channel_and_control() {
    let cfg = two_channel_config();
    let data = generate(&cfg, false).unwrap();
    assert_eq!((data.channels(), data.controls()), (2, 2));
    let (t, n) = (cfg.steps, cfg.trajectories);
    assert_eq!(data.dr.len(), n * t * 2);
    assert_eq!(data.bin.len(), n * t * 2);
    let grid = cfg.control_bins();
    for i in [0, 7, n - 1] {
        let spec = cfg.spec(i as u64, cfg.initial_bloch(i as u64)).unwrap();
        assert_eq!(spec.axis(1).map(|a| (a.min, a.max)), Some((-2.0, 2.0)));
        let run = run_episode(&spec, build(&cfg.teacher).as_mut()).unwrap();
        let mut teacher = build(&cfg.teacher);
        teacher.reset(&spec).unwrap();
        for k in 0..t {
            let at = (i * t + k) * 2;
            assert_eq!(
                data.dr[at..at + 2],
                [run.dr[k][0] as f32, run.dr[k][1] as f32]
            );
            let applied = spec.applied_controls(&run.controls, k).unwrap();
            let label = teacher
                .act_controls(&Observation {
                    step: k as u64,
                    dr: &run.dr[k],
                    applied,
                })
                .unwrap();
            for q in 0..2 {
                assert_eq!(data.control[at + q], label[q] as f32, "{i} {k} {q}");
                assert_eq!(data.bin[at + q], grid.of(q).index(label[q]) as u32);
            }
        }
    }
    // The y drive stays in its own bounds, and is used.
    let y: Vec<f32> = data.control.iter().skip(1).step_by(2).copied().collect();
    assert!(y.iter().all(|v| v.abs() <= 2.0) && y.iter().any(|v| v.abs() > 0.5));
    let dir = std::env::temp_dir().join(format!("qloop-dataset-two-{}", std::process::id()));
    data.save(&dir).unwrap();
    let shard = std::fs::read(dir.join("shard-00000.safetensors")).unwrap();
    let st = safetensors::SafeTensors::deserialize(&shard).unwrap();
    assert_eq!(st.tensor("dr").unwrap().shape(), &[10, t, 2]);
    assert_eq!(st.tensor("bin").unwrap().shape(), &[10, t, 2]);
    assert_eq!(Dataset::load(&dir).unwrap(), data);
    std::fs::remove_dir_all(&dir).unwrap();
    let explored = DatasetConfig {
        explore: Some(policies::ExploreConfig {
            probability: 1.0,
            every: 1,
            draw: policies::Draw::Bounds,
        }),
        trajectories: 4,
        ..cfg.clone()
    };
    let e = generate(&explored, false).unwrap();
    assert!(
        e.applied
            .chunks(2)
            .all(|u| u[0].abs() == 4.0 && u[1].abs() == 2.0)
    );
    // A network trained on these data refuses the same system with one channel and one drive.
    let mut one = (**cfg.custom.as_ref().unwrap()).clone();
    one.more_controls.clear();
    one.channels.truncate(1);
    let spec = physics::EpisodeSpec {
        model: physics::ModelSpec::Custom(std::sync::Arc::new(one)),
        more_controls: Vec::new(),
        ..cfg.spec(0, [0.0, 0.0, 1.0]).unwrap()
    };
    assert_eq!(cfg.mismatch(&cfg.spec(0, [0.0, 0.0, 1.0]).unwrap()), None);
    let why = cfg.mismatch(&spec).unwrap();
    assert!(
        why.contains("reads 2 record channels and answers 2 controls"),
        "{why}"
    );
    let wrong = DatasetConfig {
        more_bins: Vec::new(),
        ..cfg
    };
    let err = wrong.validate().unwrap_err().to_string();
    assert!(err.contains("2 controls and the data bins 1"), "{err}");
}
