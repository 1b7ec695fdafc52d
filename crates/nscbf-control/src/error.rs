//! Errors of the controller crate: bad settings name their key; runtime failures say what broke.

use thiserror::Error;

/// A setting that is unknown, of the wrong type, or out of range. `key` is the dotted path below the
/// scenario's `[controller]` table (e.g. `safety.a_br`), so callers can prefix the file and table.
#[derive(Debug, Clone, Error, PartialEq)]
#[error("{key}: {reason}")]
pub struct SettingsError {
    /// Dotted key path, e.g. `nullspace_stiffness` or `safety.tank.initial`.
    pub key: String,
    /// What is wrong with it.
    pub reason: String,
}

impl SettingsError {
    /// Convenience constructor.
    pub fn new(key: impl Into<String>, reason: impl Into<String>) -> Self {
        Self { key: key.into(), reason: reason.into() }
    }
}

/// A failure while building or stepping the controller.
#[derive(Debug, Clone, Error, PartialEq)]
#[non_exhaustive]
pub enum ControlError {
    /// Invalid settings.
    #[error("invalid controller setting {0}")]
    Settings(#[from] SettingsError),
    /// An input (state, reference, obstacle) was not finite or out of its domain.
    #[error("invalid control input {what}: {reason}")]
    Input {
        /// Which input.
        what: &'static str,
        /// Why.
        reason: String,
    },
    /// More obstacle points than the controller was built for.
    #[error("{given} obstacle points given, the controller was built for at most {max}")]
    TooManyObstacles {
        /// Points given this tick.
        given: usize,
        /// Capacity fixed at construction.
        max: usize,
    },
    /// The QP solver could not be set up (a bug or an impossible setting).
    #[error("QP setup failed: {0}")]
    QpSetup(String),
    /// A computed quantity was not finite; the tick is refused rather than sending NaN to the robot.
    #[error("non-finite {what} computed at t = {t} s")]
    NonFinite {
        /// Which quantity.
        what: &'static str,
        /// Simulation time of the tick.
        t: f64,
    },
}
