//! `nscbf._native.Recorder`: one episode to MCAP through `nscbf-record`. `record_tick` turns the
//! controller's last tick into /joint_states, /controller, /safety and, with visuals, /tf and /scene.

use std::collections::BTreeMap;
use std::sync::Arc;

use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion, Vector3};
use pyo3::exceptions::PyOSError;
use pyo3::prelude::*;

use nscbf_control::safety::{SafetyTelemetry, SAFETY_TELEMETRY_SCHEMA};
use nscbf_control::NominalTelemetry;
use nscbf_model::RobotModel;
use nscbf_record::{
    CapsuleVisual, Clearance, FramePose, JointStates, LogLevel, Metadata, RecordError, Recorder, SceneState, Sphere,
    JOINT_STATES_SCHEMA, WORLD_FRAME,
};

use crate::controller::PyController;
use crate::convert::{rows_into, vector, vector3};
use crate::error::{guard, value_error};
use crate::model::PyRobotModel;

/// Topics written by `record_tick`.
const JOINT_STATES: &str = "/joint_states";
const CONTROLLER: &str = "/controller";
const SAFETY: &str = "/safety";
/// `name` of the /log entries written from Python.
const LOG_NAME: &str = "nscbf";

/// I/O failures are OSError; everything else (bad time, unknown topic, bad JSON, closed) ValueError.
fn record_error(e: RecordError) -> PyErr {
    match e {
        RecordError::Create { .. } | RecordError::Write { .. } => PyOSError::new_err(e.to_string()),
        _ => value_error(e.to_string()),
    }
}

/// An MCAP recording of one episode (see the stub python/nscbf/_native.pyi).
#[pyclass(name = "Recorder", module = "nscbf._native")]
pub(crate) struct PyRecorder {
    /// None once closed.
    recorder: Option<Recorder>,
    path: String,
    model: Arc<RobotModel>,
    // Per-tick buffers, reused so that a tick allocates nothing once they have grown.
    obstacles: Vec<[f64; 7]>,
    spheres: Vec<Sphere>,
    clearances: Vec<Clearance>,
}

impl PyRecorder {
    fn open(&mut self) -> PyResult<&mut Recorder> {
        let path = &self.path;
        self.recorder.as_mut().ok_or_else(|| value_error(format!("{path}: recorder is closed")))
    }
}

/// The capsules of `model` as scene geometry in their link frames.
fn capsule_visuals(model: &RobotModel) -> Vec<CapsuleVisual> {
    let frames = model.frame_names();
    model
        .capsules()
        .iter()
        .map(|c| CapsuleVisual {
            name: c.name.clone(),
            frame: frames.get(c.frame).cloned().unwrap_or_else(|| WORLD_FRAME.to_string()),
            a: c.a,
            b: c.b,
            radius: c.radius,
        })
        .collect()
}

/// Per capsule, the line from the obstacle point of its worst pair to its closest point, coloured by that h.
fn fill_clearances(safety: &SafetyTelemetry, obstacles: &[[f64; 7]], out: &mut Vec<Clearance>) {
    out.clear();
    let n = safety.h.len.min(safety.h.values.len());
    for i in 0..n {
        let (Some(&h), Some(rho), Some(&oi)) = (safety.h.values.get(i), safety.rho.values.get(i), safety.obstacle.values.get(i))
        else {
            continue;
        };
        // oi < 0: no obstacle point this tick; rows of dropped points never become the worst pair.
        let Some(o) = usize::try_from(oi).ok().and_then(|oi| obstacles.get(oi)) else { continue };
        let to = Vector3::from(*rho);
        if to.iter().all(|x| x.is_finite()) {
            out.push(Clearance { from: Vector3::new(o[0], o[1], o[2]), to, h });
        }
    }
}

#[pymethods]
impl PyRecorder {
    /// Creates (truncates) the MCAP file at `path` and writes `metadata` (record name -> {key: value}).
    #[new]
    fn new(path: &str, model: PyRef<'_, PyRobotModel>, metadata: &Bound<'_, PyAny>) -> PyResult<Self> {
        let metadata: Metadata = metadata
            .extract::<BTreeMap<String, BTreeMap<String, String>>>()
            .map_err(|_| value_error("metadata: expected dict[str, dict[str, str]]"))?;
        let model = model.inner().clone();
        guard(|| {
            let mut rec = Recorder::create(path, &metadata).map_err(record_error)?;
            rec.set_capsules(&capsule_visuals(&model)).map_err(record_error)?;
            rec.register_json(JOINT_STATES, "nscbf.JointStates", JOINT_STATES_SCHEMA).map_err(record_error)?;
            rec.register_json(CONTROLLER, "nscbf.NominalTelemetry", NominalTelemetry::SCHEMA).map_err(record_error)?;
            rec.register_json(SAFETY, "nscbf.SafetyTelemetry", SAFETY_TELEMETRY_SCHEMA).map_err(record_error)?;
            Ok(Self {
                recorder: Some(rec),
                path: path.to_string(),
                model,
                obstacles: Vec::new(),
                spheres: Vec::new(),
                clearances: Vec::new(),
            })
        })
    }

    /// The file being written.
    #[getter]
    fn path(&self) -> String {
        self.path.clone()
    }

