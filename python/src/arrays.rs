//! Conversions between numpy arrays and the library's types (frames, poses, cameras, JSON
//! reports), with the input checks that turn malformed arrays into `ValueError`s naming the problem.

use numpy::{
    Element, PyArray1, PyArray2, PyArray3, PyArrayDescrMethods, PyArrayDyn, PyArrayMethods, PyUntypedArray,
    PyUntypedArrayMethods,
};
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyList};
use pyo3::{IntoPyObjectExt, Py};
use s3slam::{PinholeCamera, Se3, So3};

/// Timestamps float64[K] and poses float64[K,4,4].
pub type StampedPoses<'py> = (Bound<'py, PyArray1<f64>>, Bound<'py, PyArray3<f64>>);
/// Vertices float32[N,3], faces int32[M,3], colours uint8[N,3].
pub type MeshArrays<'py> = (Bound<'py, PyArray2<f32>>, Bound<'py, PyArray2<i32>>, Bound<'py, PyArray2<u8>>);
/// Colour uint8[H,W,3] and depth float32[H,W].
pub type ViewArrays<'py> = (Bound<'py, PyArray3<u8>>, Bound<'py, PyArray2<f32>>);

/// The camera as the six numbers of the Python `camera=` dict: (w, h, fx, fy, cx, cy).
pub type CameraTuple = (u32, u32, f64, f64, f64, f64);

/// A checked camera; a `ValueError` with the library's message otherwise.
pub fn camera_from_tuple(c: CameraTuple) -> PyResult<PinholeCamera> {
    PinholeCamera::new(c.0, c.1, c.2, c.3, c.4, c.5).map_err(|e| PyValueError::new_err(format!("camera: {e}")))
}

/// `{"w", "h", "fx", "fy", "cx", "cy"}`, the form `Slam(camera=...)` takes.
pub fn camera_dict<'py>(py: Python<'py>, cam: &PinholeCamera) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    d.set_item("w", cam.width)?;
    d.set_item("h", cam.height)?;
    d.set_item("fx", cam.fx)?;
    d.set_item("fy", cam.fy)?;
    d.set_item("cx", cam.cx)?;
    d.set_item("cy", cam.cy)?;
    Ok(d)
}

/// `obj` as a numpy array of element type `T` and shape `want` (`None` entries match any size);
/// the error names `what`, the expected and the found dtype and shape.
pub fn checked_array<'py, T: Element>(
    obj: &Bound<'py, PyAny>,
    what: &str,
    want: &[Option<usize>],
) -> PyResult<Bound<'py, PyArrayDyn<T>>> {
    let py = obj.py();
    let expected_dtype = numpy::dtype::<T>(py);
    let expected = format!(
        "{} array of shape ({})",
        expected_dtype.str()?,
        want.iter().map(|d| d.map_or("any".to_string(), |n| n.to_string())).collect::<Vec<_>>().join(", ")
    );
    let Ok(arr) = obj.cast::<PyUntypedArray>() else {
        let type_name = obj.get_type().name()?;
        return Err(PyValueError::new_err(format!("{what}: expected a numpy {expected}, got a {type_name}")));
    };
    let shape = arr.shape();
    let shape_ok = shape.len() == want.len() && shape.iter().zip(want).all(|(s, w)| w.is_none_or(|w| *s == w));
    if !arr.dtype().is_equiv_to(&expected_dtype) || !shape_ok {
        return Err(PyValueError::new_err(format!(
            "{what}: expected a {expected}, got {} of shape ({})",
            arr.dtype().str()?,
            shape.iter().map(usize::to_string).collect::<Vec<_>>().join(", ")
        )));
    }
    Ok(arr.cast::<PyArrayDyn<T>>()?.clone())
}

/// The values of `arr` in row-major order, whatever its strides.
pub fn row_major<T: Element + Copy>(arr: &Bound<'_, PyArrayDyn<T>>) -> PyResult<Vec<T>> {
    let ro = arr.try_readonly().map_err(|e| PyValueError::new_err(e.to_string()))?;
    Ok(ro.as_array().iter().copied().collect())
}

