//! `qloop bench`: the performance figures, as a table or JSON.

use crate::bench::{figures, print_table};
use anyhow::Result;
use clap::Args;
use serde_json::json;

/// Options of `qloop bench`.
#[derive(Args, Clone, Debug)]
pub struct BenchArgs {
    /// Workload scale, > 0: 1 for the reported figures, e.g. 0.05 for a quick look (larger
    /// scales are refused where their workloads do not fit in the available memory).
    #[arg(long, default_value_t = 1.0, allow_hyphen_values = true, value_parser = crate::flags::finite)]
    pub scale: f64,
    /// Only these groups of figures, comma-separated: physics, policy, dataset, train, loop,
    /// load, mcap [default: all].
    #[arg(long, value_delimiter = ',')]
    pub only: Vec<String>,
    /// Print `{"figures":[{"name","value","unit","note"}]}` on stdout instead of a table.
    #[arg(long)]
    pub json: bool,
}

/// Entry point of `qloop bench`.
pub fn run(args: BenchArgs) -> Result<()> {
    crate::flags::positive("scale", args.scale)?;
    crate::limits::check_memory(
        crate::bench::memory(args.scale, &args.only),
        &format!("qloop bench at --scale {}", crate::flags::show(args.scale)),
        "--scale (or pick groups with --only)",
    )?;
    let figures = figures(args.scale, &args.only)?;
    if args.json {
        println!("{}", serde_json::to_string(&json!({ "figures": figures }))?);
    } else {
        print_table(&figures);
    }
    Ok(())
}
