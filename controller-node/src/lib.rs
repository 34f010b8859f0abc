//! The controller node: [`node`] serves one [`policies::Policy`] over Zenoh, a thin adapter over
//! the protocol's controller session (`protocol::ControllerSession`). The policies themselves,
//! the in-process episode loop and the policy registry are in the `policies` crate.
//!
//! [`node`] holds the entry points, the configuration and the report; `context` what a sample
//! does (through the session); `wiring` the publishers and subscriptions; `fetch` the queries
//! to the simulator (spec, history).

mod context;
mod fetch;
pub mod node;
mod wiring;
