//! Bindings of the safety layer's pieces for tests and analysis: capsule distances, barrier rows at an
//! arbitrary state, and one QP instance. Not hot: each call allocates its own workspace.

use nalgebra::Vector3;
use numpy::ndarray::{Array1, Array2, Array3, Array4};
use numpy::ToPyArray;
use pyo3::prelude::*;
use pyo3::types::PyDict;

use nscbf_control::safety::capsule::{point_kinematics, ClosestPoint, WorldSegment};
use nscbf_control::safety::{BarrierInput, BarrierRow, QpRow, QpSolverSettings, SafetyLayer, SafetySettings, TwoVarQp};
use nscbf_control::Obstacle;
use nscbf_model::{Mat3x7, Mat7, RobotData, Vec7};

use crate::convert::{obstacles_into, rows, vector};
use crate::error::{guard, value_error};
use crate::controller::PyController;
use crate::model::PyRobotModel;

/// Closest points, distances, directions and point Jacobians of every capsule to every point (k, 3).
#[pyfunction]
fn capsule_distances<'py>(
    py: Python<'py>,
    model: PyRef<'_, PyRobotModel>,
    q: Bound<'py, PyAny>,
    points: Bound<'py, PyAny>,
) -> PyResult<Bound<'py, PyDict>> {
    let q = vector::<7>("q", &q)?;
    let points = rows::<3>("points", &points)?;
    let model = model.inner().clone();
    let (rho, d, n, jac) = guard(|| {
        let mut data = RobotData::new(&model);
        // update (not only kinematics): the Jacobians come from the same workspace as in the controller.
        model.update(&mut data, &q, &Vec7::zeros());
        let caps = model.capsules();
        let k = points.len();
        let mut rho = Array3::<f64>::zeros((caps.len(), k, 3));
        let mut d = Array2::<f64>::zeros((caps.len(), k));
        let mut n = Array3::<f64>::zeros((caps.len(), k, 3));
        let mut jac = Array4::<f64>::zeros((caps.len(), k, 3, 7));
        let mut j = Mat3x7::zeros();
        for (ci, cap) in caps.iter().enumerate() {
            let seg = WorldSegment::compute(&data, cap.frame, &cap.a, &cap.b, &Vector3::zeros());
            for (pi, p) in points.iter().enumerate() {
                let cp = ClosestPoint::compute(&seg, &Vector3::new(p[0], p[1], p[2]), None);
                point_kinematics(&model, &data, cap.frame, &cp.rho, &mut j);
                d[[ci, pi]] = cp.d;
                for r in 0..3 {
                    rho[[ci, pi, r]] = cp.rho[r];
                    n[[ci, pi, r]] = cp.n[r];
                    for c in 0..7 {
                        jac[[ci, pi, r, c]] = j[(r, c)];
                    }
                }
            }
        }
        Ok((rho, d, n, jac))
    })?;
    let out = PyDict::new(py);
    out.set_item("rho", rho.to_pyarray(py))?;
    out.set_item("d", d.to_pyarray(py))?;
    out.set_item("n", n.to_pyarray(py))?;
    out.set_item("J", jac.to_pyarray(py))?;
    Ok(out)
}

/// `[controller.safety]` settings from a Python dict (None: defaults), validated; errors name the key.
fn safety_settings(py: Python<'_>, settings: Option<&Bound<'_, PyDict>>) -> PyResult<SafetySettings> {
    let s: SafetySettings = match settings {
        None => SafetySettings::default(),
        Some(d) => {
            let json: String = py.import("json")?.call_method1("dumps", (d,))?.extract()?;
            serde_json::from_str(&json).map_err(|e| value_error(format!("settings: {e}")))?
        }
    };
    s.validate().map_err(|e| value_error(format!("settings.{}: {}", e.key, e.reason)))?;
    Ok(s)
}

/// The barrier rows (32)-(33) in torque space at (q, qd) for obstacles (k, 7) [x, y, z, vx, vy, vz, r]
/// (spheres) or (k, 13) [a, va, r, b, vb] (capsules),
/// obstacle-major (row = obstacle * n_capsules + capsule). The prediction for an input u (gravity-compensated
/// torque, (21)) is d_i dh_i/dt = -A_bf u + b_bf - kappa.
#[pyfunction]
#[pyo3(signature = (model, q, qd, obstacles, settings = None))]
fn barrier_rows_at<'py>(
    py: Python<'py>,
    model: PyRef<'_, PyRobotModel>,
    q: Bound<'py, PyAny>,
    qd: Bound<'py, PyAny>,
    obstacles: Bound<'py, PyAny>,
    settings: Option<&Bound<'py, PyDict>>,
) -> PyResult<Bound<'py, PyDict>> {
    let q = vector::<7>("q", &q)?;
    let qd = vector::<7>("qd", &qd)?;
    let mut obs: Vec<Obstacle> = Vec::new();
    obstacles_into("obstacles", &obstacles, &mut obs)?;
    let settings = safety_settings(py, settings)?;
    let model = model.inner().clone();
    let rows = guard(|| {
        let mut layer = SafetyLayer::new(&settings, &model, obs.len())
            .map_err(|e| value_error(format!("settings: {e}")))?;
        let mut data = RobotData::new(&model);
        model.update(&mut data, &q, &qd);
        let mass_inv = data.mass.cholesky().map(|c| c.inverse()).unwrap_or_else(Mat7::zeros);
        layer.evaluate_barriers(&BarrierInput {
            model: &model,
            data: &data,
            qd: &qd,
            mass_inv: &mass_inv,
            n_t: &Vec7::zeros(),
            z_dq: 0.0,
            v_n: 0.0,
            u_nominal: &Vec7::zeros(),
            obstacles: &obs,
        });
        Ok(layer.rows().to_vec())
    })?;
    rows_dict(py, &rows)
}

