//! The batched qubit path (`physics::qubit_batch`): every lane of a block is bit-identical to
//! the same trajectory stepped alone by `Stepper::simulate`, whatever its block and whichever
//! instruction set runs it; ensembles on it equal the one-trajectory ensembles bit for bit,
//! on any number of threads; and its ensemble mean obeys the Lindblad equation.

use physics::ensemble::{
    Accumulator, BatchedQubit, CHUNK, OpenLoop, Probe, Target, open_loop_trajectory, run_parallel,
    run_parallel_blocks,
};
use physics::models::{Qubit, QubitParams};
use physics::{LANES, Lindblad, Mat2, QubitLanes, Scheme, State, Stepper, WienerNoise};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn qubit(eta: f64, eps: f64) -> Qubit {
    Qubit::new(QubitParams {
        eps,
        kappa: 1.0,
        eta,
        phi: 0.0,
    })
    .unwrap()
}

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
    let mut a = QubitLanes::splat(&Mat2::IDENTITY);
    for l in 0..LANES {
        // Random mixed states: Bloch vectors inside the ball.
        let r: [f64; 3] = std::array::from_fn(|_| 0.5 * (2.0 * rng.random::<f64>() - 1.0));
        a.r00[l] = 0.5 * (1.0 + r[2]);
        a.r11[l] = 0.5 * (1.0 - r[2]);
        a.re01[l] = 0.5 * r[0];
        a.im01[l] = -0.5 * r[1];
    }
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
