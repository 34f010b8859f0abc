//! `qloop certs --out DIR`: a certificate authority and one certificate per role for mutual TLS
//! between the nodes (`transport::certs` does the work; docs/security.md says how to use them).

use anyhow::{Result, bail};
use clap::Args;
use std::path::PathBuf;
use transport::Role;
use transport::certs::{
    CertRequest, DEFAULT_DAYS, MAX_DAYS, ServerName, issue, valid_controller_id,
};

/// Options of `qloop certs`.
#[derive(Args, Clone, Debug)]
#[command(after_long_help = "\
DIR then holds ca.pem (the CA every node trusts), ca-key.pem (the CA's key: keep it off the
nodes, it signs new certificates), and <role>.pem with <role>-key.pem for the roles sim,
controller, operator, observer and router. Each certificate's common name is qloop-<role>, which
the hub's access control matches. Keys are ECDSA P-256, mode 0600.

Use them with `--secure DIR` on sim, control, record, swap, play and router, or run
`qloop certs --out certs` in the directory the nodes start from and pass
`--zenoh-config config/secure/<role>.json5`. On another machine a node needs ca.pem and its own
role's two files, and clients must reach the simulator (or router) at a name its certificate
carries: add it with --san.

Rotation: `qloop certs --out NEW --ca DIR` issues new certificates from the same CA (nodes keep
trusting ca.pem); a new CA (without --ca) must reach every node at once. See docs/security.md.")]
pub struct CertsArgs {
    /// The directory to write (created with mode 0700 if missing).
    #[arg(long, short, value_name = "DIR")]
    pub out: PathBuf,
    /// Another host name or IP address the simulator and the router are reached at, for
    /// clients on other machines (repeatable; localhost and 127.0.0.1 are always named).
    #[arg(long = "san", value_name = "HOST")]
    pub san: Vec<ServerName>,
    /// Validity of the role certificates in days, 1 to 3650 (a new CA is valid 3650 days).
    #[arg(long, default_value_t = DEFAULT_DAYS,
          value_parser = clap::value_parser!(u32).range(1..=i64::from(MAX_DAYS)))]
    pub days: u32,
    /// Issue from the CA in this directory (its ca.pem and ca-key.pem) instead of making a new
    /// one, e.g. to rotate the role certificates; the CA key is not copied into --out.
    #[arg(long, value_name = "DIR")]
    pub ca: Option<PathBuf>,
    /// Also issue controller ID a certificate of its own (controller-ID.pem and its key, common
    /// name qloop-controller-ID), for rules per controller id at the hub (repeatable; see
    /// docs/security.md).
    #[arg(long = "controller-id", value_name = "ID", value_parser = parse_controller_id)]
    pub controller_id: Vec<String>,
    /// Replace the certificates in an existing --out directory.
    #[arg(long)]
    pub force: bool,
}

fn parse_controller_id(s: &str) -> Result<String, String> {
    valid_controller_id(s).map(|()| s.to_string())
}

/// Entry point of `qloop certs`.
pub fn run(args: CertsArgs) -> Result<()> {
    if args.out.exists() {
        if !args.out.is_dir() {
            bail!("--out {} exists and is not a directory", args.out.display());
        }
        if !args.force {
            bail!(
                "--out {} already exists; pass --force to replace the certificates in it (a new \
                 CA invalidates every certificate issued before; add --ca {} to keep its CA)",
                args.out.display(),
                args.out.display()
            );
        }
    }
    if let Some(ca) = &args.ca
        && !ca.is_dir()
    {
        bail!("--ca {}: no such directory", ca.display());
    }
    let request = CertRequest {
        server_names: args.san.clone(),
        days: args.days,
        ca: args.ca.clone(),
        controller_ids: args.controller_id.clone(),
    };
    let issued = issue(&args.out, &request)?;
    let mut roles: Vec<String> = Role::ALL.iter().map(|r| r.name().to_string()).collect();
    roles.extend(
        args.controller_id
            .iter()
            .map(|id| format!("controller {id}")),
    );
    let names: Vec<String> = issued.server_names.iter().map(|n| n.to_string()).collect();
    let ca = match &args.ca {
        Some(dir) => format!("the CA of {}", dir.display()),
        None => "a new CA (ca.pem; keep ca-key.pem off the nodes)".to_string(),
    };
    eprintln!(
        "wrote {} files to {}: {ca}, and a certificate and key for each of {}, valid until {}; \
         the sim and router certificates name {}",
        issued.files.len(),
        args.out.display(),
        roles.join(", "),
        issued.not_after.date(),
        names.join(", ")
    );
    Ok(())
}
