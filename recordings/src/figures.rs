//! The MCAP writer's performance figure, shared by `qloop bench` and `cargo bench`, and the
//! Measurement payload the loop figures send.

use crate::{McapLog, RecordingError, Result};
use messages::{Wire, v1};
use physics::WienerNoise;
use physics::figures::{Figure, figure};
use prost::Message;
use std::time::Instant;

/// The controller id of the loop benchmark (also the `controller` field of the ping-pong's pongs,
/// so both carry payloads of the same size).
pub const BENCH_CONTROLLER: &str = "bench-zero";

/// A `Measurement` of step `step` with one record increment, as the simulator publishes it.
pub fn measurement_bytes(step: u64, dr: f64) -> Vec<u8> {
    v1::Measurement {
        episode: 1,
        step,
        t: (step + 1) as f64 * 0.03,
        dr: vec![dr],
        applied: Some(0.0),
        more_applied: Vec::new(),
        active: BENCH_CONTROLLER.into(),
        spec_digest: 0x5eed_5eed_5eed_5eed,
    }
    .encode_to_vec()
}

/// `mcap_write_msgs_per_s`: `McapLog` create, `n` Measurement messages on one topic, finish.
/// `n` messages are encoded before the timing.
pub fn mcap_figure(n: usize) -> Result<Figure> {
    let mut noise = WienerNoise::new(9, 0, 0.03);
    let payloads: Vec<Vec<u8>> = (0..n as u64)
        .map(|k| measurement_bytes(k, noise.standard_normal() * 0.03f64.sqrt()))
        .collect();
    let bytes: usize = payloads.iter().map(Vec::len).sum();
    let topic = "qloop/run/bench/measurement";
    let mut best = f64::INFINITY;
    for rep in 0..3 {
        let tmp = tempfile::tempdir().map_err(|source| RecordingError::Io {
            path: "a temporary folder".into(),
            source,
        })?;
        let path = tmp.path().join(format!("bench-{rep}.mcap"));
        let start = Instant::now();
        let mut log = McapLog::create(&path)?;
        for (k, p) in payloads.iter().enumerate() {
            let t = 1_000_000_000 + k as u64 * 30_000_000;
            log.write(topic, v1::Measurement::FULL_NAME, p, t, t)?;
        }
        log.finish()?;
        best = best.min(start.elapsed().as_secs_f64());
    }
    Ok(figure(
        "mcap_write_msgs_per_s",
        n as f64 / best,
        "msgs/s",
        &format!(
            "recordings::McapLog (zstd chunks): create, {n} distinct Measurement messages ({:.1} B each) on one topic, finish; best of 3",
            bytes as f64 / n as f64
        ),
    ))
}
