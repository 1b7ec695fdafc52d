//! `nscbf._native.RobotModel`: the immutable robot model, numpy in and out. Every method recomputes
//! the kinematics at the given q (calls from Python are not hot), in one scratch workspace.

use std::path::Path;
use std::sync::{Arc, Mutex};

use nalgebra::Vector3;
use numpy::{PyArray1, PyArray2, PyArray3, ToPyArray};
use pyo3::prelude::*;
use pyo3::types::PyDict;

use nscbf_model::{Mat3x7, Mat6x7, RobotData, RobotModel, Vec7};

use crate::convert::{isometry_to_matrix, to_py_matrix, to_py_vector, vector, vector3};
use crate::error::{guard, value_error, ModelErrorWrap};

/// `m` if every entry is finite; otherwise a ValueError naming `inputs`: finite inputs of absurd magnitude
/// (qd = 1e300 rad/s, a point 1e308 m away) overflow f64, and inf/NaN must not reach Python as a result.
fn finite_result<const R: usize, const C: usize>(
    m: nalgebra::SMatrix<f64, R, C>,
    inputs: &str,
) -> PyResult<nalgebra::SMatrix<f64, R, C>> {
    if m.iter().all(|x| x.is_finite()) {
        Ok(m)
    } else {
        Err(value_error(format!("{inputs}: too large, the result overflows f64")))
    }
}

/// The Panda model loaded from URDF (see the stub python/nscbf/_native.pyi).
#[pyclass(frozen, name = "RobotModel", module = "nscbf._native")]
pub(crate) struct PyRobotModel {
    model: Arc<RobotModel>,
    scratch: Mutex<RobotData>,
}

impl PyRobotModel {
    /// The shared core model, for the other bindings (controller, recorder, capsule distances).
    pub(crate) fn inner(&self) -> &Arc<RobotModel> {
        &self.model
    }

    /// Runs `f` on the scratch workspace after `update_kinematics` (or `update` when qd is given) at q.
    fn with_data<T>(
        &self,
        q: &Vec7,
        qd: Option<&Vec7>,
        f: impl FnOnce(&RobotModel, &RobotData) -> T,
    ) -> PyResult<T> {
        // The core does not panic; `guard` is the backstop so that none could reach Python.
        guard(|| {
            // A poisoned lock only means an earlier call panicked mid-update; the next update overwrites all.
            let mut data = self.scratch.lock().unwrap_or_else(|e| e.into_inner());
            match qd {
                Some(qd) => self.model.update(&mut data, q, qd),
                None => self.model.update_kinematics(&mut data, q),
            }
            Ok(f(&self.model, &data))
        })
    }

    /// Index of a frame by name, or a ValueError listing the valid names.
    fn frame(&self, name: &str) -> PyResult<usize> {
        self.model.frame_index(name).ok_or_else(|| {
            value_error(format!(
                "frame: unknown frame '{name}'; valid frames: {}",
                self.model.frame_names().join(", ")
            ))
        })
    }
}

#[pymethods]
impl PyRobotModel {
    /// Loads and validates a URDF; `tip` is the frame of `pose`/`jacobian`/`jdot_qd`.
    #[staticmethod]
    #[pyo3(signature = (path, tip = "panda_link8"))]
    fn from_urdf(path: &str, tip: &str) -> PyResult<Self> {
        guard(|| {
            let model =
                RobotModel::from_urdf_file(Path::new(path), tip).map_err(ModelErrorWrap::from)?;
            let scratch = Mutex::new(RobotData::new(&model));
            Ok(Self {
                model: Arc::new(model),
                scratch,
            })
        })
    }

    /// Name of the tip frame.
    #[getter]
    fn tip(&self) -> String {
        self.model
            .frame_names()
            .get(self.model.tip_frame())
            .cloned()
            .unwrap_or_default()
    }

    /// Every frame of the chain, root first.
    #[getter]
    fn link_names(&self) -> Vec<String> {
        self.model.frame_names().to_vec()
    }

