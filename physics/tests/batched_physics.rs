//! The physics checks of the one-trajectory steppers, run on the batched qubit path itself
//! (`QubitBatch::simulate`, and `simulate_summed`, the ensemble's): positivity at a large step,
//! the strong order of the Rouchon-Ralph map on refined Brownian paths, and the filter driven
//! by a lane's record equal to the lane's state. (The Lindblad ensemble is in `batched.rs`.)

mod common;

use common::{qubit, strong_order_slope};
use physics::models::Qubit;
use physics::qubit_batch::LaneNoise;
use physics::{Filter, LANES, QubitBatch, QubitLanes, Scheme, State, Stepper};

fn batch(model: &Qubit, dt: f64) -> QubitBatch {
    Stepper::new(model, Scheme::Rouchon, dt)
        .unwrap()
        .qubit_batch()
        .unwrap()
}

/// One step of the general (`summed = false`) or the ensemble's step.
fn step(
    b: &QubitBatch,
    summed: bool,
    s: &mut QubitLanes,
    lambda: &[f64; LANES],
    dw: &[f64; LANES],
    dr: &mut [f64; LANES],
) {
    if summed {
        b.simulate_summed(s, lambda, dw, dr);
    } else {
        b.simulate(s, lambda, dw, dr);
    }
}

/// The smaller eigenvalue of lane `l` and its trace error.
fn eigen_and_trace(s: &QubitLanes, l: usize) -> (f64, f64) {
    let (a, d) = (s.r00[l], s.r11[l]);
    let b2 = s.re01[l] * s.re01[l] + s.im01[l] * s.im01[l];
    let tr = a + d;
    let gap = ((a - d) * (a - d) + 4.0 * b2).sqrt();
    (0.5 * (tr - gap), (tr - 1.0).abs())
}

#[test]
fn the_batched_step_keeps_every_lane_a_state_at_a_large_step() {
    // dt = 0.2 under a strong drive, where Euler loses positivity (positivity.rs): 4 blocks of
    // 500 steps, every lane at every step positive and of unit trace.
    let dt = 0.2;
    let model = qubit(1.0, 0.5);
    let b = batch(&model, dt);
    let init = QubitLanes::of_state(&State::from_bloch([0.0, 0.6, -0.8]).unwrap()).unwrap();
    for summed in [false, true] {
        let (mut min_eig, mut trace_err) = (f64::INFINITY, 0.0f64);
        for block in 0..4 {
            let mut s = init;
            let mut noise = LaneNoise::new(5, block * LANES as u64, dt);
            let (mut dw, mut dr) = ([0.0; LANES], [0.0; LANES]);
            for k in 0..500 {
                let lambda = [if k % 40 < 20 { 4.0 } else { -4.0 }; LANES];
                noise.fill(&mut dw);
                step(&b, summed, &mut s, &lambda, &dw, &mut dr);
                for l in 0..LANES {
                    let (e, t) = eigen_and_trace(&s, l);
                    min_eig = min_eig.min(e);
                    trace_err = trace_err.max(t);
                }
            }
        }
        assert!(min_eig > -1e-12, "summed {summed}: eigenvalue {min_eig}");
        assert!(
            trace_err < 1e-12,
            "summed {summed}: trace error {trace_err}"
        );
    }
}

const FINE_LEVEL: u32 = 13;

/// Each lane's final state at `T = 1` on `level`'s grid, its increments the fine ones summed.
fn final_lanes(b: &QubitBatch, summed: bool, fine: &[[f64; LANES]], level: u32) -> QubitLanes {
    let factor = 1usize << (FINE_LEVEL - level);
    let mut s = QubitLanes::of_state(&State::from_bloch([0.0, 0.6, -0.8]).unwrap()).unwrap();
    let mut dr = [0.0; LANES];
    for chunk in fine.chunks(factor) {
        let mut dw = [0.0; LANES];
        for l in 0..LANES {
            dw[l] = chunk.iter().map(|d| d[l]).sum();
        }
        step(b, summed, &mut s, &[1.0; LANES], &dw, &mut dr);
    }
    s
}

