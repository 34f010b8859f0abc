//! Zenoh sessions for qloop nodes.
//!
//! Defaults keep everything on this machine and on the links the user configured: the
//! simulator is a peer that listens on 127.0.0.1; controllers, recorders and operators are
//! Zenoh *clients* of it (a peer routes between its clients, while peers do not route between
//! other peers); a session listens only on the endpoints it is given (none for a node that
//! connects), and multicast scouting and gossip are off, so no session opens a link nobody
//! configured. Other machines or a `zenohd` router are reached with `connect`/`listen`
//! endpoints or a JSON5 config file, whose settings the explicit options then override.
//!
//! A config file keeps those defaults where it says nothing: a session it configures listens
//! only on the endpoints the file or the options name (zenoh's own default is every interface),
//! and multicast scouting and gossip stay off unless the file turns them on. Authentication
//! methods this build cannot enforce (`transport.auth.usrpwd`, `transport.auth.pubkey`) are
//! refused rather than ignored.
//!
//! Mutual TLS with access control at the hub: [`certs`] makes a CA and a certificate per
//! [`Role`]; [`Secure`] opens a session with the role's shipped configuration
//! (`config/secure/`) and those certificates.

pub mod certs;
mod publish;
mod role;
pub mod runs;
mod secure;

pub use publish::Outlet;
pub use role::Role;
pub use secure::{DEFAULT_TLS_ENDPOINT, SHIPPED, Secure, ShippedConfig, shipped_config};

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

/// A connecting session's first retry comes this long after a refused attempt, in ms; each
/// later wait doubles, up to [`CONNECT_RETRY_MAX_MS`].
pub const CONNECT_RETRY_INIT_MS: u64 = 50;

/// The longest wait between a connecting session's attempts, in ms (a link that drops is
/// re-established at this cadence too).
pub const CONNECT_RETRY_MAX_MS: u64 = 400;

/// The `connect/retry` section a connecting session gets (unless a config file is given).
fn connect_retry_json() -> String {
    format!(
        "{{ period_init_ms: {CONNECT_RETRY_INIT_MS}, period_max_ms: {CONNECT_RETRY_MAX_MS}, \
         period_increase_factor: 2 }}"
    )
}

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
    /// A certificate directory is unusable.
    #[error("certificate directory {dir}: {reason}")]
    Secure {
        /// The directory.
        dir: PathBuf,
        /// What is wrong.
        reason: String,
    },
    /// Options that cannot work together.
    #[error("{0}")]
    Invalid(String),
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
    /// Mutual TLS with access control: the role's shipped configuration with a directory's
    /// certificates, applied first (instead of `config`).
    #[serde(default)]
    pub secure: Option<Secure>,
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
        let mut config = match (&self.config, &self.secure) {
            (Some(path), Some(secure)) => {
                return Err(TransportError::Invalid(format!(
                    "a zenoh config file ({}) and a certificate directory ({}) exclude each other",
                    path.display(),
                    secure.dir.display()
                )));
            }
            (Some(path), None) => {
                let config =
                    zenoh::Config::from_file(path).map_err(|e| TransportError::Config {
                        path: path.clone(),
                        reason: e.to_string(),
                    })?;
                refuse_unenforced_auth(&config, path)?;
                check_tls_files(&config, path)?;
                config
            }
            (None, Some(secure)) => secure.config(self.mode)?,
            (None, None) => zenoh::Config::default(),
        };
        // A base configuration (a file or a shipped one) decides what it sets; what it leaves
        // at zenoh's defaults gets this crate's.
        let based = self.config.is_some() || self.secure.is_some();
        let unset = |config: &zenoh::Config, key: &str| !based || left_at_default(config, key);
        let json = |v: &[String]| serde_json::to_string(v).map_err(zerr);
        if !based || self.mode.is_some() {
            config
                .insert_json5(
                    "mode",
                    &format!("\"{}\"", self.mode.unwrap_or_default().as_str()),
                )
                .map_err(zerr)?;
        }
        // A session listens only where told: zenoh's own default would listen on every
        // interface (on a random port for a peer) and advertise it.
        if !self.listen.is_empty() || unset(&config, "listen/endpoints") {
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
                // It retries briskly: zenoh's own 1 s, 2 s, 4 s could connect a recorder
                // started with the simulator seconds after the run began (or after it ended).
                config
                    .insert_json5("connect/retry", &connect_retry_json())
                    .map_err(zerr)?;
            }
        }
        if self.multicast || unset(&config, "scouting/multicast/enabled") {
            config
                .insert_json5(
                    "scouting/multicast/enabled",
                    if self.multicast { "true" } else { "false" },
                )
                .map_err(zerr)?;
        }
        // Gossip would make peers open direct links to the addresses others advertise.
        if unset(&config, "scouting/gossip/enabled") {
            config
                .insert_json5("scouting/gossip/enabled", "false")
                .map_err(zerr)?;
        }
        check_tls_endpoints(&config)?;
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

