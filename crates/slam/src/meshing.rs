//! Meshing a scene model (docs/model.md §Meshing): marching cubes on the SDF over the cells some
//! keyframe saw, vertex colours from the colour decoder, then free-space carving. One step for the
//! end of a run, for re-meshing a saved run (`s3slam mesh`) and for live viewers.

use crate::model::SceneQuery;
use crate::{SlamConfig, SlamError};
use s3slam_math::{Aabb, PinholeCamera, Se3, TriMesh};
use s3slam_mesh::{DepthLimit, DepthView, ObservedView};
use std::sync::Mutex;

/// Meshes `model` over `bounds` at `voxel_m` the way `config` says: only in cells that some
/// keyframe (`keyframe_poses`, with their `depth_limits` when known) saw, then carved by what
/// their depth saw through. The step behind a run's `mesh.ply`, `s3slam mesh` and live meshes.
pub fn mesh_keyframes(
    model: &dyn SceneQuery,
    config: &SlamConfig,
    cam: &PinholeCamera,
    keyframe_poses: &[Se3],
    depth_limits: Option<&[&DepthLimit]>,
    bounds: &Aabb,
    voxel_m: f64,
) -> Result<SceneMesh, SlamError> {
    let views = observed_views(cam, keyframe_poses, depth_limits, config.mesh.depth_margin_m);
    let carving = carving(config, cam, keyframe_poses, depth_limits);
    mesh_scene(model, bounds, &views, voxel_m, config.render.depth_max_m, carving.as_ref())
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
    /// Keyframes free-space carving left out because their depth minima were not recorded (runs
    /// saved by older versions).
    pub keyframes_without_minima: usize,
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
            Ok(SceneMesh { mesh, carved_faces, keyframes_without_minima: c.keyframes_without_minima })
        }
        None => Ok(SceneMesh { mesh, carved_faces: 0, keyframes_without_minima: 0 }),
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    use crate::test_support::depth_limit as limit;

    #[test]
    fn carving_leaves_out_keyframes_without_depth_minima_and_says_so() {
        // Keyframes of runs from before the minima existed have none.
        let old = DepthLimit { min_depth_m: Vec::new(), ..limit(0.0) };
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
