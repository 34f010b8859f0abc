//! The Zenoh side of a controller node: its publishers (control, shadow, status) and its
//! subscriptions (measurements, then specs).

use crate::context::{Context, State};
use crate::node::NodeError;
use messages::keys::{RunKeys, controller_status};
use std::sync::{Arc, Mutex};
use transport::Outlet;
use zenoh::pubsub::Subscriber;
use zenoh::{Session, Wait};

/// A Zenoh (or transport) failure as this crate's error.
pub(crate) fn zerr(e: impl std::fmt::Display) -> NodeError {
    NodeError::Zenoh(e.to_string())
}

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

/// The node's subscriptions, kept for as long as it serves.
pub(crate) struct Subscriptions {
    _measurement: Subscriber<()>,
    _spec: Subscriber<()>,
}

/// Subscribes to the run's measurements, then to its specs.
///
/// The spec subscription comes last: a spec makes this node announce itself ready, and the
/// simulator then publishes at once, so the measurement subscription must be declared (and,
/// on the same link, reach the simulator) before that announcement.
pub(crate) fn subscribe(
    z: &Session,
    keys: &RunKeys,
    state: &Arc<Mutex<State>>,
    ctx: &Arc<Context>,
) -> Result<Subscriptions, NodeError> {
    let (st, cx) = (state.clone(), ctx.clone());
    let measurement = z
        .declare_subscriber(keys.measurement())
        .callback(move |s| {
            if let Ok(mut st) = st.lock() {
                cx.on_measurement_sample(&mut st, &s);
            }
        })
        .wait()
        .map_err(zerr)?;
    let (st, cx) = (state.clone(), ctx.clone());
    let spec = z
        .declare_subscriber(keys.spec())
        .callback(move |s| {
            if let Ok(mut st) = st.lock() {
                cx.on_spec(&mut st, &s.payload().to_bytes(), s.key_expr().as_str());
            }
        })
        .wait()
        .map_err(zerr)?;
    Ok(Subscriptions {
        _measurement: measurement,
        _spec: spec,
    })
}
