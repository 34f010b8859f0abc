//! Zenoh sessions for qloop nodes.
//!
//! Defaults keep everything on this machine and on the links the user configured: the
//! simulator is a peer that listens on 127.0.0.1; controllers, recorders and operators are
//! Zenoh *clients* of it (a peer routes between its clients, while peers do not route between
//! other peers); a session listens only on the endpoints it is given (none for a node that
//! connects), and multicast scouting and gossip are off, so no session opens a link nobody
//! configured. Other machines or a `zenohd` router are reached with `connect`/`listen`
//! endpoints or a JSON5 config file, whose settings the explicit options then override.

use messages::v1::Timing;
use prost::Message;
use serde::{Deserialize, Serialize};
use std::path::PathBuf;
use std::time::{SystemTime, UNIX_EPOCH};
use zenoh::{Session, Wait};

/// The default endpoint: the simulator listens here, other nodes connect here.
pub const DEFAULT_ENDPOINT: &str = "tcp/127.0.0.1:7447";

/// How long a connecting session keeps trying its endpoints before `open` fails, in ms.
pub const CONNECT_TIMEOUT_MS: u64 = 10_000;

/// Errors opening or using a session.
#[derive(Debug, thiserror::Error)]
pub enum TransportError {
    /// Zenoh rejected the configuration or failed to open.
    #[error("zenoh: {0}")]
    Zenoh(String),
    /// The config file could not be read.
    #[error("zenoh config {path}: {reason}")]
    Config {
        /// The file.
        path: PathBuf,
        /// Why.
        reason: String,
    },
}

/// Result alias of this crate.
pub type Result<T> = std::result::Result<T, TransportError>;

fn zerr(e: impl std::fmt::Display) -> TransportError {
    TransportError::Zenoh(e.to_string())
}

/// The Zenoh role of a session.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum Mode {
    /// A peer (the default): talks directly to the peers it connects to or accepts.
    #[default]
    Peer,
    /// A client of a router.
    Client,
    /// A router (other nodes connect to it).
    Router,
}

impl Mode {
    fn as_str(self) -> &'static str {
        match self {
            Mode::Peer => "peer",
            Mode::Client => "client",
            Mode::Router => "router",
        }
    }
}

impl std::str::FromStr for Mode {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Self, String> {
        match s {
            "peer" => Ok(Mode::Peer),
            "client" => Ok(Mode::Client),
            "router" => Ok(Mode::Router),
            other => Err(format!(
                "unknown zenoh mode {other:?} (expected peer, client or router)"
            )),
        }
    }
}

/// How to open a session.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct ZenohOptions {
    /// Role of the session.
    pub mode: Option<Mode>,
    /// Endpoints to listen on, e.g. `tcp/127.0.0.1:7447`.
    pub listen: Vec<String>,
    /// Endpoints to connect to.
    pub connect: Vec<String>,
    /// A Zenoh JSON5 config file applied first.
    pub config: Option<PathBuf>,
    /// Enable multicast scouting (off by default: nothing leaves the configured endpoints).
    pub multicast: bool,
}

impl ZenohOptions {
    /// A peer listening on `endpoint`.
    pub fn listening(endpoint: &str) -> Self {
        Self {
            listen: vec![endpoint.into()],
            ..Default::default()
        }
    }

    /// A client connecting to `endpoint` (a simulator's peer session or a router).
    pub fn connecting(endpoint: &str) -> Self {
        Self {
            mode: Some(Mode::Client),
            connect: vec![endpoint.into()],
            ..Default::default()
        }
    }

    /// The zenoh configuration these options describe.
    pub fn to_config(&self) -> Result<zenoh::Config> {
        let mut config = match &self.config {
            Some(path) => zenoh::Config::from_file(path).map_err(|e| TransportError::Config {
                path: path.clone(),
                reason: e.to_string(),
            })?,
            None => zenoh::Config::default(),
        };
        let json = |v: &[String]| serde_json::to_string(v).map_err(zerr);
        if self.config.is_none() || self.mode.is_some() {
            config
                .insert_json5(
                    "mode",
                    &format!("\"{}\"", self.mode.unwrap_or_default().as_str()),
                )
                .map_err(zerr)?;
        }
        // Without a config file, a session listens only where told: zenoh's own default would
        // listen on every interface on a random port and advertise it.
        if !self.listen.is_empty() || self.config.is_none() {
            config
                .insert_json5("listen/endpoints", &json(&self.listen)?)
                .map_err(zerr)?;
        }
        if !self.connect.is_empty() {
            config
                .insert_json5("connect/endpoints", &json(&self.connect)?)
                .map_err(zerr)?;
            if self.config.is_none() {
                // A node started a moment before the simulator waits for it (zenoh's client
                // default is to fail at once), then fails with a clear error.
                config
                    .insert_json5("connect/timeout_ms", &CONNECT_TIMEOUT_MS.to_string())
                    .map_err(zerr)?;
            }
        }
        if self.config.is_none() || self.multicast {
            config
                .insert_json5(
                    "scouting/multicast/enabled",
                    if self.multicast { "true" } else { "false" },
                )
                .map_err(zerr)?;
        }
        if self.config.is_none() {
            // Gossip would make peers open direct links to the addresses others advertise.
            config
                .insert_json5("scouting/gossip/enabled", "false")
                .map_err(zerr)?;
        }
        Ok(config)
    }

    /// Opens the session (blocking).
    pub fn open(&self) -> Result<Session> {
        let config = self.to_config()?;
        let session = zenoh::open(config).wait().map_err(zerr)?;
        tracing::debug!(zid = %session.zid(), listen = ?self.listen, connect = ?self.connect, "zenoh session open");
        Ok(session)
    }
}

