//! The Zenoh subscriptions of a controller node (measurements, then specs); its publishers are
//! in `outlets`.

use crate::config::{NodeError, zerr};
use crate::context::{Context, State};
use messages::keys::RunKeys;
use std::sync::{Arc, Mutex};
use zenoh::pubsub::Subscriber;
use zenoh::{Session, Wait};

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
