//! `qloop resim F.mcap`: re-simulate a recording and compare every measurement bit for bit.

use crate::replay::resim;
use anyhow::{Result, bail};
use clap::Args;
use recordings::read_recording;
use std::path::PathBuf;

/// Options of `qloop resim`.
#[derive(Args, Clone, Debug)]
pub struct ResimArgs {
    /// The MCAP file.
    pub file: PathBuf,
    /// Print one JSON object on stdout.
    #[arg(long)]
    pub json: bool,
}

/// Entry point of `qloop resim`; fails (exit 1) at the first difference.
pub fn run(args: ResimArgs) -> Result<()> {
    let rec = read_recording(&args.file)?;
    let c = resim(&rec)?;
    if args.json {
        println!("{}", serde_json::to_string(&c)?);
    }
    match &c.divergence {
        None => {
            if !args.json {
                println!(
                    "resim ok: {} episodes, {} values bit-identical",
                    c.episodes, c.compared
                );
            }
            Ok(())
        }
        Some(d) => bail!(
            "resim diverged at run {} episode {} step {}: {} recorded {:e}, re-simulated {:e}",
            d.run,
            d.episode,
            d.step,
            d.what,
            d.recorded,
            d.computed
        ),
    }
}
