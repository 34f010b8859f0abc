//! `qloop swap --to C`: make controller C drive a run (a put on the run's `active` key).

use crate::args::{DefaultEndpoint, ZenohArgs};
use anyhow::{Result, bail};
use clap::Args;
use messages::v1;
use prost::Message;
use std::time::{Duration, Instant};
use zenoh::Wait;
use zenoh::qos::CongestionControl;

/// Options of `qloop swap`.
#[derive(Args, Clone, Debug)]
pub struct SwapArgs {
    /// Zenoh session and keys (`--run` names the run).
    #[command(flatten)]
    pub zenoh: ZenohArgs,
    /// The controller id that takes over at the next step boundary.
    #[arg(long)]
    pub to: String,
    /// How long to wait for the simulator to be reachable, in seconds.
    #[arg(long = "timeout-s", default_value_t = 5.0, allow_hyphen_values = true, value_parser = crate::flags::finite)]
    pub timeout_s: f64,
}

/// Entry point of `qloop swap`.
pub fn run(args: SwapArgs) -> Result<()> {
    let timeout = crate::flags::seconds("timeout-s", args.timeout_s, true)?;
    if !messages::keys::valid_chunk(&args.to) {
        bail!(
            "controller id {:?} must be one key chunk (no '/', '*', spaces)",
            args.to
        );
    }
    let keys = args.zenoh.keys()?;
    let session = args.zenoh.options(DefaultEndpoint::Connect).open()?;
    let publisher = session
        .declare_publisher(keys.active())
        .congestion_control(CongestionControl::Block)
        .wait()
        .map_err(|e| anyhow::anyhow!("zenoh: {e}"))?;
    // Wait until a subscriber (the simulator, controllers) is known: a put before that is lost.
    let deadline = Instant::now() + timeout;
    while !publisher
        .matching_status()
        .wait()
        .map(|m| m.matching())
        .unwrap_or(false)
    {
        if Instant::now() > deadline {
            bail!(
                "nobody subscribes to {} (is the simulator of run {} running and reachable?)",
                keys.active(),
                keys.run()
            );
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    publisher
        .put(
            v1::Active {
                controller: args.to.clone(),
            }
            .encode_to_vec(),
        )
        .wait()
        .map_err(|e| anyhow::anyhow!("zenoh: {e}"))?;
    session
        .close()
        .wait()
        .map_err(|e| anyhow::anyhow!("zenoh: {e}"))?;
    println!("run {}: active controller -> {}", keys.run(), args.to);
    Ok(())
}
