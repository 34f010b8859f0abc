//! Training step time with 1 and 2 threads (STACK.md: one thread was faster on the 2-core
//! machine): the default small model on a greedy dataset of 100-step trajectories, batch 32.
//!
//! `cargo run --release -p learning --example train_threads [SECONDS_PER_RUN]`

use learning::dataset::generate;
use learning::training::{TrainIo, train};
use learning::{DatasetConfig, ModelConfig, TrainConfig};

fn main() -> anyhow::Result<()> {
    let seconds: f64 = std::env::args()
        .nth(1)
        .map(|s| s.parse())
        .transpose()?
        .unwrap_or(10.0);
    let data = generate(
        &DatasetConfig {
            trajectories: 400,
            ..DatasetConfig::default()
        },
        false,
    )?;
    for threads in [1, 2, 1, 2] {
        let t = train(
            &data,
            &ModelConfig::default(),
            &TrainConfig {
                threads,
                max_seconds: Some(seconds),
                epochs: 1000,
                patience: 1000,
                ..TrainConfig::default()
            },
            &TrainIo::default(),
        )?;
        println!(
            "threads {threads}: {} steps, {:.1} ms per step (batch 32 x 100 steps), val loss {:.4} -> {:.4}",
            t.report.steps,
            t.report.step_ms,
            t.report.initial_val_loss,
            t.report.best_val_loss()
        );
    }
    Ok(())
}
