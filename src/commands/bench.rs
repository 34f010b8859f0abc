//! `qloop bench`: the performance figures, as a table or JSON.

use crate::bench::{figures, print_table};
use anyhow::{Result, bail};
use clap::Args;
use serde_json::json;

/// Options of `qloop bench`.
#[derive(Args, Clone, Debug)]
pub struct BenchArgs {
    /// Workload scale: 1 for the reported figures, e.g. 0.05 for a quick look.
    #[arg(long, default_value_t = 1.0)]
    pub scale: f64,
    /// Only these groups of figures, comma-separated: physics, policy, dataset, loop, load,
    /// mcap [default: all].
    #[arg(long, value_delimiter = ',')]
    pub only: Vec<String>,
    /// Print `{"figures":[{"name","value","unit","note"}]}` on stdout instead of a table.
    #[arg(long)]
    pub json: bool,
}

/// Entry point of `qloop bench`.
pub fn run(args: BenchArgs) -> Result<()> {
    if !(args.scale > 0.0 && args.scale.is_finite()) {
        bail!("--scale must be positive, got {}", args.scale);
    }
    let figures = figures(args.scale, &args.only)?;
    if args.json {
        println!("{}", serde_json::to_string(&json!({ "figures": figures }))?);
    } else {
        print_table(&figures);
    }
    Ok(())
}
