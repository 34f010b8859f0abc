//! `qloop router`: a Zenoh router for nodes on several machines to meet at (each node runs with
//! `--mode client --connect tcp/<router-host>:<port>`); it forwards every key and keeps
//! nothing.

use crate::args::SessionArgs;
use anyhow::{Result, bail};
use clap::Args;
use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};
use transport::{Mode, Role};
use zenoh::Wait;

/// Options of `qloop router`.
#[derive(Args, Clone, Debug)]
pub struct RouterArgs {
    /// Endpoints, JSON5 config (`--mode` is always router here).
    #[command(flatten)]
    pub zenoh: SessionArgs,
    /// Stop after this many seconds, > 0 [default: until Ctrl-C].
    #[arg(long = "duration-s", allow_hyphen_values = true, value_parser = crate::flags::finite)]
    pub duration_s: Option<f64>,
}

/// Entry point of `qloop router`.
pub fn run(args: RouterArgs) -> Result<()> {
    if args.zenoh.mode.is_some_and(|m| m != Mode::Router) {
        bail!("qloop router always runs in router mode; drop --mode");
    }
    let limit = args
        .duration_s
        .map(|d| crate::flags::seconds("duration-s", d, false))
        .transpose()?;
    let mut options = args.zenoh.options_as(Role::Router);
    options.mode = Some(Mode::Router);
    let listening = options
        .to_config()?
        .get_json("listen/endpoints")
        .unwrap_or_default();
    let session = options.open()?;
    eprintln!(
        "zenoh router {} listening on {listening} (Ctrl-C to stop)",
        session.zid()
    );
    let stop = crate::interrupt::ctrl_c_flag();
    let start = Instant::now();
    while !stop.load(Ordering::SeqCst) && limit.is_none_or(|l| start.elapsed() < l) {
        std::thread::sleep(Duration::from_millis(50));
    }
    session
        .close()
        .wait()
        .map_err(|e| anyhow::anyhow!("closing the router: {e}"))?;
    Ok(())
}
