//! `nscbf._native.Recorder`: one episode to MCAP through `nscbf_record::EpisodeRecorder`, which owns the
//! channels and their content; this wrapper only converts arguments.

use std::collections::BTreeMap;

use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion, Vector3};
use pyo3::prelude::*;

use nscbf_control::Obstacle;
use nscbf_record::{
    BoxVisual, EpisodeRecorder, LogLevel, Metadata, ModelVisual, RecordError, RecordOptions, TruthSample,
};

use crate::controller::PyController;
use crate::convert::{nan_vector_into, obstacles_into, unit_quaternion, vector, vector3};
use crate::error::{guard, record_error, value_error};
use crate::model::PyRobotModel;

/// `name` of the /log entries written from Python.
const LOG_NAME: &str = "nscbf";

/// An MCAP recording of one episode (see the stub python/nscbf/_native.pyi).
#[pyclass(name = "Recorder", module = "nscbf._native")]
pub(crate) struct PyRecorder {
    /// None once closed.
    recorder: Option<EpisodeRecorder>,
    path: String,
    // Per-tick buffers, reused so that a tick allocates nothing once they have grown.
    obstacles: Vec<Obstacle>,
    /// centre, closing, h, safety_distance, link_radius, part_radius of /truth.
    per_link: [Vec<f64>; 6],
    /// The body part of each link's /truth values.
    parts: Vec<String>,
}

impl PyRecorder {
    /// The open episode recorder (the episode stepper writes each tick through it).
    pub(crate) fn open(&mut self) -> PyResult<&mut EpisodeRecorder> {
        let path = &self.path;
        self.recorder.as_mut().ok_or_else(|| value_error(format!("{path}: recorder is closed")))
    }
}

#[pymethods]
impl PyRecorder {
    /// Creates (truncates) the MCAP file at `path` and writes `metadata` (record name -> {key: value}).
    #[new]
    #[pyo3(signature = (path, model, metadata, flush_period_s=0.1))]
    fn new(path: &str, model: PyRef<'_, PyRobotModel>, metadata: &Bound<'_, PyAny>, flush_period_s: f64) -> PyResult<Self> {
        let metadata: Metadata = metadata
            .extract::<BTreeMap<String, BTreeMap<String, String>>>()
            .map_err(|_| value_error("metadata: expected dict[str, dict[str, str]]"))?;
        let model = model.inner().clone();
        let options = RecordOptions { flush_period_s, ..RecordOptions::default() };
        guard(|| {
            let rec = EpisodeRecorder::create(path, model, &metadata, options).map_err(record_error)?;
            Ok(Self {
                recorder: Some(rec),
                path: path.to_string(),
                obstacles: Vec::new(),
                per_link: Default::default(),
                parts: Vec::new(),
            })
        })
    }

    /// The file being written.
    #[getter]
    fn path(&self) -> String {
        self.path.clone()
    }

    /// Link names of the per-link entries of /safety and /truth, in the model's capsule order.
    #[getter]
    fn links(&mut self) -> PyResult<Vec<String>> {
        Ok(self.open()?.links().to_vec())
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
        obstacles_into("obstacles", &obstacles, &mut self.obstacles)?;
        let position = vector3("ref_position", &ref_position)?;
        let rotation = unit_quaternion("ref_quat", &ref_quat)?;
        let reference = Isometry3::from_parts(Translation3::from(position), rotation);
        let ctrl = controller.inner();
        let Self { recorder, path, obstacles, .. } = self;
        let rec = recorder.as_mut().ok_or_else(|| value_error(format!("{path}: recorder is closed")))?;
        guard(|| {
            rec.record_tick(t, ctrl, q.as_slice(), qd.as_slice(), obstacles, &reference, visuals)
                .map_err(record_error)
        })
    }

