//! Playing a recording back onto Zenoh: every message on its recorded key (the channel topic),
//! its payload byte for byte, at the recorded pace (scaled) or as fast as possible.
//!
//! A played spec key is also served as a queryable answering with the last spec published on
//! it, as the simulator's is: controllers fetch the spec from there when they start late or
//! miss its publication.

use crate::{RecordedMessage, RecordingError, Result};
use messages::{Wire, v1};
use serde::Serialize;
use std::collections::{BTreeMap, HashMap};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use zenoh::qos::CongestionControl;
use zenoh::{Session, Wait};

/// How fast [`play`] publishes.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Pace {
    /// The recorded gaps between log times divided by this factor (1: as recorded, 2: twice as
    /// fast). Must be positive and finite.
    Recorded(f64),
    /// No waiting between messages.
    AsFastAsPossible,
}

/// Options of [`play`].
#[derive(Clone, Debug, PartialEq)]
pub struct PlayOptions {
    /// Timing of the publications.
    pub pace: Pace,
    /// Play the messages again and again until `stop` is set.
    pub repeat: bool,
    /// Before the first message, wait up to this long for a subscriber on any played key (and
    /// briefly for the other keys' subscribers), so that a consumer started first misses
    /// nothing.
    pub wait_for_subscriber: Duration,
}

/// What [`play`] did.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct PlayReport {
    /// Messages published per key.
    pub published: BTreeMap<String, u64>,
    /// Passes through the messages completed.
    pub passes: u64,
    /// Seconds from the first publication to the end.
    pub duration_s: f64,
    /// Spec queries answered.
    pub spec_queries: u64,
    /// A subscriber on one of the keys was seen before the first message.
    pub subscriber_matched: bool,
    /// Stopped by `stop` before the end.
    pub interrupted: bool,
}

fn zerr(e: impl std::fmt::Display) -> RecordingError {
    RecordingError::Zenoh(e.to_string())
}

/// How long to keep waiting for the other keys' subscribers once one key has one (a consumer
/// declares its subscribers one after another).
const SETTLE: Duration = Duration::from_millis(100);

