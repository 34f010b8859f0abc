//! One module per subcommand; each has an `Args` struct and a `run`.

pub mod bench;
pub mod certs;
pub mod control;
pub mod dataset;
pub mod demo;
pub mod ensemble;
pub mod eval;
pub mod eval_file;
pub mod eval_ising;
pub mod ground;
pub mod inspect;
pub mod model;
pub mod optimal;
pub mod play;
pub mod record;
pub mod replay;
pub mod resim;
pub mod router;
pub mod schema;
pub mod sim;
pub mod swap;
pub mod train;
pub mod train_dt;
