//! The client side of the simulator's swap queryable (what `qloop swap` and tests call).

use crate::{Result, SimError};
use messages::keys::RunKeys;
use messages::{Wire, v1};
use prost::Message;
use std::time::{Duration, Instant};
use zenoh::{Session, Wait};

/// Asks the simulator of `keys` to make `controller` active at the next step boundary and
/// returns its reply (accepted with the step where the change takes effect, or refused with a
/// reason). Retries until `timeout` while nobody answers (the link may still be coming up) and
/// while the simulator says a controller it has seen is not ready yet (it may be a moment
/// behind).
pub fn request_swap(
    session: &Session,
    keys: &RunKeys,
    controller: &str,
    timeout: Duration,
) -> Result<v1::SwapReply> {
    let request = v1::SwapRequest {
        controller: controller.to_string(),
    }
    .encode_to_vec();
    let deadline = Instant::now() + timeout;
    let mut last = None;
    loop {
        let replies = session
            .get(keys.swap())
            .payload(request.clone())
            .timeout(Duration::from_millis(500))
            .wait()
            .map_err(|e| SimError::Zenoh(e.to_string()))?;
        if let Some(sample) = replies.recv().ok().and_then(|r| r.into_result().ok()) {
            let reply = v1::SwapReply::decode_bytes(&sample.payload().to_bytes())
                .map_err(|e| SimError::Zenoh(format!("the simulator's swap reply: {e}")))?;
            if !reply.not_ready || Instant::now() > deadline {
                return Ok(reply);
            }
            last = Some(reply);
        } else if Instant::now() > deadline {
            if let Some(reply) = last {
                return Ok(reply);
            }
            return Err(SimError::NoSimulator {
                key: keys.swap(),
                seconds: timeout.as_secs_f64(),
            });
        }
        std::thread::sleep(Duration::from_millis(50));
    }
}
