//! `s3slam._native.Slam`: the step core ([`s3slam::Slam`], paper §5) driven from Python one frame
//! at a time. The GIL is released while a frame is processed, meshed or rendered, so other Python
//! threads (a camera reader) keep running; the state sits behind a mutex taken without the GIL.

use crate::arrays::{
    CameraTuple, MeshArrays, ViewArrays, camera_dict, camera_from_tuple, checked_array, depth_to_array,
    pose_from_array, pose_to_array, poses_to_array, rgb_to_array, row_major,
};
use crate::s3slam_err;
use numpy::{PyArray1, PyArray2, PyArray3, PyArrayDescrMethods, PyArrayMethods, PyUntypedArray, PyUntypedArrayMethods};
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyList, PyTuple};
use s3slam::{Frame, Se3};
use std::path::PathBuf;
use std::sync::Mutex;

/// The library's system and the index the next frame gets.
struct State {
    slam: s3slam::Slam,
    next_index: usize,
}

/// The SLAM system (see `s3slam.Slam` for the documented wrapper).
#[pyclass(module = "s3slam._native", frozen)]
pub struct Slam {
    state: Mutex<State>,
}

impl Slam {
    /// Runs `f` on the state without the GIL (the lock is taken there too, so a thread waiting
    /// for it never holds the GIL that the owner needs to return).
    fn with_state<R: Send>(&self, py: Python<'_>, f: impl FnOnce(&mut State) -> R + Send) -> PyResult<R> {
        py.detach(|| {
            let mut guard = self.state.lock().map_err(|_| {
                crate::S3slamError::new_err("an earlier call on this Slam failed inside the library; make a new one")
            })?;
            Ok(f(&mut guard))
        })
    }

    fn wrap(slam: s3slam::Slam, next_index: usize) -> Self {
        Self { state: Mutex::new(State { slam, next_index }) }
    }
}

/// Depth in metres from a float32[H,W] (metres) or uint16[H,W] (raw units, `depth_scale` per
/// metre, 0 = none) array; NaN becomes 0 (no measurement).
fn depth_from_array(obj: &Bound<'_, PyAny>, h: usize, w: usize, depth_scale: f64) -> PyResult<Vec<f32>> {
    let shape = [Some(h), Some(w)];
    let raw_u16 = obj.cast::<PyUntypedArray>().is_ok_and(|a| a.dtype().is_equiv_to(&numpy::dtype::<u16>(obj.py())));
    if raw_u16 {
        if !(depth_scale.is_finite() && depth_scale > 0.0) {
            return Err(PyValueError::new_err(format!("depth_scale must be positive, got {depth_scale}")));
        }
        let raw = checked_array::<u16>(obj, "depth (uint16)", &shape)?;
        // As the dataset readers decode 16-bit depth PNGs.
        let scale = depth_scale as f32;
        return Ok(row_major(&raw)?.into_iter().map(|d| if d == 0 { 0.0 } else { d as f32 / scale }).collect());
    }
    let depth = checked_array::<f32>(obj, "depth (metres; or uint16 with depth_scale)", &shape)?;
    Ok(row_major(&depth)?.into_iter().map(|d| if d.is_nan() { 0.0 } else { d }).collect())
}

#[pymethods]
impl Slam {
    /// A system: `config` a built-in preset name or TOML file (None: the defaults), then the
    /// `overrides` ("key=value"), for frames of `camera` (w, h, fx, fy, cx, cy).
    #[new]
    #[pyo3(signature = (config, overrides, camera))]
    fn new(py: Python<'_>, config: Option<String>, overrides: Vec<String>, camera: CameraTuple) -> PyResult<Self> {
        let cam = camera_from_tuple(camera)?;
        let slam = py
            .detach(|| {
                let cfg = s3slam::load_config(config.as_deref(), &overrides)?;
                s3slam::Slam::new(cfg, cam)
            })
            .map_err(|e| s3slam_err(&e))?;
        Ok(Self::wrap(slam, 0))
    }

