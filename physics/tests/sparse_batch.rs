//! The batched path of the models without a fixed-size kernel (`physics::sparse_batch`): the
//! cavity and the Ising chain under Rouchon, the chain under the SSE. Every lane of a block is
//! bit-identical to the same trajectory stepped alone by `Stepper::simulate`, with any mix of
//! controls per lane and on either instruction set; ensembles on it equal the one-trajectory
//! ensembles bit for bit on any thread count; and its ensemble mean obeys the Lindblad equation.

use physics::ensemble::{
    Accumulator, BatchedSparse, CHUNK, OpenLoop, Probe, Target, open_loop_trajectory, run_parallel,
};
use physics::models::{IsingChain, IsingParams, MeasurementNorm, QubitCavity, QubitCavityParams};
use physics::{LANES, Lindblad, Model, Scheme, State, StateLanes, Stepper, WienerNoise, spectrum};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn cavity(eta: f64, d: usize) -> QubitCavity {
    QubitCavity::new(QubitCavityParams {
        eta,
        d,
        ..Default::default()
    })
    .unwrap()
}

fn cavity_init(d: usize) -> State {
    State::from_bloch([0.6, 0.0, 0.8])
        .unwrap()
        .tensor(&State::basis(d, 0).unwrap())
}

fn chain(n: usize, eta: f64) -> IsingChain {
    IsingChain::new(IsingParams {
        n,
        eta,
        norm: MeasurementNorm::PerSpin,
        ..Default::default()
    })
    .unwrap()
}

fn chain_ground(m: &IsingChain) -> State {
    State::Pure(
        spectrum::ground_state(m, m.params().lambda_0)
            .unwrap()
            .ground_state,
    )
}

/// Asserts that blocks from `first` (its first n lanes, n = 1..=LANES) add exactly the rows the
/// trajectories stepped alone add.
fn assert_lanes_are_trajectories(
    model: &dyn Model,
    scheme: Scheme,
    init: &State,
    target: Option<Target>,
    lambda: f64,
    dt: f64,
    steps: usize,
) {
    let mut stepper = Stepper::new(model, scheme, dt).unwrap();
    let probe = Probe::new(model, target, &[lambda]).unwrap();
    let path = BatchedSparse::of(&stepper, &probe).expect("a batched path");
    let len = (steps + 1) * probe.names().len();
    let run = OpenLoop {
        init,
        lambda: lambda.into(),
        steps,
        seed: 7,
        dt,
    };
    for first in [0, 13] {
        let mut acc = Accumulator::new(len);
        let alone: Vec<Accumulator> = (0..LANES as u64)
            .map(|t| {
                let mut row = vec![0.0; len];
                let mut noise = WienerNoise::new(7, first + t, dt);
                open_loop_trajectory(
                    &mut stepper,
                    init,
                    &[lambda],
                    steps,
                    &mut noise,
                    &probe,
                    &mut row,
                )
                .unwrap();
                acc.add(&row);
                acc.clone()
            })
            .collect();
        for (n, want) in (1..=LANES).zip(&alone) {
            let mut got = Accumulator::new(len);
            path.block(run, first, n, &mut got).unwrap();
            // Accumulator equality is bitwise on every sum.
            assert_eq!(
                &got,
                want,
                "{} {scheme:?}, lambda {lambda}, block from {first}, {n} lanes",
                model.name()
            );
        }
    }
}

#[test]
fn cavity_lanes_are_the_trajectories_stepped_alone_bit_for_bit() {
    for (eta, lambda) in [(0.7, 0.0), (0.7, 1.5), (1.0, -2.0)] {
        let m = cavity(eta, 6);
        let target = Some(Target::Bloch([0.0, 1.0, 0.0]));
        assert_lanes_are_trajectories(
            &m,
            Scheme::Rouchon,
            &cavity_init(6),
            target,
            lambda,
            0.01,
            200,
        );
    }
}

/// A model file's qubit with unmeasured T1 and dephasing (no fixed-size kernel serves it) and a
/// cavity with an undetected loss: the batched lanes step as the trajectories alone.
#[test]
fn lanes_with_unmeasured_dissipators_are_the_trajectories_alone_bit_for_bit() {
    let path =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../systems/qubit-dispersive.toml");
    let file = physics::model_file::ModelFile::read(&path, &[]).unwrap();
    let model = file.model().unwrap();
    assert_eq!(model.dissipators().len(), 2);
    let init = State::from_bloch([0.0, 0.0, 1.0]).unwrap();
    let target = Some(Target::Bloch([0.0, 1.0, 0.0]));
    assert_lanes_are_trajectories(&model, Scheme::Rouchon, &init, target, 0.7, 0.01, 150);
}

