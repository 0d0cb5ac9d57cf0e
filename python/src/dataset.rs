//! `s3slam._native.DatasetReader`: the library's dataset readers (TUM, Replica, ScanNet,
//! 7-Scenes; docs/formats.md), frames as dicts of numpy arrays.

use crate::arrays::{camera_dict, depth_to_array, pose_to_array, rgb_to_array};
use crate::s3slam_err;
use pyo3::exceptions::PyIndexError;
use pyo3::prelude::*;
use pyo3::types::PyDict;
use std::path::PathBuf;

/// A dataset folder opened by the reader its layout shows.
#[pyclass(module = "s3slam._native", frozen)]
pub struct DatasetReader {
    dataset: Box<dyn s3slam::Dataset>,
}

/// Opens the dataset folder `path` (format detected from its layout).
#[pyfunction]
pub fn open_dataset(py: Python<'_>, path: PathBuf) -> PyResult<DatasetReader> {
    let dataset = py.detach(|| s3slam::open_dataset(&path)).map_err(|e| s3slam_err(&e))?;
    Ok(DatasetReader { dataset })
}

#[pymethods]
impl DatasetReader {
    fn __len__(&self) -> usize {
        self.dataset.len()
    }

    /// The reader's name for the sequence (format and folder).
    fn name(&self) -> String {
        self.dataset.name()
    }

    /// The camera of every frame as a dict (w, h, fx, fy, cx, cy).
    fn camera<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        camera_dict(py, &self.dataset.camera())
    }

    /// Frame `index` as {index, timestamp, rgb uint8[H,W,3], depth float32[H,W] metres,
    /// gt_pose float64[4,4] or None}.
    fn frame<'py>(&self, py: Python<'py>, index: usize) -> PyResult<Bound<'py, PyDict>> {
        if index >= self.dataset.len() {
            return Err(PyIndexError::new_err(format!("frame {index} out of range ({} frames)", self.dataset.len())));
        }
        let frame = py.detach(|| self.dataset.frame(index)).map_err(|e| s3slam_err(&e))?;
        let d = PyDict::new(py);
        d.set_item("index", frame.index)?;
        d.set_item("timestamp", frame.timestamp)?;
        d.set_item("rgb", rgb_to_array(py, &frame.rgb, frame.width, frame.height)?)?;
        d.set_item("depth", depth_to_array(py, &frame.depth_m, frame.width, frame.height)?)?;
        d.set_item("gt_pose", frame.world_from_cam_gt.map(|p| pose_to_array(py, &p)).transpose()?)?;
        Ok(d)
    }
}
