//! `s3slam._native`: the Python bindings of the s3slam library API (docs/python.md). The
//! pure-Python package `s3slam` wraps these classes and functions; arrays cross as numpy arrays,
//! Rust errors as `s3slam.S3slamError` (or `ValueError` for malformed input), never as panics.

mod arrays;
mod dataset;
mod eval;
mod session;

use pyo3::create_exception;
use pyo3::exceptions::PyRuntimeError;
use pyo3::prelude::*;

create_exception!(
    _native,
    S3slamError,
    PyRuntimeError,
    "An error from the s3slam library; the message is the Rust error's."
);

/// An `S3slamError` carrying `e`'s message and the messages of its sources that it does not
/// already contain.
pub(crate) fn s3slam_err(e: &(dyn std::error::Error + 'static)) -> PyErr {
    let mut msg = e.to_string();
    let mut source = e.source();
    while let Some(s) = source {
        let part = s.to_string();
        if !msg.contains(&part) {
            msg = format!("{msg}: {part}");
        }
        source = s.source();
    }
    S3slamError::new_err(msg)
}

#[pymodule]
fn _native(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add("S3slamError", m.py().get_type::<S3slamError>())?;
    m.add_class::<session::Slam>()?;
    m.add_class::<dataset::DatasetReader>()?;
    m.add_function(wrap_pyfunction!(dataset::open_dataset, m)?)?;
    m.add_function(wrap_pyfunction!(eval::eval_ate_files, m)?)?;
    m.add_function(wrap_pyfunction!(eval::eval_ate_arrays, m)?)?;
    m.add_function(wrap_pyfunction!(eval::read_trajectory, m)?)?;
    m.add_function(wrap_pyfunction!(eval::eval_mesh_files, m)?)?;
    Ok(())
}