#[test]
fn ising_lanes_are_the_trajectories_stepped_alone_bit_for_bit() {
    // Dimensions 4, 8 and 16: nalgebra's norm sums in blocks of eight, then the tail.
    for n in [2, 3, 4] {
        let m = chain(n, 1.0);
        let init = chain_ground(&m);
        let target = spectrum::ground_state(&m, m.params().lambda_t)
            .unwrap()
            .ground_state;
        for lambda in [0.0, 3.0] {
            assert_lanes_are_trajectories(
                &m,
                Scheme::Sse,
                &init,
                Some(Target::Pure(target.clone())),
                lambda,
                0.002,
                150,
            );
            // The split SSE at a step with several substeps.
            assert_lanes_are_trajectories(
                &m,
                Scheme::SseSplit,
                &init,
                Some(Target::Pure(target.clone())),
                lambda,
                0.1,
                40,
            );
        }
    }
    // Density matrices at eta < 1 (no pure target: that column has no lane-wise form).
    let m = chain(3, 0.7);
    let init = chain_ground(&m).into_density();
    assert_lanes_are_trajectories(&m, Scheme::Rouchon, &init, None, 1.0, 0.002, 150);
    let stepper = Stepper::new(&m, Scheme::Rouchon, 0.002).unwrap();
    let ground = spectrum::ground_state(&m, 0.0).unwrap().ground_state;
    let pure_target = Probe::new(&m, Some(Target::Pure(ground)), &[0.0]);
    assert!(BatchedSparse::of(&stepper, &pure_target.unwrap()).is_none());
    // Euler has no batched form.
    assert!(
        Stepper::new(&m, Scheme::Euler, 0.002)
            .unwrap()
            .sparse_batch()
            .is_none()
    );
}

/// Per-lane controls (zeros among them, which the combination skips on their lane) and random
/// records: the AVX2 and portable paths and the one-trajectory stepper agree bit for bit.
#[test]
fn mixed_controls_agree_with_the_stepper_on_both_instruction_sets() {
    // The split SSE at a step where lanes take one, two or three substeps by their control.
    let models: Vec<(Box<dyn Model>, Scheme, State, f64)> = vec![
        (
            Box::new(cavity(0.7, 4)),
            Scheme::Rouchon,
            cavity_init(4),
            0.01,
        ),
        (
            Box::new(chain(3, 1.0)),
            Scheme::Sse,
            chain_ground(&chain(3, 1.0)),
            0.01,
        ),
        (
            Box::new(chain(3, 1.0)),
            Scheme::SseSplit,
            chain_ground(&chain(3, 1.0)),
            0.08,
        ),
        (
            Box::new(chain(4, 1.0)),
            Scheme::SseSplit,
            chain_ground(&chain(4, 1.0)),
            0.05,
        ),
    ];
    for (model, scheme, init, dt) in models {
        let mut stepper = Stepper::new(model.as_ref(), scheme, dt).unwrap();
        let fast = stepper.sparse_batch().unwrap();
        let mut portable = fast.clone().portable();
        let mut fast = fast;
        assert!(!portable.uses_avx2());
        let mut a = StateLanes::splat(&init);
        let mut b = a.clone();
        let mut alone: Vec<State> = vec![init.clone(); LANES];
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        for step in 0..120 {
            let lambda: [f64; LANES] = std::array::from_fn(|l| {
                if (l + step) % 3 == 0 {
                    0.0
                } else {
                    8.0 * rng.random::<f64>() - 4.0
                }
            });
            let dw = [std::array::from_fn(|_| 0.2 * (rng.random::<f64>() - 0.5))];
            let (mut dra, mut drb) = ([[0.0; LANES]], [[0.0; LANES]]);
            fast.simulate(&mut a, &lambda, &dw, &mut dra);
            portable.simulate(&mut b, &lambda, &dw, &mut drb);
            assert_eq!(dra[0].map(f64::to_bits), drb[0].map(f64::to_bits));
            for (l, s) in alone.iter_mut().enumerate() {
                let mut dr = [0.0];
                stepper
                    .simulate(s, lambda[l], &[dw[0][l]], &mut dr)
                    .unwrap();
                assert_eq!(
                    dr[0].to_bits(),
                    dra[0][l].to_bits(),
                    "{} {scheme:?} lane {l} step {step}",
                    model.name()
                );
            }
        }
        assert_eq!(a, b);
        for (l, s) in alone.iter().enumerate() {
            assert_eq!(&a.lane(l), s, "{} {scheme:?} lane {l}", model.name());
            assert!((s.trace() - 1.0).abs() < 1e-12);
        }
    }
}