    /// Writes MuJoCo's ground truth of one tick on /truth (per-link arrays in `links` order); `part` names
    /// the body part of each link's values, `safety_distance` their D_s, `link_radius` and `part_radius`
    /// the radii that give the surface distance (all optional).
    #[allow(clippy::too_many_arguments)]
    #[pyo3(signature = (t, centre, closing, h, contacts, tip_position, tip_quat, ref_position, ref_quat,
                        part=None, safety_distance=None, link_radius=None, part_radius=None))]
    fn record_truth(
        &mut self,
        t: f64,
        centre: Bound<'_, PyAny>,
        closing: Bound<'_, PyAny>,
        h: Bound<'_, PyAny>,
        contacts: u32,
        tip_position: Bound<'_, PyAny>,
        tip_quat: Bound<'_, PyAny>,
        ref_position: Bound<'_, PyAny>,
        ref_quat: Bound<'_, PyAny>,
        part: Option<Vec<String>>,
        safety_distance: Option<Bound<'_, PyAny>>,
        link_radius: Option<Bound<'_, PyAny>>,
        part_radius: Option<Bound<'_, PyAny>>,
    ) -> PyResult<()> {
        let Self { recorder, path, per_link, parts, .. } = self;
        let rec = recorder.as_mut().ok_or_else(|| value_error(format!("{path}: recorder is closed")))?;
        let n = rec.links().len();
        let [c, cl, hh, sd, lr, pr] = per_link;
        parts.clear();
        if let Some(names) = part {
            if names.len() != n {
                return Err(value_error(format!("part: expected {n} names (one per link), got {}", names.len())));
            }
            parts.extend(names);
        }
        for (name, given, out) in [("safety_distance", safety_distance, &mut *sd), ("link_radius", link_radius, &mut *lr),
                                   ("part_radius", part_radius, &mut *pr)] {
            out.clear();
            if let Some(v) = given {
                nan_vector_into(name, &v, n, out)?;
            }
        }
        nan_vector_into("centre", &centre, n, c)?;
        nan_vector_into("closing", &closing, n, cl)?;
        nan_vector_into("h", &h, n, hh)?;
        let sample = TruthSample {
            link_radius: lr,
            part_radius: pr,
            centre: c,
            closing: cl,
            h: hh,
            part: parts,
            safety_distance: sd,
            contacts,
            tip_position: vector::<3>("tip_position", &tip_position)?.into(),
            tip_quat: vector::<4>("tip_quat", &tip_quat)?.into(),
            ref_position: vector::<3>("ref_position", &ref_position)?.into(),
            ref_quat: vector::<4>("ref_quat", &ref_quat)?.into(),
        };
        guard(|| rec.record_truth(t, &sample).map_err(record_error))
    }

    /// Declares an extra JSON channel (e.g. /metrics) with its JSON schema; once per topic.
    fn register_json_channel(&mut self, topic: &str, schema_name: &str, json_schema: &str) -> PyResult<()> {
        let rec = self.open()?.recorder();
        guard(|| rec.register_json(topic, schema_name, json_schema).map_err(record_error))
    }

    /// A message (one JSON document) on a channel declared with register_json_channel.
    fn log_json(&mut self, topic: &str, t: f64, json: &str) -> PyResult<()> {
        let rec = self.open()?.recorder();
        guard(|| rec.log_json(topic, t, json).map_err(record_error))
    }

    /// A /log entry; level in {debug, info, warning, error, fatal}.
    fn log(&mut self, t: f64, level: &str, message: &str) -> PyResult<()> {
        let level: LogLevel = level.parse().map_err(|e: RecordError| value_error(format!("level: {e}")))?;
        let rec = self.open()?.recorder();
        guard(|| rec.log(t, level, LOG_NAME, message).map_err(record_error))
    }

    /// The static scene on /models, once: `models` as (id, frame, pose [x, y, z, qw, qx, qy, qz], media
    /// type, bytes), `boxes` as (id, frame, centre [3], size [3], rgba [4]); each frame-locked.
    #[allow(clippy::type_complexity)]
    fn log_static_scene(
        &mut self,
        t: f64,
        models: Vec<(String, String, [f64; 7], String, Vec<u8>)>,
        boxes: Vec<(String, String, [f64; 3], [f64; 3], [f64; 4])>,
    ) -> PyResult<()> {
        let mut visuals = Vec::with_capacity(models.len());
        for (id, frame, p, media_type, data) in models {
            let q = Quaternion::new(p[3], p[4], p[5], p[6]);
            if q.norm().is_nan() || q.norm() <= 1e-9 {
                return Err(value_error(format!("models: {id}: the pose's quaternion must have a nonzero norm")));
            }
            let pose = Isometry3::from_parts(Translation3::new(p[0], p[1], p[2]), UnitQuaternion::from_quaternion(q));
            visuals.push(ModelVisual { id, frame, pose, media_type, data });
        }
        let boxes: Vec<BoxVisual<'_>> = boxes
            .iter()
            .map(|(id, frame, c, size, rgba)| BoxVisual {
                id,
                frame,
                center: Vector3::from(*c),
                size: Vector3::from(*size),
                rgba: *rgba,
            })
            .collect();
        let rec = self.open()?.recorder();
        guard(|| rec.log_static_scene(t, &visuals, &boxes).map_err(record_error))
    }

    /// Serves the recording's channels live on a Foxglove WebSocket server at host:port (0: any free port)
    /// while it is written; returns the port.
    fn serve_live(&mut self, host: &str, port: u16) -> PyResult<u16> {
        let rec = self.open()?.recorder();
        guard(|| rec.serve_live(host, port).map_err(record_error))
    }

    /// Stores a file in the recording (an MCAP attachment) at time `t`.
    fn attach(&mut self, name: &str, media_type: &str, t: f64, data: &[u8]) -> PyResult<()> {
        let rec = self.open()?.recorder();
        guard(|| rec.attach(name, media_type, t, data).map_err(record_error))
    }

    /// Puts everything written so far in the file (it then survives a killed process).
    fn flush(&mut self) -> PyResult<()> {
        let rec = self.open()?.recorder();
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
    // What a reader needs to know of the plot-only floats' precision (docs/recording.md).
    m.add("PLOT_MANTISSA_BITS", nscbf_record::PLOT_MANTISSA_BITS)?;
    m.add_class::<PyRecorder>()
}
