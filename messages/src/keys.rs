//! Zenoh key expressions of the protocol, all under a configurable prefix (default `qloop`).
//!
//! | key | publisher | payload |
//! |---|---|---|
//! | `<prefix>/run/<run>/spec` | sim (also a queryable) | `EpisodeSpec` |
//! | `<prefix>/run/<run>/measurement` | sim or lab bridge | `Measurement` |
//! | `<prefix>/run/<run>/control` | the active controller | `Control` |
//! | `<prefix>/run/<run>/shadow/<controller>` | standby controllers | `Control` |
//! | `<prefix>/run/<run>/active` | sim (who is active from which step) | `Active` |
//! | `<prefix>/run/<run>/swap` | sim's queryable; operators query it | `SwapRequest` -> `SwapReply` |
//! | `<prefix>/run/<run>/truth` | sim only | `Truth` |
//! | `<prefix>/run/<run>/outcome` | sim | `Outcome` |
//! | `<prefix>/run/<run>/stats` | sim | `LoopStats` |
//! | `<prefix>/controller/<id>` | each controller | `ControllerStatus` |

/// The default key prefix.
pub const DEFAULT_PREFIX: &str = "qloop";

/// The default run id.
pub const DEFAULT_RUN: &str = "r0";

/// Checks that a prefix, run id or controller id is one non-empty chunk of a key expression.
pub fn valid_chunk(s: &str) -> bool {
    !s.is_empty() && !s.contains(['/', '*', '$', '?', '#', ' '])
}

/// The keys of one run. In a config file, `{ prefix = "qloop", run = "r0" }`, both checked as
/// by [`RunKeys::new`].
#[derive(Clone, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(try_from = "KeyChunks")]
pub struct RunKeys {
    prefix: String,
    run: String,
}

/// The unchecked fields of [`RunKeys`], as a config file writes them.
#[derive(serde::Deserialize)]
#[serde(deny_unknown_fields)]
struct KeyChunks {
    prefix: String,
    run: String,
}

impl TryFrom<KeyChunks> for RunKeys {
    type Error = crate::MessageError;

    fn try_from(k: KeyChunks) -> crate::Result<Self> {
        RunKeys::new(&k.prefix, &k.run)
    }
}

impl Default for RunKeys {
    /// Run [`DEFAULT_RUN`] under [`DEFAULT_PREFIX`].
    fn default() -> Self {
        Self {
            prefix: DEFAULT_PREFIX.into(),
            run: DEFAULT_RUN.into(),
        }
    }
}

impl RunKeys {
    /// Keys of `run` under `prefix`. Both must be single key chunks (no `/`, `*`, spaces).
    pub fn new(prefix: &str, run: &str) -> crate::Result<Self> {
        for (what, s) in [("prefix", prefix), ("run", run)] {
            if !valid_chunk(s) {
                return Err(crate::MessageError::Invalid {
                    message: "key",
                    reason: format!(
                        "{what} {s:?} must be a non-empty key chunk without '/', '*', '$', '?', '#' or spaces"
                    ),
                });
            }
        }
        Ok(Self {
            prefix: prefix.into(),
            run: run.into(),
        })
    }

    /// The run id.
    pub fn run(&self) -> &str {
        &self.run
    }

    /// The prefix.
    pub fn prefix(&self) -> &str {
        &self.prefix
    }

    fn key(&self, leaf: &str) -> String {
        format!("{}/run/{}/{}", self.prefix, self.run, leaf)
    }

