//! A finished run folder read back (docs/formats.md §Run folder): the resolved config, the camera, the
//! keyframe poses and the field checkpoint, so that a run can be re-meshed (`s3slam mesh`,
//! docs/model.md §Meshing) or rendered (`s3slam render`) later at any resolution. Also the meshing step
//! itself, shared by the pipeline's end of run and re-meshing.

use crate::model::SceneQuery;
use crate::{SlamConfig, SlamError};
use s3slam_field::Field;
use s3slam_math::{Aabb, PinholeCamera, Se3, TriMesh, Vec3};
use s3slam_mesh::{DepthLimit, DepthView, ObservedView};
use safetensors::tensor::{Dtype, SafeTensors, TensorView};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use std::sync::Mutex;

/// `run_info.json`: what a run folder needs besides the config to be meshed or rendered again.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RunInfo {
    /// Camera of the sequence (after any reader resize or crop).
    pub camera: PinholeCamera,
    /// Box around what the keyframes observed, where the mesh is extracted; `None` if nothing was.
    pub mesh_bounds: Option<[[f64; 3]; 2]>,
    /// The scene box of the field.
    pub scene_box: [[f64; 3]; 2],
}

fn box_to_array(b: &Aabb) -> [[f64; 3]; 2] {
    [[b.min.x, b.min.y, b.min.z], [b.max.x, b.max.y, b.max.z]]
}

fn array_to_box(a: &[[f64; 3]; 2]) -> Aabb {
    Aabb::new(Vec3::new(a[0][0], a[0][1], a[0][2]), Vec3::new(a[1][0], a[1][1], a[1][2]))
}

/// Writes `run_info.json` into `out_dir`.
pub fn write_run_info(
    out_dir: &Path,
    cam: &PinholeCamera,
    mesh_bounds: Option<&Aabb>,
    scene_box: &Aabb,
) -> Result<(), SlamError> {
    let info = RunInfo { camera: *cam, mesh_bounds: mesh_bounds.map(box_to_array), scene_box: box_to_array(scene_box) };
    let path = out_dir.join("run_info.json");
    let text = serde_json::to_string_pretty(&info).map_err(|e| SlamError::model("run_info.json", e))?;
    std::fs::write(&path, text).map_err(|e| SlamError::os(&path, e))
}

/// The keyframes as the meshing's observed-cell test sees them: frusta, limited by what each
/// keyframe measured plus `depth_margin_m` when its depth limit is known and the margin is ≥ 0.
pub fn observed_views<'a>(
    cam: &PinholeCamera,
    keyframe_poses: &[Se3],
    depth_limits: Option<&[&'a DepthLimit]>,
    depth_margin_m: f64,
) -> Vec<ObservedView<'a>> {
    keyframe_poses
        .iter()
        .enumerate()
        .map(|(k, pose)| ObservedView {
            camera: *cam,
            world_from_cam: *pose,
            depth_limit: depth_limits
                .and_then(|d| d.get(k).copied())
                .filter(|_| depth_margin_m >= 0.0)
                .map(|d| (d, depth_margin_m)),
        })
        .collect()
}

/// What free-space carving of the mesh needs (`mesh.free_space_carving`): the keyframes whose
/// depth minima are known, and the margin.
pub struct Carving<'a> {
    /// The keyframes with recorded depth minima.
    pub views: Vec<DepthView<'a>>,
    /// How far in front of the nearest measured depth a vertex must lie to go, metres (`render.trunc_m`).
    pub margin_m: f64,
    /// Keyframes left out because their depth minima were not recorded.
    pub keyframes_without_minima: usize,
}

/// The carving of `config`, or `None` when it is off or no keyframe depth was saved.
pub fn carving<'a>(
    config: &SlamConfig,
    cam: &PinholeCamera,
    keyframe_poses: &[Se3],
    depth_limits: Option<&[&'a DepthLimit]>,
) -> Option<Carving<'a>> {
    let limits = depth_limits.filter(|_| config.mesh.free_space_carving)?;
    let views: Vec<DepthView<'a>> = keyframe_poses
        .iter()
        .zip(limits)
        .filter(|(_, l)| l.has_min())
        .map(|(pose, l)| DepthView { camera: *cam, world_from_cam: *pose, depth: l })
        .collect();
    let keyframes_without_minima = limits.len() - views.len();
    Some(Carving { views, margin_m: config.render.trunc_m, keyframes_without_minima })
}

