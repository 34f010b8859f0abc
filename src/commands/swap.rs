//! `qloop swap --to C`: ask the simulator of a run to make controller C active from the next
//! step boundary. The simulator is the run's authority: it answers with the step from which
//! its measurements name C (or why it refuses), and the controllers follow the measurements.

use crate::args::ZenohArgs;
use anyhow::{Result, anyhow, bail};
use clap::Args;
use serde_json::json;
use transport::Role;
use zenoh::Wait;

/// Options of `qloop swap`.
#[derive(Args, Clone, Debug)]
pub struct SwapArgs {
    /// Zenoh session and keys (`--run` names the run).
    #[command(flatten)]
    pub zenoh: ZenohArgs,
    /// The controller id that takes over at the next step boundary; it must be running and
    /// ready for the current episode (the simulator refuses a swap to anyone else).
    #[arg(long)]
    pub to: String,
    /// How long to wait for the simulator's answer, in seconds (> 0).
    #[arg(long = "timeout-s", default_value_t = 5.0, allow_hyphen_values = true, value_parser = crate::flags::finite)]
    pub timeout_s: f64,
    /// Print the simulator's reply as one JSON object.
    #[arg(long)]
    pub json: bool,
}

/// Entry point of `qloop swap`: exits non-zero when the simulator refuses or does not answer.
pub fn run(args: SwapArgs) -> Result<()> {
    let timeout = crate::flags::seconds("timeout-s", args.timeout_s, false)?;
    if !messages::keys::valid_chunk(&args.to) {
        bail!(
            "controller id {:?} must be one key chunk (no '/', '*', spaces)",
            args.to
        );
    }
    let keys = args.zenoh.keys()?;
    let session = args.zenoh.options_as(Role::Operator).open()?;
    let reply = sim_node::request_swap(&session, &keys, &args.to, timeout)?;
    session.close().wait().map_err(|e| anyhow!("zenoh: {e}"))?;
    if args.json {
        println!(
            "{}",
            json!({"run": keys.run(), "accepted": reply.accepted, "active": reply.active,
                   "episode": reply.episode, "step": reply.step, "reason": reply.reason})
        );
    }
    if !reply.accepted {
        bail!(
            "run {}: swap to {} refused: {}",
            keys.run(),
            args.to,
            reply.reason
        );
    }
    if !args.json {
        println!(
            "run {}: active controller -> {} from episode {} step {}",
            keys.run(),
            reply.active,
            reply.episode,
            reply.step
        );
    }
    Ok(())
}
