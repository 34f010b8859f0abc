//! Estimates of the memory a command's sizes need, from the records it keeps, so that sizes
//! beyond the machine are refused ([`crate::limits::check_memory`]) before anything is
//! allocated. They count what grows with the flags (episodes, steps, trajectories, runs);
//! states, operators, networks and sessions come on top, so they are lower bounds.

use messages::v1;
use physics::ensemble::CHUNK;
use physics::{EpisodeSpec, TargetSpec};
use sim_node::EpisodeReport;
use std::mem::size_of;
use std::path::Path;

/// The smallest heap block glibc's allocator hands out (a small `Vec` takes at least this).
const MIN_BLOCK: u128 = 32;

/// `a * b * ...`, saturating at `u128::MAX`.
fn product(xs: &[u128]) -> u128 {
    xs.iter().fold(1, |a, &b| a.saturating_mul(b))
}

/// The heap block of a vector of `n` items of `size` bytes.
fn heap(n: u128, size: usize) -> u128 {
    match n {
        0 => 0,
        n => product(&[n, size as u128]).max(MIN_BLOCK),
    }
}

/// `size_of::<T>()` as `u128`.
fn size<T>() -> u128 {
    size_of::<T>() as u128
}

/// One episode spec: the struct, its initial state and its target.
pub fn spec(s: &EpisodeSpec) -> u128 {
    let target = match &s.target {
        TargetSpec::Bloch(_) => 0,
        TargetSpec::Pure { re, im } => heap(re.len() as u128, 8) + heap(im.len() as u128, 8),
    };
    size::<EpisodeSpec>()
        + heap(s.initial.re.len() as u128, 8)
        + heap(s.initial.im.len() as u128, 8)
        + target
}

/// `count` copies of spec `s` (a simulator builds every episode's spec up front).
pub fn specs(s: &EpisodeSpec, count: u64) -> u128 {
    product(&[u128::from(count), spec(s)])
}

/// What a simulator keeps of each served episode of `s` until it returns: the report with
/// the fidelity, applied control, latency and record `dr` (`channels` numbers) of every step.
pub fn episode_reports(s: &EpisodeSpec, channels: usize, episodes: u64) -> u128 {
    let per_step = 3 * size::<f64>() + size::<Vec<f64>>() + heap(channels as u128, 8);
    let report = size::<EpisodeReport>().saturating_add(product(&[s.steps as u128, per_step]));
    product(&[u128::from(episodes), report])
}

/// The history a simulator keeps of the episode in progress (answered to late controllers):
/// one measurement message per step.
pub fn history(s: &EpisodeSpec, channels: usize) -> u128 {
    let per_step = size::<v1::Measurement>() + heap(channels as u128, 8);
    product(&[s.steps as u128, per_step])
}

/// `physics::ensemble::run_parallel` over `traj` trajectories with rows of `row_len` numbers
/// on `threads` threads: one accumulator (sums and sums of squares) per chunk of
/// [`CHUNK`] trajectories until they are merged, and each thread's row and accumulator.
pub fn parallel_ensemble(traj: u128, row_len: u128, threads: u128) -> u128 {
    let row = heap(row_len, 8);
    let accumulator = 2 * row;
    let chunks = traj.div_ceil(CHUNK as u128);
    product(&[
        chunks.saturating_add(threads).saturating_add(1),
        accumulator,
    ])
    .saturating_add(product(&[threads, row]))
}

/// A teacher dataset of `trajectories` x `steps`: the generated trajectories (record, label,
/// bin and applied control per step, 4 bytes each) and the dataset they are copied into.
pub fn dataset(trajectories: u128, steps: u128) -> u128 {
    let per_step = 4 * size::<f32>();
    let trajectory = 4 * (size::<Vec<f32>>() + heap(steps, 4)) + 9 * size::<f32>();
    let in_dataset = product(&[steps, per_step]) + 9 * size::<f32>();
    product(&[trajectories, trajectory.saturating_add(in_dataset)])
}