    /// `<prefix>/run/<run>/spec`.
    pub fn spec(&self) -> String {
        self.key("spec")
    }
    /// `<prefix>/run/<run>/measurement`.
    pub fn measurement(&self) -> String {
        self.key("measurement")
    }
    /// `<prefix>/run/<run>/control`.
    pub fn control(&self) -> String {
        self.key("control")
    }
    /// `<prefix>/run/<run>/shadow/<controller>`.
    pub fn shadow(&self, controller: &str) -> String {
        self.key(&format!("shadow/{controller}"))
    }
    /// `<prefix>/run/<run>/shadow/*`: every standby controller.
    pub fn shadow_all(&self) -> String {
        self.key("shadow/*")
    }
    /// `<prefix>/run/<run>/active`.
    pub fn active(&self) -> String {
        self.key("active")
    }
    /// `<prefix>/run/<run>/swap`: the simulator's queryable that takes swap requests.
    pub fn swap(&self) -> String {
        self.key("swap")
    }
    /// `<prefix>/run/<run>/history`: the simulator's queryable of the episode in progress.
    pub fn history(&self) -> String {
        self.key("history")
    }
    /// `<prefix>/run/<run>/truth`.
    pub fn truth(&self) -> String {
        self.key("truth")
    }
    /// `<prefix>/run/<run>/outcome`.
    pub fn outcome(&self) -> String {
        self.key("outcome")
    }
    /// `<prefix>/run/<run>/stats`.
    pub fn stats(&self) -> String {
        self.key("stats")
    }
    /// `<prefix>/run/<run>/**`: everything of the run (what a recorder subscribes to).
    pub fn all(&self) -> String {
        self.key("**")
    }
}

/// `<prefix>/controller/<id>`.
pub fn controller_status(prefix: &str, id: &str) -> String {
    format!("{prefix}/controller/{id}")
}

/// The protobuf message type carried on `key` (the MCAP schema name), from its last chunks.
pub fn schema_for_key(key: &str) -> Option<&'static str> {
    let mut rev = key.rsplit('/');
    let leaf = rev.next()?;
    let parent = rev.next().unwrap_or("");
    Some(match (parent, leaf) {
        (_, "spec") => "qloop.v1.EpisodeSpec",
        (_, "measurement") => "qloop.v1.Measurement",
        (_, "control") | ("shadow", _) => "qloop.v1.Control",
        (_, "active") => "qloop.v1.Active",
        (_, "truth") => "qloop.v1.Truth",
        (_, "outcome") => "qloop.v1.Outcome",
        (_, "stats") => "qloop.v1.LoopStats",
        (_, "history") => "qloop.v1.History",
        (_, "swap") => "qloop.v1.SwapRequest",
        ("controller", _) => "qloop.v1.ControllerStatus",
        _ => return None,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keys_follow_the_design_table() {
        let k = RunKeys::new("qloop", "r1").unwrap();
        assert_eq!(k.measurement(), "qloop/run/r1/measurement");
        assert_eq!(k.shadow("gru"), "qloop/run/r1/shadow/gru");
        assert_eq!(k.all(), "qloop/run/r1/**");
        assert_eq!(controller_status("qloop", "c1"), "qloop/controller/c1");
        assert!(RunKeys::new("qloop", "a/b").is_err());
        assert!(RunKeys::new("", "a").is_err());
        assert!(RunKeys::new("qloop", "x*").is_err());
        assert_eq!(schema_for_key(&k.shadow("gru")), Some("qloop.v1.Control"));
        assert_eq!(schema_for_key(&k.control()), Some("qloop.v1.Control"));
        assert_eq!(
            schema_for_key("qloop/controller/c1"),
            Some("qloop.v1.ControllerStatus")
        );
        assert_eq!(schema_for_key("qloop/run/r1/unknown"), None);
    }

    #[test]
    fn keys_in_a_config_are_checked_like_keys_on_the_command_line() {
        let k: RunKeys = serde_json::from_str(r#"{"prefix": "lab", "run": "r7"}"#).unwrap();
        assert_eq!(k, RunKeys::new("lab", "r7").unwrap());
        assert_eq!(
            serde_json::to_string(&RunKeys::default()).unwrap(),
            r#"{"prefix":"qloop","run":"r0"}"#
        );
        for bad in [
            r#"{"prefix": "a/b", "run": "r0"}"#,
            r#"{"prefix": "qloop", "run": ""}"#,
            r#"{"prefix": "qloop"}"#,
            r#"{"prefix": "qloop", "run": "r0", "extra": 1}"#,
        ] {
            assert!(serde_json::from_str::<RunKeys>(bad).is_err(), "{bad}");
        }
    }
}
