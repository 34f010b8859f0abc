//! What a controller asks the simulator's queryables for: the spec (published before this
//! node started, or missed while its subscriptions were propagating) and the history of the
//! episode in progress (joining or restarting mid-episode).

use crate::context::{Context, State};
use messages::keys::RunKeys;
use messages::{Wire, v1};
use std::sync::Mutex;
use std::time::Duration;
use zenoh::sample::Sample;
use zenoh::{Session, Wait};

/// Asks the simulator's spec queryable (answers within 200 ms) and hands each reply, as it
/// arrives, to `f` until `f` returns false.
fn each_served_spec(z: &Session, keys: &RunKeys, mut f: impl FnMut(&Sample) -> bool) {
    let Ok(replies) = z
        .get(keys.spec())
        .timeout(Duration::from_millis(200))
        .wait()
    else {
        return;
    };
    while let Ok(reply) = replies.recv() {
        if let Ok(sample) = reply.result()
            && !f(sample)
        {
            return;
        }
    }
}

/// Fetches the spec from the simulator's queryable and handles each reply as a spec.
pub(crate) fn spec(z: &Session, keys: &RunKeys, state: &Mutex<State>, ctx: &Context) {
    each_served_spec(z, keys, |sample| {
        if let Ok(mut st) = state.lock() {
            ctx.on_spec(
                &mut st,
                &sample.payload().to_bytes(),
                sample.key_expr().as_str(),
            );
        }
        true
    });
}

/// Feeds the steps missed from the simulator's history; only the newest step's control is
/// published (the simulator waits for it).
pub(crate) fn history(z: &Session, keys: &RunKeys, state: &Mutex<State>, ctx: &Context) {
    let Ok(replies) = z
        .get(keys.history())
        .timeout(Duration::from_millis(500))
        .wait()
    else {
        return;
    };
    while let Ok(reply) = replies.recv() {
        let Ok(sample) = reply.result() else { continue };
        let history = match v1::History::decode_bytes(&sample.payload().to_bytes()) {
            Ok(h) => h,
            Err(e) => {
                tracing::warn!(error = %e, "malformed history refused");
                continue;
            }
        };
        let Ok(mut st) = state.lock() else { return };
        let fed = catch_up(&mut st, ctx, &history);
        st.behind = false;
        tracing::info!(
            steps = fed,
            episode = history.episode,
            "caught up from the simulator's history"
        );
    }
}

/// Feeds the history's steps this node has not served yet, until one is not served; how many
/// were fed.
fn catch_up(st: &mut State, ctx: &Context, history: &v1::History) -> usize {
    let newest = history.measurements.last().map(|m| m.step);
    let mut fed = 0;
    for m in history
        .measurements
        .iter()
        .filter(|m| m.episode == history.episode)
    {
        let before = st.session.position();
        if before.is_some_and(|(e, next)| e == m.episode && m.step < next) {
            continue;
        }
        if !ctx.on_measurement(st, m, Some(m.step) == newest) {
            break;
        }
        fed += 1;
    }
    fed
}

/// Before the node subscribes: resets `policy` once for the spec the simulator already serves,
/// if it answers within 200 ms, on the calling thread. A policy whose first reset is slow (the
/// optimal policy solving its table) thereby does its slow work here rather than inside a
/// subscriber callback, where it would hold the node's lock and stall the Zenoh callbacks
/// behind it; the protocol's own reset of the same spec then finds it prepared. Nothing of the
/// protocol's state changes here, and a spec that cannot be decoded or served is ignored (the
/// session refuses or reports it when it arrives again).
pub(crate) fn warm_up(z: &Session, keys: &RunKeys, policy: &mut dyn policies::Policy) {
    each_served_spec(z, keys, |sample| {
        if let Some(spec) = protocol::valid_spec(&sample.payload().to_bytes(), keys.run())
            && let Err(e) = policy.reset(&spec)
        {
            tracing::debug!(error = %e, "warm-up reset failed; the session will report it");
        }
        false
    });
}