/// A mesh and how it was made.
pub struct SceneMesh {
    /// The mesh.
    pub mesh: TriMesh,
    /// Faces free-space carving removed.
    pub carved_faces: usize,
}

/// Marching cubes over `bounds` on the model's SDF, visiting only cells that some keyframe saw
/// (`views`, closer than `depth_max_m`), with vertex colours from the colour decoder; then
/// free-space carving when `carving` is given.
pub fn mesh_scene(
    model: &dyn SceneQuery,
    bounds: &Aabb,
    views: &[ObservedView<'_>],
    voxel_m: f64,
    depth_max_m: f64,
    carving: Option<&Carving<'_>>,
) -> Result<SceneMesh, SlamError> {
    let observed = s3slam_mesh::ObservedGrid::from_views(bounds, voxel_m, views, depth_max_m)
        .map_err(|e| SlamError::model("mesh observed mask", e))?;
    // The closures cannot return errors: keep the first one and report it after extraction.
    let first_error: Mutex<Option<SlamError>> = Mutex::new(None);
    let keep = |r: Result<(), SlamError>| {
        if let (Err(e), Ok(mut slot)) = (r, first_error.lock()) {
            slot.get_or_insert(e);
        }
    };
    let sdf = |pts: &[[f32; 3]], out: &mut [f32]| keep(model.query_sdf_m(pts, out));
    let color = |pts: &[[f32; 3]], out: &mut [[u8; 3]]| {
        let mut rgb = vec![[0.0f32; 3]; pts.len()];
        keep(model.query_rgb(pts, &mut rgb));
        for (o, c) in out.iter_mut().zip(&rgb) {
            *o = c.map(|v| (v.clamp(0.0, 1.0) * 255.0).round() as u8);
        }
    };
    let observed_fn = |p: [f32; 3]| observed.contains(p);
    let mesh_cfg = s3slam_mesh::MeshingConfig { voxel_size_m: voxel_m, ..Default::default() };
    let mesh = s3slam_mesh::extract_mesh(bounds, &mesh_cfg, &sdf, Some(&observed_fn), Some(&color))
        .map_err(|e| SlamError::model("mesh extraction", e))?;
    if let Some(e) = first_error.into_inner().ok().flatten() {
        return Err(e);
    }
    match carving {
        Some(c) => {
            let (mesh, carved_faces) = s3slam_mesh::carve_free_space(&mesh, &c.views, c.margin_m)
                .map_err(|e| SlamError::model("mesh free-space carving", e))?;
            Ok(SceneMesh { mesh, carved_faces })
        }
        None => Ok(SceneMesh { mesh, carved_faces: 0 }),
    }
}

/// A run folder loaded back.
pub struct SavedRun {
    /// The folder.
    pub dir: PathBuf,
    /// The resolved config of the run.
    pub config: SlamConfig,
    /// The camera and boxes.
    pub info: RunInfo,
    /// Keyframe poses (`world_from_cam`), in keyframe order.
    pub keyframe_poses: Vec<Se3>,
    /// Keyframe depth limits (`keyframe_depth.safetensors`), when the run wrote them.
    pub depth_limits: Option<Vec<DepthLimit>>,
    /// The trained field.
    pub field: Field,
}

impl SavedRun {
    /// Reads `config.toml`, `run_info.json`, `keyframes.txt` and `checkpoint` (default
    /// `field.safetensors`) from `dir`.
    pub fn load(dir: &Path, checkpoint: Option<&Path>) -> Result<Self, SlamError> {
        let config_path = dir.join("config.toml");
        let text = std::fs::read_to_string(&config_path).map_err(|e| SlamError::os(&config_path, e))?;
        let config = SlamConfig::from_toml_str(&text, &config_path.display().to_string())?;
        let info_path = dir.join("run_info.json");
        let text = std::fs::read_to_string(&info_path).map_err(|e| SlamError::os(&info_path, e))?;
        let info: RunInfo = serde_json::from_str(&text)
            .map_err(|e| SlamError::Config { source_name: info_path.display().to_string(), msg: e.to_string() })?;
        info.camera
            .validate()
            .map_err(|e| SlamError::Config { source_name: info_path.display().to_string(), msg: e.to_string() })?;
        let keyframe_poses = read_keyframe_poses(&dir.join("keyframes.txt"))?;
        let depth_path = dir.join(KEYFRAME_DEPTH_FILE);
        let depth_limits = if depth_path.exists() { Some(read_depth_limits(&depth_path)?) } else { None };
        if let Some(d) = depth_limits.as_ref().filter(|d| d.len() != keyframe_poses.len()) {
            return Err(SlamError::Config {
                source_name: depth_path.display().to_string(),
                msg: format!("{} depth limits for {} keyframes", d.len(), keyframe_poses.len()),
            });
        }
        let ckpt_path = checkpoint.map_or_else(|| dir.join("field.safetensors"), Path::to_path_buf);
        let ckpt = s3slam_field::load_checkpoint(&ckpt_path, Some(&config.field))
            .map_err(|e| SlamError::model("checkpoint", format!("{}: {e}", ckpt_path.display())))?;
        Ok(Self { dir: dir.to_path_buf(), config, info, keyframe_poses, depth_limits, field: ckpt.field })
    }

    /// The camera of the run.
    pub fn camera(&self) -> PinholeCamera {
        self.info.camera
    }

    /// The box the run meshed (falls back to the field's scene box).
    pub fn mesh_bounds(&self) -> Aabb {
        self.info.mesh_bounds.as_ref().map_or(array_to_box(&self.info.scene_box), array_to_box)
    }
}

/// Reads the poses of `keyframes.txt` (`frame timestamp tx ty tz qx qy qz qw ...`).
pub fn read_keyframe_poses(path: &Path) -> Result<Vec<Se3>, SlamError> {
    let text = std::fs::read_to_string(path).map_err(|e| SlamError::os(path, e))?;
    let mut poses = Vec::new();
    for (k, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let bad = |msg: String| SlamError::Config { source_name: format!("{}:{}", path.display(), k + 1), msg };
        let v: Vec<f64> = line
            .split_whitespace()
            .take(9)
            .map(|t| t.parse::<f64>().map_err(|_| bad(format!("'{t}' is not a number"))))
            .collect::<Result<_, _>>()?;
        if v.len() < 9 {
            return Err(bad(format!("{} values, expected at least 9 (frame timestamp tx ty tz qx qy qz qw)", v.len())));
        }
        let pose = Se3::from_tum([v[2], v[3], v[4]], [v[5], v[6], v[7], v[8]]).map_err(|e| bad(e.to_string()))?;
        poses.push(pose);
    }
    if poses.is_empty() {
        return Err(SlamError::Config { source_name: path.display().to_string(), msg: "no keyframes".into() });
    }
    Ok(poses)
}

/// The run folder's file of keyframe depth limits.
pub const KEYFRAME_DEPTH_FILE: &str = "keyframe_depth.safetensors";

/// Writes the keyframes' depth limits: per keyframe an f32 tensor `[rows, cols]` of block maxima
/// (`kf.N`) and, when recorded, one of block minima (`kf_min.N`).
pub fn write_depth_limits(path: &Path, limits: &[&DepthLimit]) -> Result<(), SlamError> {
    let to_bytes = |v: &[f32]| -> Vec<u8> { v.iter().flat_map(|x| x.to_le_bytes()).collect() };
    let mut named: Vec<(String, [usize; 2], Vec<u8>)> = Vec::new();
    for (k, l) in limits.iter().enumerate() {
        let shape = [l.rows as usize, l.cols as usize];
        named.push((format!("kf.{k:06}"), shape, to_bytes(&l.max_depth_m)));
        if l.has_min() {
            named.push((format!("kf_min.{k:06}"), shape, to_bytes(&l.min_depth_m)));
        }
    }
    let views = named
        .iter()
        .map(|(name, shape, b)| TensorView::new(Dtype::F32, shape.to_vec(), b).map(|v| (name.clone(), v)))
        .collect::<Result<Vec<_>, _>>()
        .map_err(|e| SlamError::model("keyframe depth file", e))?;
    let block = limits.first().map_or(0, |l| l.block_px);
    let meta = std::collections::HashMap::from([
        ("block_px".to_string(), block.to_string()),
        ("count".to_string(), limits.len().to_string()),
    ]);
    let data = s3slam_field::checkpoint::serialize_sorted(views, Some(meta))
        .map_err(|e| SlamError::model("keyframe depth file", e))?;
    std::fs::write(path, data).map_err(|e| SlamError::os(path, e))
}

/// Reads [`write_depth_limits`]' file.
pub fn read_depth_limits(path: &Path) -> Result<Vec<DepthLimit>, SlamError> {
    let bad = |msg: String| SlamError::Config { source_name: path.display().to_string(), msg };
    let bytes = std::fs::read(path).map_err(|e| SlamError::os(path, e))?;
    let (_, header) = SafeTensors::read_metadata(&bytes).map_err(|e| bad(format!("not a safetensors file: {e}")))?;
    let meta = header.metadata().clone().unwrap_or_default();
    let block_px: u32 =
        meta.get("block_px").and_then(|v| v.parse().ok()).ok_or_else(|| bad("metadata block_px missing".into()))?;
    let count: usize =
        meta.get("count").and_then(|v| v.parse().ok()).ok_or_else(|| bad("metadata count missing".into()))?;
    let st = SafeTensors::deserialize(&bytes).map_err(|e| bad(format!("not a safetensors file: {e}")))?;
    let read = |name: &str| -> Result<([usize; 2], Vec<f32>), SlamError> {
        let t = st.tensor(name).map_err(|e| bad(format!("{name}: {e}")))?;
        let shape = t.shape();
        if t.dtype() != Dtype::F32 || shape.len() != 2 || t.data().len() != shape[0] * shape[1] * 4 || block_px == 0 {
            return Err(bad(format!("{name}: expected an f32 [rows, cols] tensor")));
        }
        let values = t.data().chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect();
        Ok(([shape[0], shape[1]], values))
    };
    let names: std::collections::HashSet<String> = st.names().into_iter().map(String::from).collect();
    (0..count)
        .map(|k| {
            let ([rows, cols], max_depth_m) = read(&format!("kf.{k:06}"))?;
            let min_name = format!("kf_min.{k:06}");
            // Files written before the minima existed have none: carving skips those keyframes.
            let min_depth_m = if names.contains(&min_name) {
                let (shape, values) = read(&min_name)?;
                if shape != [rows, cols] {
                    return Err(bad(format!("{min_name}: shape {shape:?}, expected [{rows}, {cols}]")));
                }
                values
            } else {
                Vec::new()
            };
            Ok(DepthLimit { block_px, cols: cols as u32, rows: rows as u32, max_depth_m, min_depth_m })
        })
        .collect()
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    fn limit(seed: f32) -> DepthLimit {
        let depth: Vec<f32> =
            (0..40 * 30).map(|i| if i == 5 { 0.0 } else { 1.0 + seed + (i % 7) as f32 * 0.1 }).collect();
        DepthLimit::from_depth(&depth, 40, 30, 8, 10.0).unwrap()
    }

    fn tmp(name: &str) -> std::path::PathBuf {
        let dir = std::env::temp_dir().join(format!("s3slam-saved-{name}-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        dir.join(KEYFRAME_DEPTH_FILE)
    }

    #[test]
    fn depth_limits_round_trip_with_minima() {
        let (a, b) = (limit(0.0), limit(0.5));
        assert!(a.has_min() && a.min_depth_m[0] == 0.0, "the holed first block has no minimum");
        let path = tmp("minima");
        write_depth_limits(&path, &[&a, &b]).unwrap();
        assert_eq!(read_depth_limits(&path).unwrap(), vec![a, b]);
    }

    #[test]
    fn depth_limits_without_minima_read_back_without_them() {
        // Files from before the minima existed hold only `kf.N`.
        let old = DepthLimit { min_depth_m: Vec::new(), ..limit(0.0) };
        let path = tmp("old");
        write_depth_limits(&path, &[&old]).unwrap();
        let back = read_depth_limits(&path).unwrap();
        assert_eq!(back, vec![old.clone()]);
        // Carving then leaves that keyframe out, and says so.
        let config = SlamConfig::default();
        let cam = PinholeCamera::new(40, 30, 30.0, 30.0, 19.5, 14.5).unwrap();
        let with = limit(0.0);
        let c = carving(&config, &cam, &[Se3::identity(), Se3::identity()], Some(&[&old, &with])).unwrap();
        assert_eq!((c.views.len(), c.keyframes_without_minima), (1, 1));
        assert_eq!(c.margin_m, config.render.trunc_m);
        let mut off = config.clone();
        off.mesh.free_space_carving = false;
        assert!(carving(&off, &cam, &[Se3::identity()], Some(&[&with])).is_none());
        assert!(carving(&config, &cam, &[Se3::identity()], None).is_none());
    }
}
