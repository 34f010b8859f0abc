//! The publishers of a controller node: control, shadow and status.

use crate::config::{NodeError, zerr};
use messages::keys::{RunKeys, controller_status};
use transport::Outlet;
use zenoh::Session;

/// The node's publishers.
pub(crate) struct Outlets {
    /// Controls as the active controller.
    pub(crate) control: Outlet,
    /// Controls as a standby.
    pub(crate) shadow: Outlet,
    /// This node's status (ready for a spec, its role).
    pub(crate) status: Outlet,
}

impl Outlets {
    /// Declares the publishers of controller `id` in run `keys`.
    pub(crate) fn declare(z: &Session, keys: &RunKeys, id: &str) -> Result<Self, NodeError> {
        let outlet = |key| Outlet::declare(z, key).map_err(zerr);
        Ok(Self {
            control: outlet(keys.control())?,
            shadow: outlet(keys.shadow(id))?,
            status: outlet(controller_status(keys.prefix(), id))?,
        })
    }
}