/// Whether `config` holds zenoh's default at `key` (a file that does not mention it).
fn left_at_default(config: &zenoh::Config, key: &str) -> bool {
    config.get_json(key).ok() == zenoh::Config::default().get_json(key).ok()
}

/// Refuses a file that configures an authentication method this build does not compile in:
/// zenoh would accept it and authenticate nobody.
fn refuse_unenforced_auth(config: &zenoh::Config, path: &std::path::Path) -> Result<()> {
    const UNBUILT: [(&str, &str); 8] = [
        ("usrpwd", "user"),
        ("usrpwd", "password"),
        ("usrpwd", "dictionary_file"),
        ("pubkey", "public_key_pem"),
        ("pubkey", "private_key_pem"),
        ("pubkey", "public_key_file"),
        ("pubkey", "private_key_file"),
        ("pubkey", "known_keys_file"),
    ];
    for (method, field) in UNBUILT {
        let key = format!("transport/auth/{method}/{field}");
        if config.get_json(&key).is_ok_and(|v| v != "null") {
            return Err(TransportError::Config {
                path: path.to_path_buf(),
                reason: format!(
                    "transport.auth.{method}.{field} is set, but this build has no zenoh \
                     {method} authentication, so it would not be enforced; authenticate the \
                     nodes with mutual TLS instead (`qloop certs`, config/secure/, \
                     docs/security.md)"
                ),
            });
        }
    }
    Ok(())
}

/// The strings in a JSON value (an endpoint list, or one per mode).
fn strings(value: &serde_json::Value) -> Vec<String> {
    match value {
        serde_json::Value::String(s) => vec![s.clone()],
        serde_json::Value::Array(a) => a.iter().flat_map(strings).collect(),
        serde_json::Value::Object(o) => o.values().flat_map(strings).collect(),
        _ => Vec::new(),
    }
}

/// A `tls/` endpoint needs certificates: says where to get them (instead of zenoh's "missing
/// TLS private key" when the session opens).
fn check_tls_endpoints(config: &zenoh::Config) -> Result<()> {
    let tls_endpoint = |key: &str| {
        config
            .get_json(key)
            .ok()
            .and_then(|json| serde_json::from_str::<serde_json::Value>(&json).ok())
            .map(|v| strings(&v))
            .unwrap_or_default()
            .into_iter()
            .find(|e| e.starts_with("tls/"))
    };
    let has =
        |field: &str| secure::string_at(config, &format!("transport/link/tls/{field}")).is_some();
    let how = "pass --secure DIR (certificates from `qloop certs --out DIR`) or a --zenoh-config \
               that sets transport.link.tls (see config/secure/ and docs/security.md)";
    if let Some(endpoint) = tls_endpoint("listen/endpoints")
        && !(has("listen_certificate") && has("listen_private_key"))
    {
        return Err(TransportError::Invalid(format!(
            "listening on {endpoint} needs a certificate and its key: {how}"
        )));
    }
    if let Some(endpoint) = tls_endpoint("connect/endpoints")
        && !has("root_ca_certificate")
    {
        return Err(TransportError::Invalid(format!(
            "connecting to {endpoint} needs the CA certificate of the hub and a client \
             certificate: {how}"
        )));
    }
    Ok(())
}

