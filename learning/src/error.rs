//! The one error type of the learning crate.

use thiserror::Error;

/// Everything that can go wrong while generating data, training or running a learned policy.
#[derive(Debug, Error)]
pub enum LearningError {
    /// A tensor operation failed (shapes, dtypes, a missing weight).
    #[error("candle: {0}")]
    Candle(#[from] candle_core::Error),
    /// Reading or writing a file failed.
    #[error("i/o on {path}: {source}")]
    Io {
        /// The file or folder.
        path: String,
        /// The underlying error.
        source: std::io::Error,
    },
    /// A JSON file could not be read or written.
    #[error("json in {path}: {source}")]
    Json {
        /// The file.
        path: String,
        /// The underlying error.
        source: serde_json::Error,
    },
    /// A safetensors shard could not be read or written.
    #[error("safetensors {path}: {reason}")]
    Safetensors {
        /// The file.
        path: String,
        /// What went wrong.
        reason: String,
    },
    /// A teacher or student policy failed.
    #[error(transparent)]
    Policy(#[from] policies::PolicyError),
    /// The physics core rejected something.
    #[error(transparent)]
    Physics(#[from] physics::PhysicsError),
    /// A configuration value is out of range or inconsistent.
    #[error("invalid configuration: {0}")]
    Config(String),
    /// A dataset's contents do not match its metadata or the model.
    #[error("invalid dataset: {0}")]
    Dataset(String),
    /// No weights of that name: neither a checkpoint folder nor a shipped model.
    #[error("{0}")]
    Weights(String),
    /// Loading the weights `what` failed.
    #[error("{what}: {cause}")]
    Loading {
        /// What was being loaded, from where.
        what: String,
        /// Why it failed.
        cause: Box<LearningError>,
    },
    /// `cause`, while doing `what` (e.g. evaluating one policy in one scenario).
    #[error("{what}: {cause}")]
    Context {
        /// What was being done.
        what: String,
        /// Why it failed.
        cause: Box<LearningError>,
    },
    /// A plot could not be drawn or written.
    #[error("plotting {path}: {reason}")]
    Plot {
        /// The image file.
        path: String,
        /// What went wrong.
        reason: String,
    },
}

/// Result alias of this crate.
pub type Result<T> = std::result::Result<T, LearningError>;

impl LearningError {
    /// Wraps `self` as the failure of loading `what`.
    pub(crate) fn loading(self, what: impl Into<String>) -> Self {
        Self::Loading {
            what: what.into(),
            cause: Box::new(self),
        }
    }

    /// Wraps `self` as the failure of doing `what`.
    pub(crate) fn context(self, what: impl Into<String>) -> Self {
        Self::Context {
            what: what.into(),
            cause: Box::new(self),
        }
    }

    /// An [`LearningError::Io`] for `path`.
    pub(crate) fn io(path: impl AsRef<std::path::Path>, source: std::io::Error) -> Self {
        Self::Io {
            path: path.as_ref().display().to_string(),
            source,
        }
    }

    /// A [`LearningError::Json`] for `path`.
    pub(crate) fn json(path: impl AsRef<std::path::Path>, source: serde_json::Error) -> Self {
        Self::Json {
            path: path.as_ref().display().to_string(),
            source,
        }
    }
}