    /// Writes the controller's last tick; with `visuals` also /tf and /scene.
    #[allow(clippy::too_many_arguments)]
    #[pyo3(signature = (t, controller, q, qd, obstacles, ref_position, ref_quat, visuals))]
    fn record_tick(
        &mut self,
        t: f64,
        controller: PyRef<'_, PyController>,
        q: Bound<'_, PyAny>,
        qd: Bound<'_, PyAny>,
        obstacles: Bound<'_, PyAny>,
        ref_position: Bound<'_, PyAny>,
        ref_quat: Bound<'_, PyAny>,
        visuals: bool,
    ) -> PyResult<()> {
        let q = vector::<7>("q", &q)?;
        let qd = vector::<7>("qd", &qd)?;
        rows_into::<7>("obstacles", &obstacles, &mut self.obstacles)?;
        let position = vector3("ref_position", &ref_position)?;
        let wxyz = vector::<4>("ref_quat", &ref_quat)?;
        let quat = Quaternion::new(wxyz[0], wxyz[1], wxyz[2], wxyz[3]);
        if quat.norm() <= 1e-9 {
            return Err(value_error("ref_quat: must have a nonzero norm"));
        }
        let reference = Isometry3::from_parts(Translation3::from(position), UnitQuaternion::from_quaternion(quat));
        let ctrl = controller.inner();
        if ctrl.model().frame_names() != self.model.frame_names() {
            return Err(value_error("controller: its robot model has other frames than the recorder's"));
        }
        guard(|| {
            let Self { recorder, path, model, obstacles, spheres, clearances } = self;
            let rec = recorder.as_mut().ok_or_else(|| value_error(format!("{path}: recorder is closed")))?;
            let tel = ctrl.telemetry();
            let joints = JointStates {
                name: model.joint_names(),
                position: q.as_slice(),
                velocity: qd.as_slice(),
                effort: &tel.nominal.tau,
            };
            rec.log_json_value(JOINT_STATES, t, &joints).map_err(record_error)?;
            rec.log_json_value(CONTROLLER, t, tel.nominal).map_err(record_error)?;
            rec.log_json_value(SAFETY, t, tel.safety).map_err(record_error)?;
            if !visuals {
                return Ok(());
            }
            // Each frame relative to its parent in the serial chain (root first), the root in the world.
            let frames = model.frame_names();
            let poses = &ctrl.data().frame_poses;
            let root = frames.first().zip(poses.first()).map(|(name, pose)| FramePose {
                parent: WORLD_FRAME,
                child: name,
                pose: *pose,
            });
            let links = frames.windows(2).zip(poses.windows(2)).filter_map(|(names, pair)| match (names, pair) {
                ([parent, child], [p, c]) => Some(FramePose { parent, child, pose: p.inv_mul(c) }),
                _ => None,
            });
            rec.log_transforms(t, root.into_iter().chain(links)).map_err(record_error)?;

            spheres.clear();
            spheres.extend(obstacles.iter().map(|o| Sphere { center: Vector3::new(o[0], o[1], o[2]), radius: o[6] }));
            fill_clearances(tel.safety, obstacles, clearances);
            let state = SceneState { obstacles: spheres, reference: Some(&reference), clearances };
            rec.log_scene(t, &state).map_err(record_error)
        })
    }

    /// Declares an extra JSON channel (e.g. /truth) with its JSON schema; once per topic.
    fn register_json_channel(&mut self, topic: &str, schema_name: &str, json_schema: &str) -> PyResult<()> {
        let rec = self.open()?;
        guard(|| rec.register_json(topic, schema_name, json_schema).map_err(record_error))
    }

    /// A message (one JSON document) on a channel declared with register_json_channel.
    fn log_json(&mut self, topic: &str, t: f64, json: &str) -> PyResult<()> {
        let rec = self.open()?;
        guard(|| rec.log_json(topic, t, json).map_err(record_error))
    }

    /// A /log entry; level in {debug, info, warning, error, fatal}.
    fn log(&mut self, t: f64, level: &str, message: &str) -> PyResult<()> {
        let level: LogLevel = level.parse().map_err(|e: RecordError| value_error(format!("level: {e}")))?;
        let rec = self.open()?;
        guard(|| rec.log(t, level, LOG_NAME, message).map_err(record_error))
    }

    /// Puts everything written so far in the file (it then survives a killed process).
    fn flush(&mut self) -> PyResult<()> {
        let rec = self.open()?;
        guard(|| rec.flush().map_err(record_error))
    }

    /// Writes the summary and footer and closes the file; a second close does nothing.
    fn close(&mut self) -> PyResult<()> {
        match self.recorder.take() {
            Some(rec) => guard(|| rec.finish().map_err(record_error)),
            None => Ok(()),
        }
    }

    fn __enter__(slf: PyRef<'_, Self>) -> PyRef<'_, Self> {
        slf
    }

    /// Closes the file; exceptions from the `with` body propagate.
    #[pyo3(signature = (_exc_type=None, _exc_value=None, _traceback=None))]
    fn __exit__(
        &mut self,
        _exc_type: Option<&Bound<'_, PyAny>>,
        _exc_value: Option<&Bound<'_, PyAny>>,
        _traceback: Option<&Bound<'_, PyAny>>,
    ) -> PyResult<bool> {
        self.close()?;
        Ok(false)
    }

    fn __repr__(&self) -> String {
        let state = if self.recorder.is_some() { "open" } else { "closed" };
        format!("Recorder({:?}, {state})", self.path)
    }
}

pub(crate) fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<PyRecorder>()
}
