//! The controller node: [`node`] serves one [`policies::Policy`] over Zenoh, a thin adapter over
//! the protocol's controller session (`protocol::ControllerSession`). The policies themselves,
//! the in-process episode loop and the policy registry are in the `policies` crate.
//!
//! [`node`] holds the entry points, the configuration and the report; `config` the configuration, report and errors; `context` what a
//! sample does (through the session); `outlets` the publishers; `wiring` the subscriptions; `fetch` the queries
//! to the simulator (spec, history).

mod config;
mod context;
mod fetch;
pub mod node;
mod outlets;
mod wiring;