    /// Processes one frame; returns its world_from_cam (all NaN when it was skipped before the
    /// map started) and whether it became a keyframe.
    #[pyo3(signature = (rgb, depth, depth_scale, timestamp, gt_pose))]
    fn step<'py>(
        &self,
        py: Python<'py>,
        rgb: &Bound<'py, PyAny>,
        depth: &Bound<'py, PyAny>,
        depth_scale: f64,
        timestamp: Option<f64>,
        gt_pose: Option<&Bound<'py, PyAny>>,
    ) -> PyResult<(Bound<'py, PyArray2<f64>>, bool)> {
        let cam = self.with_state(py, |s| *s.slam.camera())?;
        let (w, h) = (cam.width as usize, cam.height as usize);
        let rgb_values = row_major(&checked_array::<u8>(rgb, "rgb", &[Some(h), Some(w), Some(3)])?)?;
        let depth_m = depth_from_array(depth, h, w, depth_scale)?;
        let gt = gt_pose.map(|p| pose_from_array(p, "gt_pose")).transpose()?;
        if let Some(t) = timestamp.filter(|t| !t.is_finite()) {
            return Err(PyValueError::new_err(format!("timestamp must be finite, got {t}")));
        }
        let rgb_px: Vec<[u8; 3]> = rgb_values.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect();
        let outcome = self.with_state(py, move |s| {
            let index = s.next_index;
            let frame = Frame {
                index,
                // The readers' clock for formats without one (frame number / 30 fps).
                timestamp: timestamp.unwrap_or(index as f64 / 30.0),
                width: cam.width,
                height: cam.height,
                rgb: rgb_px,
                depth_m,
                world_from_cam_gt: gt,
            };
            let outcome = s.slam.step(&frame)?;
            s.next_index += 1;
            Ok::<_, s3slam::SlamError>(outcome)
        })?;
        let outcome = outcome.map_err(|e| s3slam_err(&e))?;
        let pose = match outcome.world_from_cam {
            Some(p) => pose_to_array(py, &p)?,
            None => PyArray1::from_vec(py, vec![f64::NAN; 16]).reshape([4, 4])?,
        };
        Ok((pose, outcome.keyframe.is_some()))
    }

    /// The newest frame's world_from_cam, or None before the map started.
    fn pose<'py>(&self, py: Python<'py>) -> PyResult<Option<Bound<'py, PyArray2<f64>>>> {
        self.with_state(py, |s| s.slam.pose())?.map(|p| pose_to_array(py, &p)).transpose()
    }

    /// Every processed frame's pose, float64[K,4,4].
    fn trajectory<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyArray3<f64>>> {
        let t = self.with_state(py, |s| s.slam.trajectory())?;
        let poses: Vec<Se3> = t.poses.iter().map(|p| p.world_from_cam).collect();
        poses_to_array(py, &poses)
    }

    /// The timestamps of the trajectory's poses, float64[K].
    fn timestamps<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyArray1<f64>>> {
        let t = self.with_state(py, |s| s.slam.trajectory())?;
        Ok(PyArray1::from_vec(py, t.timestamps()))
    }

    /// The keyframes' current poses: a list of (frame_index, float64[4,4]).
    fn keyframes<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyList>> {
        let kfs = self.with_state(py, |s| s.slam.keyframes())?;
        let items = kfs
            .iter()
            .map(|k| {
                PyTuple::new(
                    py,
                    [k.frame_index.into_pyobject(py)?.into_any(), pose_to_array(py, &k.world_from_cam)?.into_any()],
                )
            })
            .collect::<PyResult<Vec<_>>>()?;
        PyList::new(py, items)
    }

    /// The mesh at `voxel_m` (None: the config's mesh.voxel_m): vertices float32[N,3],
    /// faces int32[M,3], colours uint8[N,3].
    #[pyo3(signature = (voxel_m=None))]
    fn mesh<'py>(&self, py: Python<'py>, voxel_m: Option<f64>) -> PyResult<MeshArrays<'py>> {
        if let Some(v) = voxel_m.filter(|v| !(v.is_finite() && *v > 0.0)) {
            return Err(PyValueError::new_err(format!("voxel_m must be positive, got {v}")));
        }
        let mesh = self
            .with_state(py, |s| s.slam.mesh(voxel_m.unwrap_or(s.slam.config().mesh.voxel_m)))?
            .map_err(|e| s3slam_err(&e))?;
        let faces: Vec<i32> = mesh.faces.as_flattened().iter().map(|&i| i as i32).collect();
        if mesh.positions.len() > i32::MAX as usize {
            return Err(crate::S3slamError::new_err("mesh has more vertices than int32 indices can address"));
        }
        Ok((
            PyArray1::from_vec(py, mesh.positions.as_flattened().to_vec()).reshape([mesh.positions.len(), 3])?,
            PyArray1::from_vec(py, faces).reshape([mesh.faces.len(), 3])?,
            PyArray1::from_vec(py, mesh.colors.as_flattened().to_vec()).reshape([mesh.colors.len(), 3])?,
        ))
    }

    /// Colour uint8[H,W,3] and depth float32[H,W] (metres, 0 where nothing was hit) rendered at
    /// `pose` (world_from_cam) through `camera` (None: the tracking camera).
    #[pyo3(signature = (pose, camera=None))]
    fn render<'py>(
        &self,
        py: Python<'py>,
        pose: &Bound<'py, PyAny>,
        camera: Option<CameraTuple>,
    ) -> PyResult<ViewArrays<'py>> {
        let world_from_cam = pose_from_array(pose, "pose")?;
        let cam = camera.map(camera_from_tuple).transpose()?;
        let view = self
            .with_state(py, move |s| {
                let cam = cam.unwrap_or(*s.slam.camera());
                s.slam.render(&world_from_cam, &cam)
            })?
            .map_err(|e| s3slam_err(&e))?
            .ok_or_else(|| crate::S3slamError::new_err("render: no frame has started the map yet"))?;
        Ok((
            rgb_to_array(py, &view.rgb8(), view.width, view.height)?,
            depth_to_array(py, &view.depth_m, view.width, view.height)?,
        ))
    }

    /// The camera as a dict (w, h, fx, fy, cx, cy).
    fn camera<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let cam = self.with_state(py, |s| *s.slam.camera())?;
        camera_dict(py, &cam)
    }

    /// The resolved configuration as TOML (what a run writes to config.toml).
    fn config_toml(&self, py: Python<'_>) -> PyResult<String> {
        self.with_state(py, |s| s.slam.config().to_toml_string())?.map_err(|e| s3slam_err(&e))
    }

    /// The index the next frame gets.
    fn next_index(&self, py: Python<'_>) -> PyResult<usize> {
        self.with_state(py, |s| s.next_index)
    }

    /// The final refinement (docs/model.md §Final refinement), as `s3slam run` does it at the end: one
    /// dict per refined submap (`submap`, `frames`, `rays`, `iters`, `first_loss`, `last_loss`,
    /// `skipped_iterations`, `time_s`). A second call refines nothing and returns an empty list.
    fn refine_map<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyList>> {
        let records = self.with_state(py, |s| s.slam.refine_map())?.map_err(|e| s3slam_err(&e))?;
        let items = records
            .iter()
            .map(|r| {
                let d = PyDict::new(py);
                d.set_item("submap", r.submap)?;
                d.set_item("frames", r.frames)?;
                d.set_item("rays", r.rays)?;
                d.set_item("iters", r.iters)?;
                d.set_item("first_loss", r.first_loss)?;
                d.set_item("last_loss", r.last_loss)?;
                d.set_item("skipped_iterations", r.skipped_iterations)?;
                d.set_item("time_s", r.time_s)?;
                Ok(d)
            })
            .collect::<PyResult<Vec<_>>>()?;
        PyList::new(py, items)
    }

    /// Writes everything needed to continue to the folder `dir`.
    fn save(&self, py: Python<'_>, dir: PathBuf) -> PyResult<()> {
        self.with_state(py, |s| s.slam.save(&dir))?.map_err(|e| s3slam_err(&e))
    }

    /// A system continuing from a folder written by `save`.
    #[staticmethod]
    fn resume(py: Python<'_>, dir: PathBuf) -> PyResult<Self> {
        let slam = py.detach(|| s3slam::Slam::resume(&dir)).map_err(|e| s3slam_err(&e))?;
        let next = slam.next_frame_index();
        Ok(Self::wrap(slam, next))
    }
}