#[test]
fn batched_ensembles_equal_the_one_trajectory_ensembles_on_any_thread_count() {
    let m = cavity(0.7, 4);
    let (dt, steps, lambda) = (0.01, 40, 0.5);
    let stepper = Stepper::new(&m, Scheme::Rouchon, dt).unwrap();
    let probe = Probe::new(&m, Some(Target::Bloch([0.0, 1.0, 0.0])), &[lambda]).unwrap();
    let path = BatchedSparse::of(&stepper, &probe).unwrap();
    let init = cavity_init(4);
    let row = (steps + 1) * probe.names().len();
    let traj = CHUNK + 11;
    let scalar = run_parallel(
        traj,
        row,
        1,
        || stepper.clone(),
        |st, k, out| {
            let mut noise = WienerNoise::new(5, k as u64, dt);
            open_loop_trajectory(st, &init, &[lambda], steps, &mut noise, &probe, out)
        },
        &|_| {},
    )
    .unwrap();
    let run = OpenLoop {
        init: &init,
        lambda: lambda.into(),
        steps,
        seed: 5,
        dt,
    };
    for threads in [1, 2] {
        let batched = path.ensemble(run, traj, threads, &|_| {}).unwrap();
        assert_eq!(batched.count(), traj as u64);
        assert_eq!(batched, scalar, "{threads} threads");
    }
}

/// The ensemble mean of every density-matrix element over batched trajectories against the
/// Lindblad solution, within `5` standard errors plus the weak O(dt) allowance `2 dt`; unit trace
/// on every lane.
fn assert_batched_mean_is_lindblad(model: &dyn Model, scheme: Scheme, init: &State, lambda: f64) {
    let (dt, steps, traj) = (0.005, 400, 1504);
    let stepper = Stepper::new(model, scheme, dt).unwrap();
    let mut batch = stepper.sparse_batch().unwrap();
    let dim = model.dim();
    let mut sum = nalgebra::DMatrix::<num_complex::Complex64>::zeros(dim, dim);
    let mut sq_re = nalgebra::DMatrix::<f64>::zeros(dim, dim);
    let mut sq_im = nalgebra::DMatrix::<f64>::zeros(dim, dim);
    for first in (0..traj as u64).step_by(LANES) {
        let mut noise = physics::qubit_batch::LaneNoise::new(2024, first, dt);
        let mut s = batch.lanes_of(init).unwrap();
        let (mut dw, mut dr) = ([[0.0; LANES]], [[0.0; LANES]]);
        for _ in 0..steps {
            noise.fill_channels(&mut dw);
            batch.simulate(&mut s, &[lambda; LANES], &dw, &mut dr);
        }
        for l in 0..LANES {
            let lane = s.lane(l);
            assert!((lane.trace() - 1.0).abs() < 1e-10);
            let rho = lane.to_density();
            sq_re += rho.map(|z| z.re * z.re);
            sq_im += rho.map(|z| z.im * z.im);
            sum += rho;
        }
    }
    let exact =
        Lindblad::new(model).evolve(&init.to_density(), lambda, steps as f64 * dt, 4 * steps);
    let n = traj as f64;
    let mut worst: f64 = 0.0;
    for i in 0..dim {
        for j in 0..dim {
            let mean = sum[(i, j)] / n;
            let se_re = ((sq_re[(i, j)] / n - mean.re * mean.re).max(0.0) / (n - 1.0)).sqrt();
            let se_im = ((sq_im[(i, j)] / n - mean.im * mean.im).max(0.0) / (n - 1.0)).sqrt();
            for (d, se) in [
                ((mean.re - exact[(i, j)].re).abs(), se_re),
                ((mean.im - exact[(i, j)].im).abs(), se_im),
            ] {
                let bound = 5.0 * se + 2.0 * dt;
                worst = worst.max(d / bound);
                assert!(
                    d <= bound,
                    "{} ({i},{j}): {mean} vs {}",
                    model.name(),
                    exact[(i, j)]
                );
            }
        }
    }
    eprintln!(
        "{} {scheme:?}: largest deviation {worst:.2} of its bound",
        model.name()
    );
}

