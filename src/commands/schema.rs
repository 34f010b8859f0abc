//! `qloop schema -o F.pb`: writes the protocol's encoded `google.protobuf.FileDescriptorSet`,
//! from which clients in other languages build the `qloop.v1` message classes at run time
//! (no protoc needed; see `examples/python-bridge/`).

use anyhow::{Context, Result};
use clap::Args;
use std::io::Write;
use std::path::PathBuf;

/// Options of `qloop schema`.
#[derive(Args, Clone, Debug)]
pub struct SchemaArgs {
    /// The file to write (`-` for stdout).
    #[arg(long, short)]
    pub output: PathBuf,
}

/// Entry point of `qloop schema`.
pub fn run(args: SchemaArgs) -> Result<()> {
    let bytes = messages::FILE_DESCRIPTOR_SET;
    if args.output.as_os_str() == "-" {
        let mut out = std::io::stdout().lock();
        out.write_all(bytes)?;
        out.flush()?;
    } else {
        std::fs::write(&args.output, bytes)
            .with_context(|| format!("writing {}", args.output.display()))?;
        eprintln!(
            "wrote the qloop.v1 FileDescriptorSet ({} bytes) to {}",
            bytes.len(),
            args.output.display()
        );
    }
    Ok(())
}
