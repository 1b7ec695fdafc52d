//! numpy <-> nalgebra conversions with validation: every input array is checked for shape and
//! finiteness, and a failure is a ValueError naming the argument.

use nalgebra::{Matrix4, SMatrix, SVector, Vector3};
use numpy::{PyArray1, PyArray2, PyReadonlyArray1, PyReadonlyArray2, PyUntypedArrayMethods, ToPyArray};
use pyo3::prelude::*;

use crate::error::value_error;

/// A length-N vector argument, checked: shape (N,), all finite.
pub(crate) fn vector<const N: usize>(name: &str, a: &PyReadonlyArray1<'_, f64>) -> PyResult<SVector<f64, N>> {
    if a.len() != N {
        return Err(value_error(format!("{name}: expected shape ({N},), got ({},)", a.len())));
    }
    let view = a.as_array();
    let mut out = SVector::<f64, N>::zeros();
    for (i, x) in view.iter().enumerate() {
        if !x.is_finite() {
            return Err(value_error(format!("{name}: element {i} is {x}, must be finite")));
        }
        out[i] = *x;
    }
    Ok(out)
}

/// A 3-vector argument.
pub(crate) fn vector3(name: &str, a: &PyReadonlyArray1<'_, f64>) -> PyResult<Vector3<f64>> {
    vector::<3>(name, a)
}

/// An (R, C) matrix argument, checked for shape and finiteness.
pub(crate) fn matrix<const R: usize, const C: usize>(
    name: &str,
    a: &PyReadonlyArray2<'_, f64>,
) -> PyResult<SMatrix<f64, R, C>> {
    let shape = a.shape();
    if shape != [R, C] {
        return Err(value_error(format!("{name}: expected shape ({R}, {C}), got ({}, {})", shape[0], shape[1])));
    }
    let view = a.as_array();
    let mut out = SMatrix::<f64, R, C>::zeros();
    for r in 0..R {
        for c in 0..C {
            let x = view[[r, c]];
            if !x.is_finite() {
                return Err(value_error(format!("{name}: element [{r}, {c}] is {x}, must be finite")));
            }
            out[(r, c)] = x;
        }
    }
    Ok(out)
}

/// A (k, COLS) array of rows (k may be 0), checked; returned row-major as a Vec of rows.
pub(crate) fn rows<const COLS: usize>(name: &str, a: &PyReadonlyArray2<'_, f64>) -> PyResult<Vec<[f64; COLS]>> {
    let mut out = Vec::new();
    rows_into(name, a, &mut out)?;
    Ok(out)
}

/// Fills `out` (len = rows read) from a (k, COLS) array without allocating when `out` has capacity.
pub(crate) fn rows_into<const COLS: usize>(
    name: &str,
    a: &PyReadonlyArray2<'_, f64>,
    out: &mut Vec<[f64; COLS]>,
) -> PyResult<()> {
    let shape = a.shape();
    if shape[1] != COLS {
        return Err(value_error(format!("{name}: expected shape (k, {COLS}), got ({}, {})", shape[0], shape[1])));
    }
    let view = a.as_array();
    out.clear();
    for r in 0..shape[0] {
        let mut row = [0.0; COLS];
        for (c, v) in row.iter_mut().enumerate() {
            let x = view[[r, c]];
            if !x.is_finite() {
                return Err(value_error(format!("{name}: element [{r}, {c}] is {x}, must be finite")));
            }
            *v = x;
        }
        out.push(row);
    }
    Ok(())
}

/// nalgebra vector -> numpy (N,).
pub(crate) fn to_py_vector<'py, const N: usize>(py: Python<'py>, v: &SVector<f64, N>) -> Bound<'py, PyArray1<f64>> {
    PyArray1::from_slice(py, v.as_slice())
}

/// nalgebra matrix -> numpy (R, C), row-major as numpy expects.
pub(crate) fn to_py_matrix<'py, const R: usize, const C: usize>(
    py: Python<'py>,
    m: &SMatrix<f64, R, C>,
) -> Bound<'py, PyArray2<f64>> {
    let arr = numpy::ndarray::Array2::from_shape_fn((R, C), |(r, c)| m[(r, c)]);
    arr.to_pyarray(py)
}

/// 4x4 homogeneous matrix of an isometry, for numpy.
pub(crate) fn isometry_to_matrix(iso: &nalgebra::Isometry3<f64>) -> Matrix4<f64> {
    iso.to_homogeneous()
}