#[test]
fn the_batched_cavity_and_chain_means_are_lindblad() {
    let m = QubitCavity::new(QubitCavityParams {
        eta: 0.7,
        kappa: 1.0,
        d: 6,
        ..Default::default()
    })
    .unwrap();
    assert_batched_mean_is_lindblad(&m, Scheme::Rouchon, &cavity_init(6), 0.8);
    let c = IsingChain::new(IsingParams {
        n: 3,
        g: 1.0,
        h: 0.5,
        kappa: 0.6,
        eta: 1.0,
        norm: MeasurementNorm::PerSpin,
        lambda_0: -0.2,
        lambda_t: 1.0,
        ..Default::default()
    })
    .unwrap();
    let ground = chain_ground(&c);
    assert_batched_mean_is_lindblad(&c, Scheme::Sse, &ground, 0.4);
    assert_batched_mean_is_lindblad(&c, Scheme::SseSplit, &ground, 0.4);
    assert_batched_mean_is_lindblad(&c, Scheme::Rouchon, &ground.into_density(), 0.4);
}

/// A block of cavity episodes (different noise streams, some lanes unused) steps as their
/// simulators do, bit for bit, under per-lane controls.
#[test]
fn a_simulator_block_is_its_episodes_simulated_alone() {
    use physics::{EpisodeSpec, Simulator, SimulatorBlock, presets};
    let base = EpisodeSpec {
        steps: 120,
        ..presets::CAVITY.spec(presets::PAPER_INITIAL_BLOCH).unwrap()
    };
    let other_start = presets::CAVITY.spec([0.0, 0.6, 0.8]).unwrap().initial;
    let specs: Vec<EpisodeSpec> = (0..5)
        .map(|e| EpisodeSpec {
            episode: 3 + e,
            seed: if e == 2 { 9 } else { base.seed },
            initial: if e == 3 {
                other_start.clone()
            } else {
                base.initial.clone()
            },
            ..base.clone()
        })
        .collect();
    let mut block = SimulatorBlock::new(&specs)
        .unwrap()
        .expect("the cavity has a block");
    let mut alone: Vec<Simulator> = specs
        .iter()
        .map(|s| Simulator::new(s.clone()).unwrap())
        .collect();
    for step in 0..base.steps {
        let lambda: [f64; LANES] = std::array::from_fn(|l| ((step * 7 + l * 3) % 9) as f64 - 4.0);
        let dr = block.advance(&lambda).unwrap().unwrap()[0];
        for (l, sim) in alone.iter_mut().enumerate() {
            let want = sim.advance(lambda[l]).unwrap().unwrap()[0];
            assert_eq!(dr[l].to_bits(), want.to_bits(), "step {step}, lane {l}");
        }
    }
    assert!(block.advance(&[0.0; LANES]).unwrap().is_none());
    for (l, sim) in alone.iter().enumerate() {
        assert_eq!(block.truth(l), sim.truth());
        assert_eq!(&block.state(l), sim.state());
        assert_eq!(block.spec(l), sim.spec());
    }
    // The bare qubit's block, on its own kernel.
    let q = EpisodeSpec {
        steps: 80,
        ..presets::FIG2.spec()
    };
    let qspecs: Vec<EpisodeSpec> = (0..3)
        .map(|e| EpisodeSpec {
            episode: e,
            ..q.clone()
        })
        .collect();
    let mut qblock = SimulatorBlock::new(&qspecs)
        .unwrap()
        .expect("the qubit has a block");
    let mut qalone: Vec<Simulator> = qspecs
        .iter()
        .map(|s| Simulator::new(s.clone()).unwrap())
        .collect();
    for step in 0..q.steps {
        let (f, e) = qblock.fidelity_energy();
        let lambda: [f64; LANES] = std::array::from_fn(|l| ((step + l) % 5) as f64 - 2.0);
        for (l, sim) in qalone.iter().enumerate() {
            let t = sim.truth();
            assert_eq!(
                (f[l], e[l]),
                (t.fidelity, t.energy),
                "step {step}, lane {l}"
            );
            assert_eq!(&qblock.state(l), sim.state());
        }
        let dr = qblock.advance(&lambda).unwrap().unwrap()[0];
        for (l, sim) in qalone.iter_mut().enumerate() {
            let want = sim.advance(lambda[l]).unwrap().unwrap()[0];
            assert_eq!(dr[l].to_bits(), want.to_bits(), "step {step}, lane {l}");
        }
    }
    // Episodes of different specs, too many episodes, or none, are refused.
    let mut other = specs.clone();
    other[1].steps = 7;
    assert!(SimulatorBlock::new(&other).is_err());
    assert!(SimulatorBlock::new(&vec![base.clone(); LANES + 1]).is_err());
    assert!(SimulatorBlock::new(&[]).is_err());
}
