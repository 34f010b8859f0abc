//! The batched qubit path (`physics::qubit_batch`): every lane of a block is bit-identical to
//! the same trajectory stepped alone by `Stepper::simulate`, whatever its block and whichever
//! instruction set runs it; ensembles on it equal the one-trajectory ensembles bit for bit,
//! on any number of threads; and its ensemble mean obeys the Lindblad equation.

mod common;

use common::qubit;
use physics::ensemble::{
    Accumulator, BatchedQubit, CHUNK, OpenLoop, Probe, Target, open_loop_trajectory, run_parallel,
    run_parallel_blocks,
};
use physics::models::{Qubit, QubitParams};
use physics::{LANES, Lindblad, Mat2, QubitLanes, Scheme, State, Stepper, WienerNoise};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn paper_initial_state() -> State {
    let x = 2.0 * (35.0f64).sqrt() / 12.0;
    State::from_bloch([x, 0.0, 1.0 / 6.0]).unwrap()
}

/// The accumulated open-loop probe rows of the first `n` trajectories from `first`, for
/// n = 1..=LANES: batched (one block, its first n lanes) and one by one.
fn both_paths(
    model: &Qubit,
    lambda: f64,
    steps: usize,
    first: u64,
) -> (Vec<Accumulator>, Vec<Accumulator>) {
    let dt = 0.01;
    let mut stepper = Stepper::new(model, Scheme::Rouchon, dt).unwrap();
    let probe = Probe::new(model, Some(Target::Bloch([0.0, 1.0, 0.0])), &[lambda]).unwrap();
    let path = BatchedQubit::of(&stepper, &probe).expect("a qubit under rouchon has a batch");
    let len = (steps + 1) * probe.names().len();
    let init = paper_initial_state();
    let run = OpenLoop {
        init: &init,
        lambda: lambda.into(),
        steps,
        seed: 7,
        dt,
    };
    let batched = (1..=LANES)
        .map(|n| {
            let mut acc = Accumulator::new(len);
            path.block(run, first, n, &mut acc).unwrap();
            acc
        })
        .collect();
    let mut acc = Accumulator::new(len);
    let alone = (0..LANES as u64)
        .map(|t| {
            let mut row = vec![0.0; len];
            let mut noise = WienerNoise::new(7, first + t, dt);
            open_loop_trajectory(
                &mut stepper,
                &init,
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
    (batched, alone)
}

#[test]
fn every_lane_is_the_trajectory_stepped_alone_bit_for_bit() {
    for (eta, eps, lambda) in [(0.7, 0.0, 0.0), (1.0, 0.0, 1.3), (0.7, 0.5, -2.0)] {
        let model = qubit(eta, eps);
        for first in [0, 13] {
            let (batched, alone) = both_paths(&model, lambda, 500, first);
            // Accumulator equality is bitwise on every sum: the first n lanes of a block add
            // exactly what the first n trajectories stepped alone add.
            for (n, (b, a)) in batched.iter().zip(&alone).enumerate() {
                assert_eq!(
                    b,
                    a,
                    "eta {eta}, eps {eps}, lambda {lambda}, block from {first}, {} lanes",
                    n + 1
                );
            }
        }
    }
}

#[test]
fn the_avx2_and_portable_paths_give_the_same_bits() {
    let model = qubit(0.7, 0.5);
    let dt = 0.03;
    let stepper = Stepper::new(&model, Scheme::Rouchon, dt).unwrap();
    let fast = stepper.qubit_batch().unwrap();
    let portable = fast.clone().portable();
    assert!(!portable.uses_avx2());
    eprintln!("avx2 path in use: {}", fast.uses_avx2());
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let mut a = random_lanes(&mut rng);
    let mut b = a;
    for _ in 0..200 {
        let lambda: [f64; LANES] = std::array::from_fn(|_| 8.0 * rng.random::<f64>() - 4.0);
        let dw: [f64; LANES] = std::array::from_fn(|_| 0.3 * (rng.random::<f64>() - 0.5));
        let (mut dra, mut drb) = ([0.0; LANES], [0.0; LANES]);
        fast.simulate(&mut a, &lambda, &dw, &mut dra);
        portable.simulate(&mut b, &lambda, &dw, &mut drb);
        assert_eq!(dra.map(f64::to_bits), drb.map(f64::to_bits));
        assert_eq!(a, b);
    }
    for l in 0..LANES {
        let tr = a.r00[l] + a.r11[l];
        assert!((tr - 1.0).abs() < 1e-12, "trace {tr}");
    }
}

#[test]
fn batched_ensembles_equal_the_one_trajectory_ensembles_on_any_thread_count() {
    let model = qubit(0.7, 0.0);
    let dt = 0.03;
    let steps = 60;
    let stepper = Stepper::new(&model, Scheme::Rouchon, dt).unwrap();
    let probe = Probe::new(&model, Some(Target::Bloch([0.0, 1.0, 0.0])), &[0.5]).unwrap();
    let path = BatchedQubit::of(&stepper, &probe).unwrap();
    let init = paper_initial_state();
    let row = (steps + 1) * probe.names().len();
    // Not a multiple of the block or the chunk: the last block is partial.
    let traj = 2 * CHUNK + 11;
    let scalar = run_parallel(
        traj,
        row,
        1,
        || stepper.clone(),
        |st, k, out| {
            let mut noise = WienerNoise::new(5, k as u64, dt);
            open_loop_trajectory(st, &init, &[0.5], steps, &mut noise, &probe, out)
        },
        &|_| {},
    )
    .unwrap();
    for threads in [1, 2] {
        let run = OpenLoop {
            init: &init,
            lambda: 0.5.into(),
            steps,
            seed: 5,
            dt,
        };
        let batched = path.ensemble(run, traj, threads, &|_| {}).unwrap();
        assert_eq!(batched.count(), traj as u64);
        assert_eq!(batched, scalar, "{threads} threads");
    }
    assert!(run_parallel_blocks(10, row, 3, 1, || (), |_, _, _, _| Ok(()), &|_| {}).is_err());
}

#[test]
fn the_batched_ensemble_mean_is_lindblad() {
    // The Bloch vector's ensemble mean against the Lindblad solution (dense RK4), 4000
    // trajectories at eta 0.7: within 5 standard errors plus the weak O(dt) allowance 2 dt.
    let model = qubit(0.7, 0.5);
    let (dt, steps, lambda) = (0.005, 400, 1.3);
    let stepper = Stepper::new(&model, Scheme::Rouchon, dt).unwrap();
    let probe = Probe::new(&model, None, &[lambda]).unwrap();
    let path = BatchedQubit::of(&stepper, &probe).unwrap();
    let k = probe.names().len();
    let init = paper_initial_state();
    let run = OpenLoop {
        init: &init,
        lambda: lambda.into(),
        steps,
        seed: 2024,
        dt,
    };
    let acc = path.ensemble(run, 4000, 2, &|_| {}).unwrap();
    let (mean, sem) = (acc.mean(), acc.sem());
    let lindblad = Lindblad::new(&model);
    let rho0 = init.to_density();
    let ops = ["sx", "sy", "sz"];
    let mut worst: f64 = 0.0;
    for step in (100..=steps).step_by(100) {
        {
            let rho = lindblad.evolve(&rho0, lambda, step as f64 * dt, 1000);
            let exact = State::Density(rho);
            for (j, (name, op)) in physics::Model::observables(&model).iter().enumerate() {
                assert_eq!(*name, ops[j]);
                let want = exact.expect(op).re;
                let (m, s) = (mean[step * k + j], sem[step * k + j]);
                let bound = 5.0 * s + 2.0 * dt;
                worst = worst.max((m - want).abs() / bound);
                assert!(
                    (m - want).abs() < bound,
                    "{name} at step {step}: {m} vs {want}"
                );
            }
        }
    }
    eprintln!("largest deviation {worst:.2} of its bound");
}

/// Random mixed states, one per lane (Bloch vectors inside the ball, `y` included).
fn random_lanes(rng: &mut ChaCha8Rng) -> QubitLanes {
    let mut a = QubitLanes::splat(&Mat2::IDENTITY);
    for l in 0..LANES {
        let r: [f64; 3] = std::array::from_fn(|_| 0.5 * (2.0 * rng.random::<f64>() - 1.0));
        a.r00[l] = 0.5 * (1.0 + r[2]);
        a.r11[l] = 0.5 * (1.0 - r[2]);
        a.re01[l] = 0.5 * r[0];
        a.im01[l] = -0.5 * r[1];
    }
    a
}

#[test]
fn the_summed_step_gives_the_general_steps_numbers() {
    // The built-in qubits' patterns (eps 0 or not, phase 0 or pi/2, eta below 1 or not): the
    // step compiled for the pattern equals the general step as numbers, lane by lane, step by
    // step (`==`, under which an exact zero of either sign is the same number), for random
    // states, controls of both signs (zero and -0 among them) and noise; the paper's initial
    // state keeps an imaginary part of exactly zero, the case where only the sign can differ.
    for (eps, phi, eta) in [
        (0.0, 0.0, 0.7),
        (0.5, 0.0, 0.7),
        (0.0, std::f64::consts::FRAC_PI_2, 1.0),
        (0.5, 1.0, 0.3),
    ] {
        let model = Qubit::new(QubitParams {
            eps,
            kappa: 1.0,
            eta,
            phi,
        })
        .unwrap();
        let batch = Stepper::new(&model, Scheme::Rouchon, 0.03)
            .unwrap()
            .qubit_batch()
            .unwrap();
        assert!(batch.has_pattern_step(), "eps {eps}, phi {phi}");
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        for start in [
            random_lanes(&mut rng),
            QubitLanes::of_state(&paper_initial_state()).unwrap(),
        ] {
            let (mut general, mut summed) = (start, start);
            for step in 0..400 {
                let mut lambda: [f64; LANES] =
                    std::array::from_fn(|_| 8.0 * rng.random::<f64>() - 4.0);
                lambda[0] = 0.0;
                lambda[1] = -0.0;
                let dw: [f64; LANES] = std::array::from_fn(|_| 0.3 * (rng.random::<f64>() - 0.5));
                let (mut drg, mut drs) = ([0.0; LANES], [0.0; LANES]);
                batch.simulate(&mut general, &lambda, &dw, &mut drg);
                batch.simulate_summed(&mut summed, &lambda, &dw, &mut drs);
                assert_eq!(drg, drs, "eps {eps}, phi {phi}, step {step}");
                assert_eq!(general, summed, "eps {eps}, phi {phi}, step {step}");
            }
        }
    }
}

#[test]
fn a_kernel_of_another_pattern_runs_the_general_step() {
    // A sigma_y drive: k1 is real, a pattern with no step of its own.
    use physics::QubitKernel;
    use physics::operators::{sigma_minus, sigma_y, sigma_z};
    let kernel = QubitKernel::new(
        &sigma_z().scaled(0.25.into()),
        &sigma_y().scaled(0.5.into()),
        &sigma_minus(),
        0.7,
        0.03,
    );
    let record = sigma_minus().add_scaled(&sigma_minus().adjoint(), 1.0.into());
    let batch = physics::QubitBatch::new(kernel, &record);
    assert!(!batch.has_pattern_step());
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let start = random_lanes(&mut rng);
    let (mut general, mut summed) = (start, start);
    for _ in 0..100 {
        let lambda: [f64; LANES] = std::array::from_fn(|_| 8.0 * rng.random::<f64>() - 4.0);
        let dw: [f64; LANES] = std::array::from_fn(|_| 0.3 * (rng.random::<f64>() - 0.5));
        let (mut drg, mut drs) = ([0.0; LANES], [0.0; LANES]);
        batch.simulate(&mut general, &lambda, &dw, &mut drg);
        batch.simulate_summed(&mut summed, &lambda, &dw, &mut drs);
        assert_eq!(general.r00.map(f64::to_bits), summed.r00.map(f64::to_bits));
        assert_eq!(
            general.im01.map(f64::to_bits),
            summed.im01.map(f64::to_bits)
        );
    }
}

#[test]
fn lane_noise_draws_each_lanes_stream_in_order() {
    // Three channels a step and single fills mixed, 70 steps: the draws ahead cross their
    // boundary mid-step; lane l must give stream first + l's draws in order all the same.
    let (seed, first, dt) = (21, 40, 0.03);
    let mut lanes = physics::qubit_batch::LaneNoise::new(seed, first, dt);
    let mut alone: Vec<WienerNoise> = (0..LANES as u64)
        .map(|l| WienerNoise::new(seed, first + l, dt))
        .collect();
    let mut dw = vec![[0.0; LANES]; 3];
    for step in 0..70 {
        if step % 5 == 4 {
            let mut one = [0.0; LANES];
            lanes.fill(&mut one);
            for (l, n) in alone.iter_mut().enumerate() {
                let mut want = [0.0];
                n.fill(&mut want);
                assert_eq!(one[l].to_bits(), want[0].to_bits(), "step {step}, lane {l}");
            }
            continue;
        }
        lanes.fill_channels(&mut dw);
        for (l, n) in alone.iter_mut().enumerate() {
            let mut want = [0.0; 3];
            n.fill(&mut want);
            for j in 0..3 {
                assert_eq!(
                    dw[j][l].to_bits(),
                    want[j].to_bits(),
                    "step {step}, lane {l}"
                );
            }
        }
    }
}
