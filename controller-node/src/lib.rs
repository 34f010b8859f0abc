//! The controller node: [`node`] serves one [`policies::Policy`] over Zenoh, a thin adapter over
//! the protocol's controller session (`protocol::ControllerSession`). The policies themselves,
//! the in-process episode loop and the policy registry are in the `policies` crate.

pub mod node;