/// Checks that the certificate and key files a config file names exist, so that a wrong path
/// is reported with the file and the key that name it.
fn check_tls_files(config: &zenoh::Config, path: &std::path::Path) -> Result<()> {
    for key in secure::TLS_FILE_KEYS {
        if let Some(file) = secure::string_at(config, key)
            && !std::path::Path::new(&file).is_file()
        {
            let cwd = std::env::current_dir().unwrap_or_default();
            return Err(TransportError::Config {
                path: path.to_path_buf(),
                reason: format!(
                    "{}: no file {file:?} (relative paths are resolved against the working \
                     directory, {}; `qloop certs --out DIR` makes the certificates)",
                    key.replace('/', "."),
                    cwd.display()
                ),
            });
        }
    }
    Ok(())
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
    fn a_node_started_before_the_simulator_connects_soon_after_it_listens() {
        let endpoint = loopback_endpoint(free_loopback_port().unwrap());
        let connecting = ZenohOptions::connecting(&endpoint);
        let retry = connecting
            .to_config()
            .unwrap()
            .get_json("connect/retry")
            .unwrap();
        assert!(
            retry.contains(&format!("\"period_max_ms\":{CONNECT_RETRY_MAX_MS}")),
            "{retry}"
        );
        let client = std::thread::spawn(move || {
            let session = connecting.open();
            (session.map(|_| ()), std::time::Instant::now())
        });
        // The simulator comes up 1.5 s later: zenoh's own retry (at 1 s, then 3 s) would
        // connect 1.5 s after it; this crate's within its 0.4 s cadence.
        std::thread::sleep(std::time::Duration::from_millis(1500));
        let listener = ZenohOptions::listening(&endpoint).open().unwrap();
        let listening = std::time::Instant::now();
        let (opened, at) = client.join().unwrap();
        opened.unwrap();
        let late = at.saturating_duration_since(listening);
        assert!(
            late < std::time::Duration::from_millis(1200),
            "connected {late:?} after"
        );
        drop(listener);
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

    fn temp_file(name: &str, text: &str) -> PathBuf {
        let dir = std::env::temp_dir().join(format!("qloop-zenoh-{name}-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let file = dir.join("zenoh.json5");
        std::fs::write(&file, text).unwrap();
        file
    }

    #[test]
    fn a_config_file_that_says_nothing_listens_nowhere_and_scouts_not() {
        let file = temp_file("silent", "{ mode: 'peer' }");
        let options = ZenohOptions {
            config: Some(file.clone()),
            ..Default::default()
        };
        let c = options.to_config().unwrap();
        assert_eq!(c.get_json("listen/endpoints").unwrap(), "[]");
        assert_eq!(c.get_json("scouting/multicast/enabled").unwrap(), "false");
        assert_eq!(c.get_json("scouting/gossip/enabled").unwrap(), "false");
        // What a file turns on stays on.
        std::fs::write(
            &file,
            "{ mode: 'peer', listen: { endpoints: ['tcp/127.0.0.1:0'] }, \
             scouting: { multicast: { enabled: true }, gossip: { enabled: true } } }",
        )
        .unwrap();
        let c = options.to_config().unwrap();
        assert!(
            c.get_json("listen/endpoints")
                .unwrap()
                .contains("127.0.0.1:0")
        );
        assert_eq!(c.get_json("scouting/multicast/enabled").unwrap(), "true");
        assert_eq!(c.get_json("scouting/gossip/enabled").unwrap(), "true");
        std::fs::remove_dir_all(file.parent().unwrap()).ok();
    }

    #[test]
    fn authentication_this_build_cannot_enforce_and_missing_certificates_are_refused() {
        let file = temp_file(
            "usrpwd",
            "{ transport: { auth: { usrpwd: { user: 'lab', password: 'secret' } } } }",
        );
        let options = ZenohOptions {
            config: Some(file.clone()),
            ..Default::default()
        };
        let err = options.to_config().unwrap_err().to_string();
        assert!(
            err.contains("transport.auth.usrpwd.user") && err.contains("mutual TLS"),
            "{err}"
        );
        std::fs::write(
            &file,
            "{ transport: { link: { tls: { root_ca_certificate: 'nowhere/ca.pem' } } } }",
        )
        .unwrap();
        let err = options.to_config().unwrap_err().to_string();
        assert!(
            err.contains("transport.link.tls.root_ca_certificate")
                && err.contains("nowhere/ca.pem"),
            "{err}"
        );
        let both = ZenohOptions {
            secure: Some(Secure {
                dir: "certs".into(),
                role: Role::Sim,
            }),
            ..options
        };
        assert!(matches!(both.to_config(), Err(TransportError::Invalid(_))));
        // tls/ endpoints without certificates say where to get them.
        for options in [
            ZenohOptions::listening("tls/127.0.0.1:7999"),
            ZenohOptions::connecting("tls/127.0.0.1:7999"),
        ] {
            let err = options.to_config().unwrap_err().to_string();
            assert!(
                err.contains("tls/127.0.0.1:7999") && err.contains("--secure DIR"),
                "{err}"
            );
        }
        std::fs::remove_dir_all(file.parent().unwrap()).ok();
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