    /// The 7 revolute joints.
    #[getter]
    fn joint_names(&self) -> Vec<String> {
        self.model.joint_names().to_vec()
    }

    #[getter]
    fn q_min<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f64>> {
        to_py_vector(py, self.model.q_min())
    }

    #[getter]
    fn q_max<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f64>> {
        to_py_vector(py, self.model.q_max())
    }

    #[getter]
    fn q_mid<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f64>> {
        to_py_vector(py, &self.model.q_mid())
    }

    #[getter]
    fn qd_max<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f64>> {
        to_py_vector(py, self.model.qd_max())
    }

    #[getter]
    fn tau_max<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f64>> {
        to_py_vector(py, self.model.tau_max())
    }

    /// One dict per capsule: name, link, a, b (segment ends in the link frame), radius.
    fn capsules<'py>(&self, py: Python<'py>) -> PyResult<Vec<Bound<'py, PyDict>>> {
        let names = self.model.frame_names();
        self.model
            .capsules()
            .iter()
            .map(|c| {
                let d = PyDict::new(py);
                d.set_item("name", &c.name)?;
                d.set_item("link", names.get(c.frame).cloned().unwrap_or_default())?;
                d.set_item("a", to_py_vector(py, &c.a))?;
                d.set_item("b", to_py_vector(py, &c.b))?;
                d.set_item("radius", c.radius)?;
                Ok(d)
            })
            .collect()
    }

    /// 4x4 world pose of the tip.
    fn pose<'py>(
        &self,
        py: Python<'py>,
        q: Bound<'_, PyAny>,
    ) -> PyResult<Bound<'py, PyArray2<f64>>> {
        let q = vector::<7>("q", &q)?;
        Ok(to_py_matrix(
            py,
            &self.with_data(&q, None, |_, d| isometry_to_matrix(&d.tip_pose))?,
        ))
    }

    /// 4x4 world pose of a named frame.
    fn frame_pose<'py>(
        &self,
        py: Python<'py>,
        q: Bound<'_, PyAny>,
        frame: &str,
    ) -> PyResult<Bound<'py, PyArray2<f64>>> {
        let (q, f) = (vector::<7>("q", &q)?, self.frame(frame)?);
        let pose = self.with_data(&q, None, |_, d| {
            d.frame_poses.get(f).map(isometry_to_matrix)
        })?;
        Ok(to_py_matrix(py, &pose.unwrap_or_default()))
    }

    /// (n_frames, 4, 4) world poses of every frame.
    fn link_poses<'py>(
        &self,
        py: Python<'py>,
        q: Bound<'_, PyAny>,
    ) -> PyResult<Bound<'py, PyArray3<f64>>> {
        let q = vector::<7>("q", &q)?;
        let poses: Vec<_> = self.with_data(&q, None, |_, d| {
            d.frame_poses.iter().map(isometry_to_matrix).collect()
        })?;
        let arr = numpy::ndarray::Array3::from_shape_fn((poses.len(), 4, 4), |(k, r, c)| {
            poses.get(k).map_or(0.0, |m| m[(r, c)])
        });
        Ok(arr.to_pyarray(py))
    }

    /// 6x7 tip Jacobian, world frame, linear rows first.
    fn jacobian<'py>(
        &self,
        py: Python<'py>,
        q: Bound<'_, PyAny>,
    ) -> PyResult<Bound<'py, PyArray2<f64>>> {
        let q = vector::<7>("q", &q)?;
        Ok(to_py_matrix(
            py,
            &self.with_data(&q, None, |_, d| d.jacobian)?,
        ))
    }

    /// 6x7 Jacobian of a named frame's origin.
    fn frame_jacobian<'py>(
        &self,
        py: Python<'py>,
        q: Bound<'_, PyAny>,
        frame: &str,
    ) -> PyResult<Bound<'py, PyArray2<f64>>> {
        let (q, f) = (vector::<7>("q", &q)?, self.frame(frame)?);
        let mut out = Mat6x7::zeros();
        self.with_data(&q, None, |m, d| m.frame_jacobian(d, f, &mut out))?;
        Ok(to_py_matrix(py, &out))
    }

    /// 3x7 Jacobian of the world point `point` held fixed on `frame`.
    fn point_jacobian<'py>(
        &self,
        py: Python<'py>,
        q: Bound<'_, PyAny>,
        frame: &str,
        point: Bound<'_, PyAny>,
    ) -> PyResult<Bound<'py, PyArray2<f64>>> {
        let (q, f, p) = (
            vector::<7>("q", &q)?,
            self.frame(frame)?,
            vector3("point", &point)?,
        );
        let mut out = Mat3x7::zeros();
        self.with_data(&q, None, |m, d| m.point_jacobian(d, f, &p, &mut out))?;
        Ok(to_py_matrix(py, &finite_result(out, "point")?))
    }

    /// (6,) Jdot*qd of the tip.
    fn jdot_qd<'py>(
        &self,
        py: Python<'py>,
        q: Bound<'_, PyAny>,
        qd: Bound<'_, PyAny>,
    ) -> PyResult<Bound<'py, PyArray1<f64>>> {
        let (q, qd) = (vector::<7>("q", &q)?, vector::<7>("qd", &qd)?);
        Ok(to_py_vector(
            py,
            &finite_result(self.with_data(&q, Some(&qd), |_, d| d.jdot_qd)?, "qd")?,
        ))
    }

    /// (3,) Jdot*qd of the world point `point` fixed on `frame`.
    fn point_jdot_qd<'py>(
        &self,
        py: Python<'py>,
        q: Bound<'_, PyAny>,
        qd: Bound<'_, PyAny>,
        frame: &str,
        point: Bound<'_, PyAny>,
    ) -> PyResult<Bound<'py, PyArray1<f64>>> {
        let (q, qd) = (vector::<7>("q", &q)?, vector::<7>("qd", &qd)?);
        let (f, p): (usize, Vector3<f64>) = (self.frame(frame)?, vector3("point", &point)?);
        Ok(to_py_vector(
            py,
            &finite_result(self.with_data(&q, Some(&qd), |m, d| m.point_jdot_qd(d, f, &p))?, "qd or point")?,
        ))
    }

    /// 7x7 mass matrix M(q).
    fn mass_matrix<'py>(
        &self,
        py: Python<'py>,
        q: Bound<'_, PyAny>,
    ) -> PyResult<Bound<'py, PyArray2<f64>>> {
        let q = vector::<7>("q", &q)?;
        Ok(to_py_matrix(
            py,
            &self.with_data(&q, Some(&Vec7::zeros()), |_, d| d.mass)?,
        ))
    }

    /// 7x7 Coriolis matrix C(q, qd) (Christoffel form).
    fn coriolis_matrix<'py>(
        &self,
        py: Python<'py>,
        q: Bound<'_, PyAny>,
        qd: Bound<'_, PyAny>,
    ) -> PyResult<Bound<'py, PyArray2<f64>>> {
        let (q, qd) = (vector::<7>("q", &q)?, vector::<7>("qd", &qd)?);
        Ok(to_py_matrix(
            py,
            &finite_result(self.with_data(&q, Some(&qd), |_, d| d.coriolis)?, "qd")?,
        ))
    }

    /// (7,) gravity torque G(q).
    fn gravity<'py>(
        &self,
        py: Python<'py>,
        q: Bound<'_, PyAny>,
    ) -> PyResult<Bound<'py, PyArray1<f64>>> {
        let q = vector::<7>("q", &q)?;
        Ok(to_py_vector(
            py,
            &self.with_data(&q, Some(&Vec7::zeros()), |_, d| d.gravity)?,
        ))
    }

    fn __repr__(&self) -> String {
        format!(
            "RobotModel(tip='{}', frames={})",
            self.tip(),
            self.model.frame_names().len()
        )
    }
}

pub(crate) fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<PyRobotModel>()?;
    Ok(())
}
