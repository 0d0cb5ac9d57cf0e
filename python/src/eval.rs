//! Trajectory (ATE/RPE, paper §6 metrics) and mesh (accuracy, completion, F-score) evaluation
//! through the same library functions as `s3slam eval ate|mesh`, reports as the `--json` dicts.

use crate::arrays::{
    CameraTuple, StampedPoses, camera_from_tuple, checked_array, json_to_py, pose_from_values, poses_to_array,
    row_major,
};
use crate::s3slam_err;
use numpy::{PyArray1, PyUntypedArrayMethods};
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;
use s3slam::eval::mesh_eval::MeshEvalFileOptions;
use s3slam::eval::{CullRule, RpeDelta, TrajectoryEvalOptions};
use s3slam::{Se3, Trajectory};
use s3slam_io::trajectory::{MissingPoses, TrajectoryReadOptions};
use std::path::PathBuf;

/// The options `s3slam eval ate` builds from `--max-diff` and `--rpe-delta`.
fn ate_options(max_diff: f64, rpe_delta: usize) -> PyResult<TrajectoryEvalOptions> {
    if !(max_diff.is_finite() && max_diff > 0.0) {
        return Err(PyValueError::new_err(format!("max_diff must be positive, got {max_diff}")));
    }
    Ok(TrajectoryEvalOptions { max_diff_s: max_diff, rpe_delta: RpeDelta::Frames(rpe_delta), ..Default::default() })
}

/// `s3slam eval ate --gt GT --est EST --json` as a dict.
#[pyfunction]
#[pyo3(signature = (gt, est, max_diff, rpe_delta))]
pub fn eval_ate_files(
    py: Python<'_>,
    gt: PathBuf,
    est: PathBuf,
    max_diff: f64,
    rpe_delta: usize,
) -> PyResult<Py<PyAny>> {
    let opts = ate_options(max_diff, rpe_delta)?;
    let report = py.detach(|| s3slam::eval::eval_ate_files(&gt, &est, &opts)).map_err(|e| s3slam_err(&e))?;
    json_to_py(py, &report.to_json())
}

/// A trajectory from timestamps float64[K] and poses float64[K,4,4].
fn trajectory_from_arrays(timestamps: &Bound<'_, PyAny>, poses: &Bound<'_, PyAny>, what: &str) -> PyResult<Trajectory> {
    let poses = checked_array::<f64>(poses, &format!("{what} poses"), &[None, Some(4), Some(4)])?;
    let k = poses.shape()[0]; // three dimensions, checked
    let ts = row_major(&checked_array::<f64>(timestamps, &format!("{what} timestamps"), &[Some(k)])?)?;
    let values = row_major(&poses)?;
    let mut t = Trajectory::default();
    for (i, (stamp, m)) in ts.into_iter().zip(values.chunks_exact(16)).enumerate() {
        let rows: [f64; 16] = std::array::from_fn(|j| m[j]);
        t.push(stamp, pose_from_values(&rows, &format!("{what} pose {i}"))?);
    }
    Ok(t)
}

/// ATE/RPE of in-memory trajectories, the same dict as [`eval_ate_files`].
#[pyfunction]
#[pyo3(signature = (gt_timestamps, gt_poses, est_timestamps, est_poses, max_diff, rpe_delta))]
pub fn eval_ate_arrays(
    py: Python<'_>,
    gt_timestamps: &Bound<'_, PyAny>,
    gt_poses: &Bound<'_, PyAny>,
    est_timestamps: &Bound<'_, PyAny>,
    est_poses: &Bound<'_, PyAny>,
    max_diff: f64,
    rpe_delta: usize,
) -> PyResult<Py<PyAny>> {
    let opts = ate_options(max_diff, rpe_delta)?;
    let gt = trajectory_from_arrays(gt_timestamps, gt_poses, "gt")?;
    let est = trajectory_from_arrays(est_timestamps, est_poses, "est")?;
    let report = py.detach(|| s3slam::eval::evaluate_trajectories(&gt, &est, &opts)).map_err(|e| s3slam_err(&e))?;
    json_to_py(py, &report.to_json())
}

/// A trajectory file (TUM, or 16/12-float matrix lines at 30 fps, as `eval ate` reads them) as
/// (timestamps float64[K], poses float64[K,4,4]); `skip_missing` drops `-inf` rows (ground truth).
#[pyfunction]
#[pyo3(signature = (path, skip_missing))]
pub fn read_trajectory<'py>(py: Python<'py>, path: PathBuf, skip_missing: bool) -> PyResult<StampedPoses<'py>> {
    let opts = TrajectoryReadOptions {
        format: None,
        fps: TrajectoryEvalOptions::default().matrix_fps,
        missing: if skip_missing { MissingPoses::Skip } else { MissingPoses::Reject },
    };
    let file = py.detach(|| s3slam_io::trajectory::read_trajectory(&path, &opts)).map_err(|e| s3slam_err(&e))?;
    let poses: Vec<Se3> = file.trajectory.poses.iter().map(|p| p.world_from_cam).collect();
    Ok((PyArray1::from_vec(py, file.trajectory.timestamps()), poses_to_array(py, &poses)?))
}

/// `s3slam eval mesh --json` as a dict, with the CLI's defaults and culling rules.
#[pyfunction]
#[pyo3(signature = (gt, rec, samples, seed, culling, cull_traj, camera, depth_views))]
#[allow(clippy::too_many_arguments)] // one per CLI option
pub fn eval_mesh_files(
    py: Python<'_>,
    gt: PathBuf,
    rec: PathBuf,
    samples: usize,
    seed: u64,
    culling: Option<String>,
    cull_traj: Option<PathBuf>,
    camera: CameraTuple,
    depth_views: usize,
) -> PyResult<Py<PyAny>> {
    let culling = match (culling.as_deref(), &cull_traj) {
        (Some(name), _) => CullRule::parse(name).ok_or_else(|| {
            PyValueError::new_err(format!("culling: expected none, frustum or occlusion, got '{name}'"))
        })?,
        (None, Some(_)) => CullRule::Frustum,
        (None, None) => CullRule::None,
    };
    if culling != CullRule::None && cull_traj.is_none() {
        return Err(PyValueError::new_err(format!("culling {} needs cull_traj", culling.as_str())));
    }
    let mut opts = MeshEvalFileOptions {
        n_samples: samples,
        seed,
        culling,
        cull_trajectory: cull_traj,
        camera: Some(camera_from_tuple(camera)?),
        ..MeshEvalFileOptions::default()
    };
    opts.depth.n_views = depth_views;
    let report = py.detach(|| s3slam::eval::eval_mesh_files(&gt, &rec, &opts)).map_err(|e| s3slam_err(&e))?;
    json_to_py(py, &report.to_json())
}