/// `count` control strings of the decision transformer's training (pre-training set,
/// buffer, rollouts), each with its record and action per segment.
pub fn rollouts(count: u128, segments: u128) -> u128 {
    let each = size::<learning::refine::Rollout>() + heap(segments, 4) + heap(segments, 4);
    product(&[count, each])
}

/// `count` byte buffers of `each` bytes (e.g. encoded messages held in memory).
pub fn byte_buffers(count: u128, each: usize) -> u128 {
    product(&[count, size::<Vec<u8>>() + heap(1, each)])
}

/// Bytes of the files directly in `dirs` (a dataset's shards): `qloop train` holds each
/// loaded dataset and the joined copy, twice this. Unreadable folders count 0 (loading them
/// reports the error).
pub fn files_in(dirs: &[impl AsRef<Path>]) -> u128 {
    dirs.iter()
        .filter_map(|d| std::fs::read_dir(d).ok())
        .flatten()
        .filter_map(|e| e.ok()?.metadata().ok())
        .filter(|m| m.is_file())
        .map(|m| u128::from(m.len()))
        .sum()
}

#[cfg(test)]
mod tests {
    use super::*;
    use physics::models::{ModelSpec, QubitParams};
    use physics::{Scheme, State, StateData};

    fn qubit_spec(steps: usize) -> EpisodeSpec {
        EpisodeSpec {
            model: ModelSpec::Qubit(QubitParams::default()),
            scheme: Scheme::Rouchon,
            dt: 0.03,
            steps,
            seed: 0,
            episode: 0,
            initial: StateData::from_state(&State::from_bloch([0.0, 0.0, 1.0]).unwrap()),
            target: TargetSpec::Bloch([0.0, 1.0, 0.0]),
            lambda_min: -4.0,
            lambda_max: 4.0,
            initial_control: 0.0,
            delay_steps: 0,
            detector_bandwidth: 0.0,
            more_controls: Vec::new(),
            target_follows_drift: false,
        }
    }

    #[test]
    fn estimates_grow_with_every_size_and_saturate() {
        let s = qubit_spec(100);
        assert_eq!(specs(&s, 10), 10 * spec(&s));
        assert!(spec(&s) >= size::<EpisodeSpec>() + 2 * 4 * 8);
        let one = episode_reports(&s, 1, 1);
        assert!(one >= 100 * (3 * 8 + 24 + 8));
        assert_eq!(episode_reports(&s, 1, 7), 7 * one);
        let huge = episode_reports(&qubit_spec(u32::MAX as usize), 1, u64::MAX);
        assert!(huge > 1 << 100, "{huge}");
        // 1e12 trajectories of 1e9 steps x 5 columns: ~2.5 bytes per trajectory step.
        let e = parallel_ensemble(1_000_000_000_000, 5 * 1_000_000_001, 2);
        assert!(e > 2 * 1_000_000_000_000u128 * 1_000_000_000, "{e}");
        assert!(parallel_ensemble(1000, 505, 2) < 1 << 20);
        assert_eq!(dataset(0, 100), 0);
        assert!(dataset(1000, 100) >= 1000 * 100 * 32);
        assert!(history(&s, 1) >= 100 * size::<v1::Measurement>());
        assert!(rollouts(10, 40) >= 10 * 2 * 40 * 4);
        assert_eq!(rollouts(10, 40), 10 * rollouts(1, 40));
    }

    #[test]
    fn files_in_sums_the_folder() {
        let dir = std::env::temp_dir().join(format!("qloop-footprint-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        std::fs::write(dir.join("a"), [0u8; 100]).unwrap();
        std::fs::write(dir.join("b"), [0u8; 23]).unwrap();
        assert_eq!(files_in(&[&dir]), 123);
        assert_eq!(files_in(&[dir.join("missing")]), 0);
        std::fs::remove_dir_all(&dir).ok();
    }
}
