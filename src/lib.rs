//! The `qloop` command line: every job of the system as a subcommand over the library crates.
//!
//! The binary (`src/main.rs`) only parses and dispatches; each subcommand lives in
//! [`commands`] with its options struct, which is also its TOML config schema.

pub mod args;
pub mod bench;
pub mod commands;
pub mod config;
pub mod flags;
pub mod footprint;
pub mod interrupt;
pub mod limits;
pub mod progress;
pub mod recording;
pub mod replay;
pub mod states;