/// Blocks until `from` can reach `to`: `to` answers a query on `key` (declared here for the
/// purpose). Declarations travel in order on a link, so afterwards `from` also knows every
/// subscriber that `to` declared before the call.
pub fn wait_until_reachable(
    from: &Session,
    to: &Session,
    key: &str,
    timeout: std::time::Duration,
) -> Result<()> {
    let queryable = to
        .declare_queryable(key)
        .callback(|q| {
            let k = q.key_expr().clone();
            let _ = q.reply(k, Vec::<u8>::new()).wait();
        })
        .wait()
        .map_err(zerr)?;
    let deadline = std::time::Instant::now() + timeout;
    loop {
        let replies = from
            .get(key)
            .timeout(std::time::Duration::from_millis(200))
            .wait()
            .map_err(zerr)?;
        if replies.recv().is_ok_and(|r| r.result().is_ok()) {
            break;
        }
        if std::time::Instant::now() > deadline {
            return Err(TransportError::Zenoh(format!(
                "no answer on {key} within {timeout:?}"
            )));
        }
    }
    queryable.undeclare().wait().map_err(zerr)?;
    Ok(())
}

/// A free TCP port on 127.0.0.1 (bound, read and released; for tests and the demo).
pub fn free_loopback_port() -> std::io::Result<u16> {
    Ok(std::net::TcpListener::bind("127.0.0.1:0")?
        .local_addr()?
        .port())
}

/// `tcp/127.0.0.1:<port>`.
pub fn loopback_endpoint(port: u16) -> String {
    format!("tcp/127.0.0.1:{port}")
}

/// Wall-clock time since the Unix epoch in nanoseconds (for timing attachments only).
pub fn unix_ns() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos() as u64)
}

/// The attachment bytes of a put: when it was sent and how long its computation took.
pub fn timing_attachment(compute_ns: u64) -> Vec<u8> {
    Timing {
        sent_unix_ns: unix_ns(),
        compute_ns,
    }
    .encode_to_vec()
}

/// The timing attachment of a sample, if it has a valid one.
pub fn read_timing(sample: &zenoh::sample::Sample) -> Option<Timing> {
    sample
        .attachment()
        .and_then(|a| Timing::decode(a.to_bytes().as_ref()).ok())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn options_become_a_loopback_config() {
        let c = ZenohOptions::listening("tcp/127.0.0.1:7999")
            .to_config()
            .unwrap();
        let text = format!("{c}");
        assert!(text.contains("127.0.0.1:7999"), "{text}");
        assert!("peer".parse::<Mode>().is_ok() && "bogus".parse::<Mode>().is_err());
        let missing = ZenohOptions {
            config: Some("/nonexistent/zenoh.json5".into()),
            ..Default::default()
        };
        assert!(matches!(
            missing.to_config(),
            Err(TransportError::Config { .. })
        ));
    }

    #[test]
    fn a_json5_config_file_is_applied_and_flags_override_it() {
        let port = free_loopback_port().unwrap();
        let dir = std::env::temp_dir().join(format!("qloop-zenoh-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let file = dir.join("zenoh.json5");
        std::fs::write(
            &file,
            format!("{{ mode: 'peer', listen: {{ endpoints: ['tcp/127.0.0.1:{port}'] }}, scouting: {{ multicast: {{ enabled: false }} }} }}"),
        )
        .unwrap();
        let from_file = ZenohOptions {
            config: Some(file.clone()),
            ..Default::default()
        };
        assert!(
            format!("{}", from_file.to_config().unwrap()).contains(&format!("127.0.0.1:{port}"))
        );
        let other = free_loopback_port().unwrap();
        let overridden = ZenohOptions {
            config: Some(file),
            listen: vec![loopback_endpoint(other)],
            ..Default::default()
        };
        let text = format!("{}", overridden.to_config().unwrap());
        assert!(
            text.contains(&format!("127.0.0.1:{other}"))
                && !text.contains(&format!("127.0.0.1:{port}\"")),
            "{text}"
        );
        // The file's session really listens there.
        let a = from_file.open().unwrap();
        let b = ZenohOptions::connecting(&loopback_endpoint(port))
            .open()
            .unwrap();
        let sub = b.declare_subscriber("qloop/test/json5").wait().unwrap();
        let got = (0..50).find_map(|_| {
            a.put("qloop/test/json5", vec![7u8]).wait().unwrap();
            sub.recv_timeout(std::time::Duration::from_millis(100))
                .ok()
                .flatten()
        });
        assert!(
            got.is_some(),
            "no sample through the session configured by file"
        );
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn two_peers_exchange_a_put_with_timing() {
        let port = free_loopback_port().unwrap();
        let a = ZenohOptions::listening(&loopback_endpoint(port))
            .open()
            .unwrap();
        let b = ZenohOptions::connecting(&loopback_endpoint(port))
            .open()
            .unwrap();
        let sub = b.declare_subscriber("qloop/test/ping").wait().unwrap();
        // Declarations propagate asynchronously: retry the put until it arrives (bounded).
        let mut got = None;
        for _ in 0..50 {
            a.put("qloop/test/ping", vec![1u8, 2, 3])
                .attachment(timing_attachment(42))
                .wait()
                .unwrap();
            if let Ok(Some(s)) = sub.recv_timeout(std::time::Duration::from_millis(100)) {
                got = Some(s);
                break;
            }
        }
        let s = got.expect("no sample within 5 s");
        assert_eq!(s.payload().to_bytes().as_ref(), &[1, 2, 3]);
        assert_eq!(read_timing(&s).unwrap().compute_ns, 42);
    }
}
