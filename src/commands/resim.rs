//! `qloop resim F.mcap`: re-simulate a recording and compare every measurement bit for bit.

use crate::recording::{DamageArgs, read_checked};
use crate::replay::resim;
use anyhow::{Result, bail};
use clap::Args;
use serde_json::json;
use std::path::PathBuf;

/// Options of `qloop resim`.
#[derive(Args, Clone, Debug)]
pub struct ResimArgs {
    /// The MCAP file.
    pub file: PathBuf,
    /// Print one JSON object on stdout.
    #[arg(long)]
    pub json: bool,
    /// Whether a damaged file is an error.
    #[command(flatten)]
    pub damage: DamageArgs,
}

/// Entry point of `qloop resim`; fails (exit 1) at the first difference.
pub fn run(args: ResimArgs) -> Result<()> {
    let rec = read_checked(&args.file, args.damage)?;
    let c = resim(&rec)?;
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
                    "resim ok: {} episodes, {} values bit-identical{partial}{left_out}",
                    c.episodes, c.compared
                );
            }
            Ok(())
        }
        Some(d) => bail!(
            "resim diverged at run {} episode {} step {}: {} recorded {:e}, re-simulated {:e}{partial}",
            d.run,
            d.episode,
            d.step,
            d.what,
            d.recorded,
            d.computed
        ),
    }
}
