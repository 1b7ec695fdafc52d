//! The one place where core errors become Python exceptions, and where panics are stopped.

use std::panic::{catch_unwind, AssertUnwindSafe};

use nscbf_control::{ControlError, SettingsError};
use nscbf_record::RecordError;
use pyo3::create_exception;
use pyo3::exceptions::{PyOSError, PyRuntimeError, PyTypeError, PyValueError};
use pyo3::prelude::*;

create_exception!(_native, ModelError, PyValueError, "A URDF that cannot be loaded or fails validation.");

pub(crate) fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add("ModelError", m.py().get_type::<ModelError>())?;
    Ok(())
}

/// Bad input from Python (wrong shape, NaN, unknown key): ValueError with the message as given.
pub(crate) fn value_error(msg: impl Into<String>) -> PyErr {
    PyValueError::new_err(msg.into())
}

/// An argument of the wrong kind (a list where a float64 array is expected, another dtype): TypeError.
pub(crate) fn type_error(msg: impl Into<String>) -> PyErr {
    PyTypeError::new_err(msg.into())
}

/// A failure inside the bindings themselves (not the caller's input): RuntimeError.
pub(crate) fn internal_error(what: &str, e: impl std::fmt::Display) -> PyErr {
    PyRuntimeError::new_err(format!("{what}: {e}"))
}

/// Runs `f` and turns a Rust panic into a RuntimeError, so that no panic ever crosses into Python.
/// The cores are written not to panic; this is the backstop.
pub(crate) fn guard<T>(f: impl FnOnce() -> PyResult<T>) -> PyResult<T> {
    match catch_unwind(AssertUnwindSafe(f)) {
        Ok(r) => r,
        Err(payload) => {
            let what = payload
                .downcast_ref::<&str>()
                .map(|s| s.to_string())
                .or_else(|| payload.downcast_ref::<String>().cloned())
                .unwrap_or_else(|| "unknown panic".to_string());
            Err(PyRuntimeError::new_err(format!("internal error in nscbf native code: {what}")))
        }
    }
}

impl From<ModelErrorWrap> for PyErr {
    fn from(e: ModelErrorWrap) -> Self {
        ModelError::new_err(e.0.to_string())
    }
}

/// Newtype so that `?` converts a core model error into the Python `ModelError`.
pub(crate) struct ModelErrorWrap(pub nscbf_model::ModelError);

impl From<nscbf_model::ModelError> for ModelErrorWrap {
    fn from(e: nscbf_model::ModelError) -> Self {
        Self(e)
    }
}

/// "controller.<key>: <reason>" (the scenario's table is [controller]).
pub(crate) fn settings_error(e: SettingsError) -> PyErr {
    if e.key.is_empty() {
        value_error(format!("controller: {}", e.reason))
    } else {
        value_error(format!("controller.{}: {}", e.key, e.reason))
    }
}

/// Bad inputs are ValueErrors; a failure inside the controller is a RuntimeError.
pub(crate) fn control_error(e: ControlError) -> PyErr {
    match e {
        ControlError::Settings(s) => settings_error(s),
        ControlError::Input { what, reason } => value_error(format!("{what}: {reason}")),
        e @ ControlError::TooManyObstacles { .. } => value_error(format!("obstacles: {e}")),
        e => PyRuntimeError::new_err(e.to_string()),
    }
}

/// Recorder I/O failures are OSError; everything else (bad time, unknown topic, bad JSON, closed)
/// ValueError.
pub(crate) fn record_error(e: RecordError) -> PyErr {
    match e {
        RecordError::Create { .. } | RecordError::Write { .. } | RecordError::Live { .. } => PyOSError::new_err(e.to_string()),
        _ => value_error(e.to_string()),
    }
}