/// The controller's last tick's barrier rows (obstacle-major), as `barrier_rows_at` returns them.
#[pyfunction]
fn barrier_rows<'py>(py: Python<'py>, controller: PyRef<'_, PyController>) -> PyResult<Bound<'py, PyDict>> {
    rows_dict(py, controller.inner().safety().rows())
}

/// The rows as numpy arrays.
fn rows_dict<'py>(py: Python<'py>, rows: &[BarrierRow]) -> PyResult<Bound<'py, PyDict>> {
    let m = rows.len();
    let a_bf = Array2::from_shape_fn((m, 7), |(i, k)| rows[i].a_bf[k]);
    let col = |f: &dyn Fn(&BarrierRow) -> f64| Array1::from_iter(rows.iter().map(f));
    let vec3 = |f: &dyn Fn(&BarrierRow) -> Vector3<f64>| {
        Array2::from_shape_fn((m, 3), |(i, k)| f(&rows[i])[k])
    };
    let out = PyDict::new(py);
    out.set_item("A_bf", a_bf.to_pyarray(py))?;
    out.set_item("b_bf", col(&|r| r.b_bf).to_pyarray(py))?;
    out.set_item("kappa", col(&|r| r.kappa).to_pyarray(py))?;
    out.set_item("A_z", Array2::from_shape_fn((m, 2), |(i, k)| rows[i].a_z[k]).to_pyarray(py))?;
    out.set_item("b_z", col(&|r| r.b_z).to_pyarray(py))?;
    out.set_item("h", col(&|r| r.h).to_pyarray(py))?;
    out.set_item("d", col(&|r| r.d).to_pyarray(py))?;
    out.set_item("gap", col(&|r| r.gap).to_pyarray(py))?;
    out.set_item("d_dot", col(&|r| r.d_dot).to_pyarray(py))?;
    out.set_item("rho", vec3(&|r| r.rho).to_pyarray(py))?;
    out.set_item("n", vec3(&|r| r.n).to_pyarray(py))?;
    out.set_item("capsule", rows.iter().map(|r| r.capsule).collect::<Vec<_>>())?;
    out.set_item("obstacle", rows.iter().map(|r| r.obstacle).collect::<Vec<_>>())?;
    out.set_item("interior", rows.iter().map(|r| r.interior).collect::<Vec<_>>())?;
    out.set_item("obstacle_interior", rows.iter().map(|r| r.obstacle_interior).collect::<Vec<_>>())?;
    out.set_item("inside", rows.iter().map(|r| r.inside).collect::<Vec<_>>())?;
    out.set_item("floored", rows.iter().map(|r| r.floored).collect::<Vec<_>>())?;
    Ok(out)
}

/// One QP (45) instance: min 1/2 (z0^2 + beta^2 z1^2) s.t. A z <= b, lo <= z <= hi, solved by the
/// layer's Clarabel code. Returns (status, z).
#[pyfunction]
#[pyo3(signature = (a, b, beta = 1.0, lo = None, hi = None))]
fn solve_qp_instance<'py>(
    a: Bound<'py, PyAny>,
    b: Bound<'py, PyAny>,
    beta: f64,
    lo: Option<Bound<'py, PyAny>>,
    hi: Option<Bound<'py, PyAny>>,
) -> PyResult<(String, [f64; 2])> {
    let a = rows::<2>("a", &a)?;
    let bv: Vec<f64> = crate::convert::float_array::<numpy::ndarray::Ix1>("b", "(k,)", &b)?.as_array().iter().copied().collect();
    if bv.len() != a.len() || bv.iter().any(|x| !x.is_finite()) {
        return Err(value_error(format!("b: expected {} finite values, got {}", a.len(), bv.len())));
    }
    let lo = match lo {
        Some(l) => vector::<2>("lo", &l)?,
        None => nalgebra::Vector2::new(-1e3, -1e3),
    };
    let hi = match hi {
        Some(h) => vector::<2>("hi", &h)?,
        None => nalgebra::Vector2::new(1e3, 1e3),
    };
    if !(beta > 0.0 && beta.is_finite()) {
        return Err(value_error(format!("beta: must be finite and > 0, got {beta}")));
    }
    guard(|| {
        let mut qp = TwoVarQp::new(a.len(), beta, None, &QpSolverSettings::default()).map_err(value_error)?;
        let qrows: Vec<QpRow> = a.iter().zip(&bv).map(|(a, b)| QpRow { a: *a, b: *b, slack: 0.0 }).collect();
        let sol = qp.solve(&qrows, [lo[0], lo[1]], [hi[0], hi[1]]);
        // Clarabel's status; an instance z = 0 solves (no Clarabel call) reports "Solved" too.
        let status = if sol.trivial { nscbf_control::safety::QpStatus::Solved } else { nscbf_control::safety::QpStatus::of(&sol) };
        Ok((status.as_str().to_string(), sol.z))
    })
}

pub(crate) fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(capsule_distances, m)?)?;
    m.add_function(wrap_pyfunction!(barrier_rows_at, m)?)?;
    m.add_function(wrap_pyfunction!(barrier_rows, m)?)?;
    m.add_function(wrap_pyfunction!(solve_qp_instance, m)?)?;
    Ok(())
}
