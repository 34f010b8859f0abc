//! `qloop replay F.mcap`: re-feed a recording to a policy and compare its controls.

use crate::replay::replay;
use anyhow::{Result, bail};
use clap::Args;
use recordings::read_recording;
use std::path::PathBuf;

/// Options of `qloop replay`.
#[derive(Args, Clone, Debug)]
pub struct ReplayArgs {
    /// The MCAP file.
    pub file: PathBuf,
    /// Policy to replay [default: the recorded controller's id].
    #[arg(long)]
    pub policy: Option<String>,
    /// Weights of a replayed transformer: a `qloop train` folder or a shipped model
    /// [default: qubit-fig2].
    #[arg(long)]
    pub weights: Option<String>,
    /// Allowed |difference| per control, >= 0 [default: 0, bit-exact].
    #[arg(long, default_value_t = 0.0, allow_hyphen_values = true, value_parser = crate::flags::finite)]
    pub tolerance: f64,
    /// Print one JSON object on stdout.
    #[arg(long)]
    pub json: bool,
}

/// Entry point of `qloop replay`; fails (exit 1) at the first divergence.
pub fn run(args: ReplayArgs) -> Result<()> {
    crate::flags::non_negative("tolerance", args.tolerance)?;
    let rec = read_recording(&args.file)?;
    let c = replay(
        &rec,
        args.policy.as_deref(),
        args.weights.as_deref(),
        args.tolerance,
    )?;
    if args.json {
        println!("{}", serde_json::to_string(&c)?);
    }
    match &c.divergence {
        None => {
            if !args.json {
                println!(
                    "replay ok: {} episodes, {} controls identical",
                    c.episodes, c.compared
                );
            }
            Ok(())
        }
        Some(d) => bail!(
            "replay diverged at run {} episode {} step {}: {} recorded {:e} ({:#018x}), computed {:e} ({:#018x}) after {} matching controls",
            d.run,
            d.episode,
            d.step,
            d.what,
            d.recorded,
            d.recorded.to_bits(),
            d.computed,
            d.computed.to_bits(),
            c.compared - 1
        ),
    }
}