/// Publishes `messages` in order on their topics until done (or, with `repeat`, until `stop`
/// is set; `stop` also ends a single pass early). Message `i` of a pass goes out
/// `(log_time[i] - log_time[0]) / rate` after the pass starts (never earlier than the message
/// before it), each put with a fresh timing attachment.
pub fn play(
    session: &Session,
    messages: &[RecordedMessage],
    opts: &PlayOptions,
    stop: &AtomicBool,
) -> Result<PlayReport> {
    if let Pace::Recorded(rate) = opts.pace
        && !(rate.is_finite() && rate > 0.0)
    {
        return Err(RecordingError::Invalid(format!(
            "play rate must be positive and finite, got {rate}"
        )));
    }
    let express = matches!(opts.pace, Pace::Recorded(_));
    let mut publishers = HashMap::new();
    for m in messages {
        if publishers.contains_key(m.topic.as_str()) {
            continue;
        }
        let publisher = session
            .declare_publisher(m.topic.clone())
            .congestion_control(CongestionControl::Block)
            .express(express)
            .wait()
            .map_err(|e| zerr(format!("cannot publish on {:?}: {e}", m.topic)))?;
        publishers.insert(m.topic.as_str(), publisher);
    }
    let latest_spec: Arc<Mutex<HashMap<String, Vec<u8>>>> = Arc::default();
    let queries = Arc::new(AtomicU64::new(0));
    let mut queryables = Vec::new();
    let spec_keys: std::collections::BTreeSet<&str> = messages
        .iter()
        .filter(|m| is_spec(m))
        .map(|m| m.topic.as_str())
        .collect();
    for spec_key in spec_keys {
        let (latest, queries, key) = (latest_spec.clone(), queries.clone(), spec_key.to_string());
        let queryable = session
            .declare_queryable(spec_key.to_string())
            .callback(move |q| {
                let bytes = latest.lock().ok().and_then(|l| l.get(&key).cloned());
                if let Some(bytes) = bytes {
                    match q.reply(key.as_str(), bytes).wait() {
                        Ok(()) => {
                            queries.fetch_add(1, Ordering::Relaxed);
                        }
                        Err(e) => tracing::warn!(%key, error = %e, "cannot answer spec query"),
                    }
                }
            })
            .wait()
            .map_err(|e| zerr(format!("cannot serve spec queries on {spec_key:?}: {e}")))?;
        queryables.push(queryable);
    }

    let mut report = PlayReport {
        subscriber_matched: wait_for_subscribers(&publishers, opts.wait_for_subscriber, stop),
        ..Default::default()
    };
    if !report.subscriber_matched && !publishers.is_empty() {
        tracing::warn!(
            waited_s = opts.wait_for_subscriber.as_secs_f64(),
            "no subscriber on any played key; playing anyway"
        );
    }
    let started = Instant::now();
    'passes: while !messages.is_empty() {
        let pass_start = Instant::now();
        let t0 = messages[0].log_time;
        for m in messages {
            if let Pace::Recorded(rate) = opts.pace {
                let offset = m.log_time.saturating_sub(t0) as f64 / 1e9 / rate;
                let due = pass_start + Duration::from_secs_f64(offset);
                if !sleep_until(due, stop) {
                    report.interrupted = true;
                    break 'passes;
                }
            }
            if stop.load(Ordering::SeqCst) {
                report.interrupted = true;
                break 'passes;
            }
            if is_spec(m)
                && let Ok(mut latest) = latest_spec.lock()
            {
                latest.insert(m.topic.clone(), m.data.clone());
            }
            let Some(publisher) = publishers.get(m.topic.as_str()) else {
                continue;
            };
            publisher
                .put(m.data.clone())
                .attachment(transport::timing_attachment(0))
                .wait()
                .map_err(|e| zerr(format!("cannot publish on {:?}: {e}", m.topic)))?;
            *report.published.entry(m.topic.clone()).or_default() += 1;
        }
        report.passes += 1;
        if !opts.repeat {
            break;
        }
    }
    report.duration_s = started.elapsed().as_secs_f64();
    for q in queryables {
        q.undeclare().wait().map_err(zerr)?;
    }
    report.spec_queries = queries.load(Ordering::Relaxed);
    Ok(report)
}

/// Whether `m` is an episode spec (its key is then also served as a queryable).
fn is_spec(m: &RecordedMessage) -> bool {
    m.schema == v1::EpisodeSpec::FULL_NAME
}

/// Waits until a subscriber matches one of the publishers (then up to [`SETTLE`] more for the
/// rest), `limit` passes or `stop` is set; whether one matched.
fn wait_for_subscribers(
    publishers: &HashMap<&str, zenoh::pubsub::Publisher<'_>>,
    limit: Duration,
    stop: &AtomicBool,
) -> bool {
    let matching = |p: &zenoh::pubsub::Publisher<'_>| {
        p.matching_status()
            .wait()
            .is_ok_and(|status| status.matching())
    };
    let deadline = Instant::now() + limit;
    let mut first_match: Option<Instant> = None;
    loop {
        let matched = publishers.values().filter(|p| matching(p)).count();
        if matched > 0 {
            let since = *first_match.get_or_insert_with(Instant::now);
            if matched == publishers.len() || since.elapsed() >= SETTLE {
                return true;
            }
        } else if Instant::now() >= deadline {
            return false;
        }
        if stop.load(Ordering::SeqCst) {
            return first_match.is_some();
        }
        std::thread::sleep(Duration::from_millis(5));
    }
}

/// Sleeps until `due` in slices short enough to notice `stop`; false if stopped.
fn sleep_until(due: Instant, stop: &AtomicBool) -> bool {
    loop {
        if stop.load(Ordering::SeqCst) {
            return false;
        }
        let now = Instant::now();
        if now >= due {
            return true;
        }
        std::thread::sleep((due - now).min(Duration::from_millis(50)));
    }
}