/// A rigid transform from a float64[4,4] array. A matrix that is a rotation to 1e-9 is kept bit
/// for bit (poses this package returned come back exactly); a less exact one is projected to the
/// nearest rotation, as the dataset readers do.
pub fn pose_from_array(obj: &Bound<'_, PyAny>, what: &str) -> PyResult<Se3> {
    let v = row_major(&checked_array::<f64>(obj, what, &[Some(4), Some(4)])?)?;
    let rows: [f64; 16] = v.try_into().map_err(|_| PyValueError::new_err(format!("{what}: expected 16 values")))?;
    pose_from_values(&rows, what)
}

/// [`pose_from_array`] for 16 row-major values.
pub fn pose_from_values(rows: &[f64; 16], what: &str) -> PyResult<Se3> {
    // The projecting constructor checks finiteness, the bottom row and the rotation tolerance.
    let projected = Se3::from_row_major(rows).map_err(|e| PyValueError::new_err(format!("{what}: {e}")))?;
    let r = nalgebra::Matrix3::from_row_slice(&[
        rows[0], rows[1], rows[2], rows[4], rows[5], rows[6], rows[8], rows[9], rows[10],
    ]);
    Ok(match So3::from_matrix_exact(&r) {
        Ok(rotation) => Se3::new(rotation, projected.translation),
        Err(_) => projected,
    })
}

/// The row-major 16 values of a pose.
fn pose_values(pose: &Se3) -> [f64; 16] {
    let m = pose.to_matrix4();
    std::array::from_fn(|k| m[(k / 4, k % 4)])
}

/// A pose as float64[4,4].
pub fn pose_to_array<'py>(py: Python<'py>, pose: &Se3) -> PyResult<Bound<'py, PyArray2<f64>>> {
    PyArray1::from_vec(py, pose_values(pose).to_vec()).reshape([4, 4])
}

/// Poses as float64[K,4,4].
pub fn poses_to_array<'py>(py: Python<'py>, poses: &[Se3]) -> PyResult<Bound<'py, PyArray3<f64>>> {
    let v: Vec<f64> = poses.iter().flat_map(pose_values).collect();
    PyArray1::from_vec(py, v).reshape([poses.len(), 4, 4])
}

/// Colour rows as uint8[H,W,3].
pub fn rgb_to_array<'py>(py: Python<'py>, rgb: &[[u8; 3]], w: u32, h: u32) -> PyResult<Bound<'py, PyArray3<u8>>> {
    PyArray1::from_vec(py, rgb.as_flattened().to_vec()).reshape([h as usize, w as usize, 3])
}

/// Depth rows as float32[H,W].
pub fn depth_to_array<'py>(py: Python<'py>, depth: &[f32], w: u32, h: u32) -> PyResult<Bound<'py, PyArray2<f32>>> {
    PyArray1::from_slice(py, depth).reshape([h as usize, w as usize])
}

/// A JSON report as Python dicts, lists and scalars.
pub fn json_to_py(py: Python<'_>, v: &serde_json::Value) -> PyResult<Py<PyAny>> {
    use serde_json::Value;
    match v {
        Value::Null => Ok(py.None()),
        Value::Bool(b) => b.into_py_any(py),
        Value::Number(n) => match (n.as_u64(), n.as_i64(), n.as_f64()) {
            (Some(u), _, _) => u.into_py_any(py),
            (None, Some(i), _) => i.into_py_any(py),
            (None, None, Some(f)) => f.into_py_any(py),
            _ => Ok(py.None()),
        },
        Value::String(s) => s.into_py_any(py),
        Value::Array(items) => {
            let list = PyList::empty(py);
            for item in items {
                list.append(json_to_py(py, item)?)?;
            }
            list.into_py_any(py)
        }
        Value::Object(map) => {
            let d = PyDict::new(py);
            for (k, item) in map {
                d.set_item(k, json_to_py(py, item)?)?;
            }
            d.into_py_any(py)
        }
    }
}
