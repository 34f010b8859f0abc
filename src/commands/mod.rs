//! One module per subcommand; each has an `Args` struct and a `run`.

pub mod bench;
pub mod ensemble;
pub mod ground;