#[test]
fn the_batched_rouchon_step_has_strong_order_one() {
    // convergence.rs on the batched path: 4 blocks of paths at the fine step 2^-13, each
    // coarser grid's final state against the fine grid's (the reference, same path); the slope
    // of log E|rho_dt - rho_ref| against log dt must lie in [0.85, 1.2], as for the lone step.
    let model = qubit(0.7, 0.5);
    let levels = [5u32, 6, 7, 8, 9];
    for summed in [false, true] {
        let mut err = vec![0.0; levels.len()];
        let reference_batch = batch(&model, 1.0 / (1u64 << FINE_LEVEL) as f64);
        for block in 0..4u64 {
            let fine_dt = 1.0 / (1u64 << FINE_LEVEL) as f64;
            let mut noise = LaneNoise::new(99, block * LANES as u64, fine_dt);
            let mut fine = vec![[0.0; LANES]; 1 << FINE_LEVEL];
            for d in fine.iter_mut() {
                noise.fill(d);
            }
            let reference = final_lanes(&reference_batch, summed, &fine, FINE_LEVEL);
            for (e, &level) in err.iter_mut().zip(&levels) {
                let b = batch(&model, 1.0 / (1u64 << level) as f64);
                let s = final_lanes(&b, summed, &fine, level);
                for l in 0..LANES {
                    let d2 = (s.r00[l] - reference.r00[l]).powi(2)
                        + (s.r11[l] - reference.r11[l]).powi(2)
                        + 2.0 * (s.re01[l] - reference.re01[l]).powi(2)
                        + 2.0 * (s.im01[l] - reference.im01[l]).powi(2);
                    *e += d2.sqrt();
                }
            }
        }
        let order = strong_order_slope(&levels, &err);
        eprintln!("batched Rouchon (summed {summed}) strong order {order:.3}");
        assert!(
            (0.85..=1.2).contains(&order),
            "summed {summed}: order {order}"
        );
    }
}

#[test]
fn a_filter_fed_a_lanes_record_is_the_lanes_state() {
    // Every lane's record drives a lone filter of the same model and initial state: the
    // filter's state is the lane's, bit for bit on the general step and as numbers on the
    // ensemble's (its zeros may carry the other sign). The same records drive the batched
    // filter of another model (`QubitBatch::update`), equal to its lone filters bit for bit.
    let dt = 0.01;
    let model = qubit(0.7, 0.5);
    let b = batch(&model, dt);
    let init = State::from_bloch([0.3, 0.4, 0.5]).unwrap();
    for summed in [false, true] {
        let mut s = QubitLanes::of_state(&init).unwrap();
        // A batched filter that assumes another bias, as a teacher `greedy=eps:E` does: fed
        // the truth's records, it must be lone filters of that model.
        let assumed = qubit(0.7, 0.1);
        let batched_filter = batch(&assumed, dt);
        let mut filtered = s;
        let lone = |m: &Qubit| -> Vec<Filter> {
            (0..LANES)
                .map(|_| Filter::new(m, Scheme::Rouchon, dt, init.clone()).unwrap())
                .collect()
        };
        let (mut filters, mut assumed_filters) = (lone(&model), lone(&assumed));
        let mut noise = LaneNoise::new(3, 0, dt);
        let (mut dw, mut dr) = ([0.0; LANES], [0.0; LANES]);
        for k in 0..500 {
            let lambda: [f64; LANES] =
                std::array::from_fn(|l| 1.5 * ((k as f64) * dt + l as f64).sin());
            noise.fill(&mut dw);
            step(&b, summed, &mut s, &lambda, &dw, &mut dr);
            // The batched filter on the same records: the lone filters' states, bit for bit.
            batched_filter.update(&mut filtered, &lambda, &dr);
            let parts = |s: &QubitLanes, l: usize| [s.r00[l], s.re01[l], s.im01[l], s.r11[l]];
            for (l, f) in assumed_filters.iter_mut().enumerate() {
                f.update(&[lambda[l]], &[dr[l]]).unwrap();
                let lane = QubitLanes::of_state(f.state()).unwrap();
                assert_eq!(
                    parts(&filtered, l).map(f64::to_bits),
                    parts(&lane, 0).map(f64::to_bits),
                    "batched filter, step {k}, lane {l}"
                );
            }
            for (l, f) in filters.iter_mut().enumerate() {
                f.update(&[lambda[l]], &[dr[l]]).unwrap();
                let lane = QubitLanes::of_state(f.state()).unwrap();
                let (got, want) = (parts(&s, l), parts(&lane, 0));
                if summed {
                    assert_eq!(got, want, "step {k}, lane {l}");
                } else {
                    assert_eq!(
                        got.map(f64::to_bits),
                        want.map(f64::to_bits),
                        "step {k}, lane {l}"
                    );
                }
            }
        }
    }
}
