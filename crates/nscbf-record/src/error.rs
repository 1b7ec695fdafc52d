//! The recorder's one error type; every variant names the file and, where there is one, the topic.

use std::path::PathBuf;

/// Anything that can go wrong while recording.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum RecordError {
    /// The file could not be created.
    #[error("{path}: cannot create recording: {source}")]
    Create {
        /// The recording's path.
        path: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
    /// Writing to the file failed (disk full, file system gone, ...). Later writes are dropped.
    #[error("{path}: write failed: {message}")]
    Write {
        /// The recording's path.
        path: PathBuf,
        /// What the writer reported.
        message: String,
    },
    /// [`crate::RecordOptions`] out of range.
    #[error("{path}: invalid recorder options: {message}")]
    InvalidOptions {
        /// The recording's path.
        path: PathBuf,
        /// Which option and why.
        message: String,
    },
    /// The recorder was already finished.
    #[error("{path}: recording already finished")]
    Finished {
        /// The recording's path.
        path: PathBuf,
    },
    /// A time that is not a finite, non-negative number of seconds below 2^32.
    #[error("{path}: {topic}: time {t} s is not a finite number in [0, 4294967295] s")]
    InvalidTime {
        /// The recording's path.
        path: PathBuf,
        /// The topic being written.
        topic: String,
        /// The offending time.
        t: f64,
    },
    /// A JSON channel that was registered twice, or that collides with a built-in topic.
    #[error("{path}: topic {topic} is already registered")]
    DuplicateTopic {
        /// The recording's path.
        path: PathBuf,
        /// The topic.
        topic: String,
    },
    /// `log_json` on a topic that `register_json` never declared.
    #[error("{path}: topic {topic} is not a registered JSON channel")]
    UnknownTopic {
        /// The recording's path.
        path: PathBuf,
        /// The topic.
        topic: String,
    },
    /// A JSON schema or a JSON message that does not parse (or a value that does not serialize).
    #[error("{path}: {topic}: invalid JSON {what}: {source}")]
    Json {
        /// The recording's path.
        path: PathBuf,
        /// The topic.
        topic: String,
        /// "schema" or "message".
        what: &'static str,
        /// The parser's error.
        source: serde_json::Error,
    },
    /// A log level name that is none of debug, info, warning, error, fatal.
    #[error("unknown log level '{level}' (expected debug, info, warning, error or fatal)")]
    UnknownLevel {
        /// The name given.
        level: String,
    },
    /// An argument that does not fit the recording (e.g. a controller of another robot model).
    #[error("{path}: {message}")]
    InvalidInput {
        /// The recording's path.
        path: PathBuf,
        /// What is wrong.
        message: String,
    },
    /// The live WebSocket server could not start (address in use, ...) or is not built in.
    #[error("live view on {address}: {message}")]
    Live {
        /// host:port asked for.
        address: String,
        /// Why.
        message: String,
    },
    /// A geometry value that is not finite (NaN or infinite) in a /tf or /scene message.
    #[error("{path}: {topic}: non-finite {what}")]
    NonFinite {
        /// The recording's path.
        path: PathBuf,
        /// The topic.
        topic: String,
        /// Which value.
        what: String,
    },
}
