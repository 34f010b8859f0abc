//! `qloop replay F.mcap`: re-feed a recording to a policy and compare its controls.

use crate::recording::{DamageArgs, read_checked};
use crate::replay::replay;
use anyhow::{Result, bail};
use clap::Args;
use serde_json::json;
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
    /// Whether a damaged file is an error.
    #[command(flatten)]
    pub damage: DamageArgs,
}

/// Entry point of `qloop replay`; fails (exit 1) at the first divergence.
pub fn run(args: ReplayArgs) -> Result<()> {
    crate::flags::non_negative("tolerance", args.tolerance)?;
    let rec = read_checked(&args.file, args.damage)?;
    let c = replay(
        &rec,
        args.policy.as_deref(),
        args.weights.as_deref(),
        args.tolerance,
    )?;
    if args.json {
        let mut v = serde_json::to_value(&c)?;
        v["damage"] = json!(rec.damage);
        println!("{}", serde_json::to_string(&v)?);
    }
    // With --allow-damaged: say that only the part before the damage was compared.
    let partial = rec.damage.as_ref().map_or(String::new(), |d| {
        format!(
            " (only the {} messages before the damage {d})",
            rec.messages.len()
        )
    });
    let left_out = c.left_out_note();
    match &c.divergence {
        None => {
            if !args.json {
                println!(
                    "replay ok: {} episodes, {} controls identical{partial}{left_out}",
                    c.episodes, c.compared
                );
            }
            Ok(())
        }
        Some(d) => bail!(
            "replay diverged at run {} episode {} step {}: {} recorded {:e} ({:#018x}), computed {:e} ({:#018x}) after {} matching controls{partial}",
            d.run,
            d.episode,
            d.step,
            d.what,
            d.recorded,
            d.recorded.to_bits(),
            d.computed,
            d.computed.to_bits(),
            c.compared - 1,
        ),
    }
}
