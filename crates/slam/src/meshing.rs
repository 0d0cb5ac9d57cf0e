//! Meshing a scene model (docs/model.md §Meshing): marching cubes on the SDF over the cells some
//! keyframe saw or some mapped frame measured a surface near, vertex colours from the colour decoder,
//! then free-space and back-face carving. One step for the
//! end of a run, for re-meshing a saved run (`s3slam mesh`) and for live viewers. With several
//! submaps, each is meshed on its own and the meshes are merged without doubled surfaces
//! (docs/model.md §Submaps).

use crate::model::SceneQuery;
use crate::surface_voxels::SurfaceVoxels;
use crate::{SlamConfig, SlamError};
use s3slam_math::{Aabb, PinholeCamera, Se3, TriMesh, Vec3};
use s3slam_mesh::{DepthLimit, DepthView, FacingView, ObservedView};
use std::sync::Mutex;

/// Meshes `model` over `bounds` at `voxel_m` the way `config` says: in the cells that some keyframe
/// (`keyframe_poses`, with their `depth_limits` when known) saw or that lie near a surface some mapped
/// frame measured (`surface`, when recorded), or with `mesh.measured_surfaces_only` only in the
/// latter; then carved by what the keyframes' depth saw through. The step behind a run's `mesh.ply`,
/// `s3slam mesh` and live meshes.
#[allow(clippy::too_many_arguments)]
pub fn mesh_keyframes(
    model: &dyn SceneQuery,
    config: &SlamConfig,
    cam: &PinholeCamera,
    keyframe_poses: &[Se3],
    depth_limits: Option<&[&DepthLimit]>,
    surface: Option<&SurfaceVoxels>,
    bounds: &Aabb,
    voxel_m: f64,
) -> Result<SceneMesh, SlamError> {
    let views = observed_views(cam, keyframe_poses, depth_limits, config.mesh.depth_margin_m);
    let carving = carving(config, cam, keyframe_poses, depth_limits);
    let observed = Observed {
        views: &views,
        depth_max_m: config.render.depth_max_m,
        surface,
        measured_only: config.mesh.measured_surfaces_only,
    };
    let mut scene = mesh_scene(model, bounds, &observed, voxel_m, carving.as_ref())?;
    if config.mesh.back_face_carving {
        let cameras: Vec<(PinholeCamera, Se3)> = keyframe_poses.iter().map(|p| (*cam, *p)).collect();
        let (mesh, removed) = s3slam_mesh::carve_back_faces(&scene.mesh, &cameras, config.render.depth_max_m)
            .map_err(|e| SlamError::model("mesh back-face carving", e))?;
        scene.mesh = mesh;
        scene.back_faces = removed;
    }
    Ok(scene)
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
#[derive(Default)]
pub struct SceneMesh {
    /// The mesh.
    pub mesh: TriMesh,
    /// Faces free-space carving removed.
    pub carved_faces: usize,
    /// Faces back-face carving removed (`mesh.back_face_carving`).
    pub back_faces: usize,
    /// Faces with a vertex in space the frames saw through and away from every surface mark, removed
    /// (`mesh.free_voxel_m`).
    pub seen_free_faces: usize,
    /// Faces in connected components smaller than `mesh.min_component_area_m2`, removed.
    pub small_component_faces: usize,
    /// Keyframes free-space carving left out because their depth minima were not recorded (runs
    /// saved by older versions).
    pub keyframes_without_minima: usize,
}

/// One submap as [`mesh_submaps`] sees it.
pub struct MeshPart<'a> {
    /// Its field, queried in the frame it was mapped in.
    pub model: &'a dyn SceneQuery,
    /// Where to mesh it, in that frame; `None` when its keyframes observed nothing.
    pub bounds: Option<Aabb>,
    /// Its keyframes, a range of the keyframe list.
    pub keyframes: std::ops::Range<usize>,
    /// `world_from_mapped`, once loop closure has moved it.
    pub correction: Option<Se3>,
    /// Where its frames measured surfaces (`None` when not recorded); with `mesh.measured_surfaces_only`
    /// only cells near them are meshed.
    pub surface: Option<&'a SurfaceVoxels>,
}

impl MeshPart<'_> {
    /// Its mesh bounds in the world frame.
    pub fn world_bounds(&self) -> Option<Aabb> {
        self.bounds.map(|b| self.correction.map_or(b, |c| crate::submaps::moved_box(&b, &c)))
    }
}

/// The mesh of a map made of submap `parts` (docs/model.md §Submaps) whose keyframes have the world
/// poses `keyframe_poses` and, when known, `depth_limits`: each part is meshed in the frame it was
/// mapped in by [`mesh_keyframes`] over its own keyframes, moved by its correction and merged by
/// [`SubmapMeshMerge`]. A single part's mesh is returned as it is. The step behind a run's `mesh.ply`
/// and `s3slam mesh`, so a saved run re-meshes as the run meshed.
pub fn mesh_submaps(
    parts: &[MeshPart<'_>],
    config: &SlamConfig,
    cam: &PinholeCamera,
    keyframe_poses: &[Se3],
    depth_limits: Option<&[&DepthLimit]>,
    voxel_m: f64,
) -> Result<SceneMesh, SlamError> {
    if let Some(p) = parts.iter().find(|p| p.keyframes.end > keyframe_poses.len() || p.keyframes.is_empty()) {
        return Err(SlamError::model(
            "submap meshing",
            format!("a submap's keyframes {:?} do not lie in the {} keyframes", p.keyframes, keyframe_poses.len()),
        ));
    }
    let world_bounds: Vec<Option<Aabb>> = parts.iter().map(MeshPart::world_bounds).collect();
    let owners: Vec<MeshOwner> = parts
        .iter()
        .enumerate()
        .flat_map(|(i, p)| {
            keyframe_poses[p.keyframes.clone()].iter().map(move |&pose| MeshOwner { world_from_cam: pose, submap: i })
        })
        .collect();
    let mut merge = SubmapMeshMerge::new(&world_bounds, &owners, cam, config.render.depth_max_m)?;
    let marks: Vec<(Option<&SurfaceVoxels>, Option<Se3>)> = parts.iter().map(|p| (p.surface, p.correction)).collect();
    let world_marks = WorldMarks::new(&marks);
    for (i, p) in parts.iter().enumerate() {
        let Some(bounds) = &p.bounds else { continue };
        let mapped_from_world = p.correction.map(|c| c.inverse());
        let poses: Vec<Se3> =
            keyframe_poses[p.keyframes.clone()].iter().map(|k| mapped_from_world.map_or(*k, |m| m * *k)).collect();
        let limits = depth_limits.map(|d| &d[p.keyframes.clone()]);
        // A surface one submap's frames measured may be meshed from another submap's field (the merge
        // picks each face's owner by the keyframes that see its front), so each part is judged
        // against every submap's marks, moved into its own mapped frame; an unmoved submap's frame is
        // the world's, whose union is built once.
        let moved_union;
        let surface = match (parts.len() > 1, p.surface, p.correction) {
            (true, Some(_), None) => world_marks.get(),
            (true, Some(_), Some(_)) => {
                moved_union = surface_marks_in_frame_of(&marks, i);
                Some(&moved_union)
            }
            _ => p.surface,
        };
        let mut part = mesh_keyframes(p.model, config, cam, &poses, limits, surface, bounds, voxel_m)?;
        if let Some(c) = p.correction {
            for q in &mut part.mesh.positions {
                let m = c.transform_point(&Vec3::new(q[0] as f64, q[1] as f64, q[2] as f64));
                *q = [m.x as f32, m.y as f32, m.z as f32];
            }
        }
        // One submap: its mesh as it is.
        if parts.len() == 1 {
            return Ok(finished(part, config, &world_marks));
        }
        merge.add(i, part);
    }
    Ok(finished(merge.finish(), config, &world_marks))
}

/// The last steps on the final mesh (in the world frame), after both carvings and the merge:
/// [`without_seen_free_faces`] (unless `mesh.free_voxel_m = 0`), then [`without_small_components`].
fn finished(scene: SceneMesh, config: &SlamConfig, world_marks: &WorldMarks<'_>) -> SceneMesh {
    let scene = if config.mesh.free_voxel_m > 0.0 { without_seen_free_faces(scene, world_marks) } else { scene };
    without_small_components(scene, config, world_marks)
}

/// `scene` (in the world frame) without the faces that have a vertex in a free-space voxel of some
/// submap and near no surface mark (docs/model.md §Meshing, step 7): the sheets the field grew in space
/// its mapped frames saw through, which keyframe free-space carving misses because no keyframe's
/// depth lies behind them. A vertex near a surface mark stays whatever the free space says, so a
/// measured surface is never carved by a noisy or grazing ray. Nothing without free-space voxels.
fn without_seen_free_faces(mut scene: SceneMesh, world_marks: &WorldMarks<'_>) -> SceneMesh {
    if let Some(marks) = world_marks.get().filter(|m| m.free_len() > 0) {
        scene.seen_free_faces = s3slam_mesh::drop_faces_at(&mut scene.mesh, |p| marks.seen_free(p) && !marks.near(p));
    }
    scene
}

/// Every submap's surface marks in the world frame, built when first asked; a single unmoved
/// submap's are its own, and without marks there are none.
struct WorldMarks<'a> {
    marks: &'a [(Option<&'a SurfaceVoxels>, Option<Se3>)],
    union: std::cell::OnceCell<SurfaceVoxels>,
}

impl<'a> WorldMarks<'a> {
    fn new(marks: &'a [(Option<&'a SurfaceVoxels>, Option<Se3>)]) -> Self {
        Self { marks, union: std::cell::OnceCell::new() }
    }

    fn get(&self) -> Option<&SurfaceVoxels> {
        match self.marks {
            [(set, None)] => *set,
            marks if marks.iter().all(|m| m.0.is_none()) => None,
            marks => Some(self.union.get_or_init(|| surface_marks_in(marks, None, None, true))),
        }
    }
}

/// `scene` (in the world frame) without its connected components under `mesh.min_component_area_m2`
/// that lie away from every surface mark. Judged on the final mesh, after the carvings and the
/// merge: a part's piece whose rest another submap owns would otherwise go, leaving a hole.
fn without_small_components(mut scene: SceneMesh, config: &SlamConfig, world_marks: &WorldMarks<'_>) -> SceneMesh {
    let min_area_m2 = config.mesh.min_component_area_m2;
    if min_area_m2 > 0.0 {
        let marks = world_marks.get();
        let near = |p: [f32; 3]| marks.is_some_and(|m| m.near(p));
        let anchored: Option<&dyn Fn([f32; 3]) -> bool> = marks.is_some().then_some(&near);
        scene.small_component_faces = s3slam_mesh::drop_small_components(&mut scene.mesh, min_area_m2, anchored);
    }
    scene
}

/// Every submap's surface marks (`(marks, world_from_mapped)` per submap, `None` where it has none or
/// was not moved) in the mapped frame of submap `i`: `mapped_i_from_world · world_from_mapped_j`.
fn surface_marks_in_frame_of(marks: &[(Option<&SurfaceVoxels>, Option<Se3>)], i: usize) -> SurfaceVoxels {
    surface_marks_in(marks, marks[i].1.map(|c| c.inverse()), Some(i), false)
}

/// Every submap's surface marks, and with `free_space` their free space, in the frame
/// `target_from_world` leads to (`None`: the world's); those of submap `own`, when given, are taken to
/// be in that frame already.
fn surface_marks_in(
    marks: &[(Option<&SurfaceVoxels>, Option<Se3>)],
    target_from_world: Option<Se3>,
    own: Option<usize>,
    free_space: bool,
) -> SurfaceVoxels {
    // Every set has the run's `mesh.surface_voxel_m`; a submap without marks takes the others'.
    let voxel_m = own
        .and_then(|i| marks[i].0)
        .or_else(|| marks.iter().find_map(|m| m.0))
        .map_or_else(|| crate::config::MeshConfig::default().surface_voxel_m, SurfaceVoxels::voxel_m);
    let mut union = SurfaceVoxels::new(voxel_m);
    for (j, &(set, world_from_mapped_j)) in marks.iter().enumerate() {
        let Some(set) = set else { continue };
        // Its own marks, and those of submaps in the same frame, are copied as they are.
        let moved = match (target_from_world, world_from_mapped_j) {
            (None, None) => None,
            _ if Some(j) == own => None,
            (a, b) => Some(a.unwrap_or_else(Se3::identity) * b.unwrap_or_else(Se3::identity)),
        };
        union.mark_moved(set, moved.as_ref(), free_space);
    }
    union
}

/// The mesh of a saved run at `voxel_m`, every submap meshed and merged as the run did
/// ([`mesh_submaps`]); `s3slam mesh`.
pub fn mesh_saved_run(run: crate::SavedRun, voxel_m: f64) -> Result<SceneMesh, SlamError> {
    let crate::SavedRun { config, info, keyframe_poses, depth_limits, submaps, .. } = run;
    let mut models = Vec::with_capacity(submaps.len());
    let mut layout = Vec::with_capacity(submaps.len());
    for s in submaps {
        models.push(crate::NeuralModel::frozen(s.field, config.render, config.seed)?);
        layout.push((s.mesh_bounds, s.keyframes, s.world_from_mapped, s.surface));
    }
    let parts: Vec<MeshPart<'_>> = models
        .iter()
        .zip(&layout)
        .map(|(model, (bounds, keyframes, correction, surface))| MeshPart {
            model,
            bounds: *bounds,
            keyframes: keyframes.clone(),
            correction: *correction,
            surface: surface.as_ref(),
        })
        .collect();
    let limits: Option<Vec<&DepthLimit>> = depth_limits.as_ref().map(|d| d.iter().collect());
    mesh_submaps(&parts, &config, &info.camera, &keyframe_poses, limits.as_deref(), voxel_m)
}

/// A keyframe as the submap merge sees it: its pose and its submap.
#[derive(Clone, Copy, Debug)]
pub struct MeshOwner {
    /// The keyframe's pose, in the world frame.
    pub world_from_cam: Se3,
    /// Its submap.
    pub submap: usize,
}

/// One mesh from the submaps' meshes, added one at a time (so that only the merged mesh and one
/// submap's are held at once), each meshed over its `bounds`. A face stays in the mesh of one submap
/// among those whose bounds hold its centroid: the one owning the nearest keyframe that has the
/// centroid in view (in front of `camera`, closer than `depth_max_m`, inside the image) and sees the
/// face's front; when no keyframe does, the one owning the nearest keyframe. So where two submaps
/// meshed the same surface one copy is kept, a surface only one of them covers stays, and a
/// submap whose keyframes stood behind a wall does not take that wall's far side from the submap
/// that saw it.
pub struct SubmapMeshMerge<'a> {
    bounds: &'a [Option<Aabb>],
    /// Each keyframe's view and submap.
    owners: Vec<(FacingView, usize)>,
    merged: SceneMesh,
}

impl<'a> SubmapMeshMerge<'a> {
    /// An empty merge for submaps meshed over `bounds`, with keyframe `owners` seen through `camera`;
    /// an error for a keyframe pose that is not finite.
    pub fn new(
        bounds: &'a [Option<Aabb>],
        owners: &[MeshOwner],
        camera: &PinholeCamera,
        depth_max_m: f64,
    ) -> Result<Self, SlamError> {
        let owners = owners
            .iter()
            .enumerate()
            .map(|(i, o)| Ok((FacingView::new(i, camera, &o.world_from_cam, depth_max_m)?, o.submap)))
            .collect::<Result<_, s3slam_mesh::MeshError>>()
            .map_err(|e| SlamError::model("submap mesh merge", e))?;
        Ok(Self { bounds, owners, merged: SceneMesh::default() })
    }

    /// The submap owning a face with centroid `p` and normal `normal`, if any submap's bounds hold it.
    fn owner_of(&self, p: &Vec3, normal: &Vec3) -> Option<usize> {
        let covers = |s: usize| self.bounds.get(s).copied().flatten().is_some_and(|b| b.contains(p));
        let distance = |v: &FacingView| (v.centre() - p).norm_squared();
        let nearest = |it: &mut dyn Iterator<Item = &(FacingView, usize)>| {
            it.min_by(|a, b| distance(&a.0).total_cmp(&distance(&b.0))).map(|o| o.1)
        };
        let mut candidates = self.owners.iter().filter(|o| covers(o.1));
        nearest(&mut candidates.clone().filter(|o| o.0.sees_front(p, normal) == Some(true)))
            .or_else(|| nearest(&mut candidates))
    }

    /// Adds submap `s`'s mesh: the faces it owns, with only the vertices they use.
    pub fn add(&mut self, s: usize, part: SceneMesh) {
        self.merged.carved_faces += part.carved_faces;
        self.merged.back_faces += part.back_faces;
        self.merged.keyframes_without_minima += part.keyframes_without_minima;
        let mesh = part.mesh;
        use rayon::prelude::*;
        let owned: Vec<bool> = mesh
            .faces
            .par_iter()
            .map(|f| {
                let [a, b, c] = f.map(|i| mesh.vertex(i as usize));
                self.owner_of(&((a + b + c) / 3.0), &(b - a).cross(&(c - a))).is_none_or(|o| o == s)
            })
            .collect();
        let kept: Vec<[u32; 3]> = mesh.faces.iter().zip(&owned).filter(|(_, own)| **own).map(|(f, _)| *f).collect();
        let mut index = vec![u32::MAX; mesh.positions.len()];
        let mut part_mesh = TriMesh::default();
        for f in &kept {
            let mut g = [0u32; 3];
            for (j, &v) in f.iter().enumerate() {
                if index[v as usize] == u32::MAX {
                    index[v as usize] = part_mesh.positions.len() as u32;
                    part_mesh.positions.push(mesh.positions[v as usize]);
                    if !mesh.colors.is_empty() {
                        part_mesh.colors.push(mesh.colors[v as usize]);
                    }
                }
                g[j] = index[v as usize];
            }
            part_mesh.faces.push(g);
        }
        self.merged.mesh.append(&part_mesh);
    }

    /// The merged mesh.
    pub fn finish(self) -> SceneMesh {
        self.merged
    }
}

/// Which cells marching cubes visits: those some keyframe saw (`views`, closer than `depth_max_m`)
/// or, when `surface` is given, within one of its voxels of a surface some mapped frame measured;
/// with `measured_only`, only the latter. The keyframes alone miss what the frames between them saw
/// (the floor scene keeps 55 keyframes of 2 000 frames).
pub struct Observed<'a> {
    /// The keyframes' views.
    pub views: &'a [ObservedView<'a>],
    /// Depth limit of the views, metres.
    pub depth_max_m: f64,
    /// The surface voxels, in the model's frame.
    pub surface: Option<&'a SurfaceVoxels>,
    /// Visit only cells near `surface` (`mesh.measured_surfaces_only`); without it, the keyframes' cells.
    pub measured_only: bool,
}

impl Observed<'_> {
    /// Whether the rule asks the keyframes' cells at all (not with `measured_only` and marks).
    fn uses_keyframe_cells(&self) -> bool {
        !(self.measured_only && self.surface.is_some())
    }

    /// Whether the cell with centre `p` (model frame) is visited, `seen` being the keyframes' cells
    /// (built only when [`Self::uses_keyframe_cells`]).
    fn visits(&self, seen: Option<&s3slam_mesh::ObservedGrid>, p: [f32; 3]) -> bool {
        let keyframes_saw = || seen.is_some_and(|g| g.contains(p));
        match self.surface {
            Some(s) if self.measured_only => s.near(p),
            Some(s) => keyframes_saw() || s.near(p),
            None => keyframes_saw(),
        }
    }
}

/// Marching cubes over `bounds` on the model's SDF, visiting only the `observed` cells, with vertex
/// colours from the colour decoder; then free-space carving when `carving` is given.
pub fn mesh_scene(
    model: &dyn SceneQuery,
    bounds: &Aabb,
    observed: &Observed<'_>,
    voxel_m: f64,
    carving: Option<&Carving<'_>>,
) -> Result<SceneMesh, SlamError> {
    // The keyframes' cells, a bitmap over the whole box: not built when the rule does not ask it.
    let seen = observed
        .uses_keyframe_cells()
        .then(|| s3slam_mesh::ObservedGrid::from_views(bounds, voxel_m, observed.views, observed.depth_max_m))
        .transpose()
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
    let observed_fn = |p: [f32; 3]| observed.visits(seen.as_ref(), p);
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
            Ok(SceneMesh {
                mesh,
                carved_faces,
                keyframes_without_minima: c.keyframes_without_minima,
                ..SceneMesh::default()
            })
        }
        None => Ok(SceneMesh { mesh, ..Default::default() }),
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    use crate::test_support::depth_limit as limit;

    #[test]
    fn each_submap_is_judged_against_every_submaps_marks_in_its_own_frame() {
        let f = |p: Vec3| [p.x as f32, p.y as f32, p.z as f32];
        // Submap 0 measured a point at world x = 2.02 (not moved); submap 1 was moved by 1 m along x
        // (world_from_mapped) and measured its own point at mapped x = 0.52; submap 2 has no marks.
        let (mut a, mut b) = (SurfaceVoxels::new(0.05), SurfaceVoxels::new(0.05));
        let (pa, pb) = (Vec3::new(2.02, 0.31, 1.17), Vec3::new(0.52, -0.4, 0.9));
        a.mark(&pa);
        b.mark(&pb);
        let shift = Se3::new(s3slam_math::So3::exp(&Vec3::new(0.0, 0.0, 0.3)), Vec3::new(1.0, 0.0, 0.0));
        let marks = [(Some(&a), None), (Some(&b), Some(shift)), (None, None)];
        let in1 = surface_marks_in_frame_of(&marks, 1);
        // Its own marks as they are; submap 0's point where it lies in submap 1's mapped frame.
        assert!(in1.near(f(pb)));
        assert!(in1.near(f(shift.inverse().transform_point(&pa))));
        assert!(!in1.near(f(pa)), "submap 0's mark must be moved, not copied");
        assert_eq!(in1.len(), 2);
        let in0 = surface_marks_in_frame_of(&marks, 0);
        assert!(in0.near(f(pa)) && in0.near(f(shift.transform_point(&pb))) && !in0.near(f(pb)));
        // A submap without marks of its own still sees the others'.
        assert_eq!(surface_marks_in_frame_of(&marks, 2).len(), 2);
    }

    #[test]
    fn small_pieces_go_unless_near_some_submaps_marks_in_the_world_frame() {
        // A 2 m² wall and two specks of 0.005 m² at y = 3, at world x = 0 and x = 5.
        let scene = || {
            let mut scene = wall(8, [1; 3]);
            for x in [0.0f32, 5.0] {
                let b = scene.mesh.positions.len() as u32;
                scene.mesh.positions.extend([[x, 3.0, 0.5], [x + 0.1, 3.0, 0.5], [x, 3.0, 0.6]]);
                scene.mesh.colors.extend([[1; 3]; 3]);
                scene.mesh.faces.push([b, b + 1, b + 2]);
            }
            scene
        };
        let wall_faces = wall(8, [1; 3]).mesh.faces.len();
        // Submap 0 measured the wall; submap 1, moved 1 m along x, measured a point at mapped x = 4.02,
        // which lies by the second speck in the world frame.
        let (mut a, mut b) = (SurfaceVoxels::new(0.05), SurfaceVoxels::new(0.05));
        a.mark(&Vec3::new(1.0, 1.0, 0.5));
        b.mark(&Vec3::new(4.02, 3.0, 0.52));
        let shift = Se3::new(s3slam_math::So3::identity(), Vec3::new(1.0, 0.0, 0.0));
        let config = SlamConfig::default();
        assert_eq!(config.mesh.min_component_area_m2, 0.1);
        let out =
            without_small_components(scene(), &config, &WorldMarks::new(&[(Some(&a), None), (Some(&b), Some(shift))]));
        assert_eq!(out.small_component_faces, 1);
        assert_eq!(out.mesh.faces.len(), wall_faces + 1);
        assert!(
            out.mesh.positions.iter().any(|p| p[0] == 5.0)
                && !out.mesh.positions.iter().any(|p| p[1] == 3.0 && p[0] < 1.0)
        );
        // Unmoved, submap 1's mark lies 1 m from the speck, which goes too.
        let out = without_small_components(scene(), &config, &WorldMarks::new(&[(Some(&a), None), (Some(&b), None)]));
        assert_eq!(out.small_component_faces, 2);
        // Without marks every small piece goes; with no limit none does.
        assert_eq!(
            without_small_components(scene(), &config, &WorldMarks::new(&[(None, None)])).small_component_faces,
            2
        );
        let mut keep_all = config.clone();
        keep_all.mesh.min_component_area_m2 = 0.0;
        let out = without_small_components(scene(), &keep_all, &WorldMarks::new(&[(Some(&a), None)]));
        assert_eq!((out.small_component_faces, out.mesh.faces.len()), (0, wall_faces + 2));
    }

    #[test]
    fn faces_in_seen_through_space_go_unless_near_a_measured_surface() {
        // A frame looking along +z at a wall 3 m away marks the wall and the space in front of it.
        let cam = PinholeCamera::new(320, 240, 262.5, 262.5, 159.5, 119.5).unwrap();
        let depth = vec![3.0f32; 320 * 240];
        let config = SlamConfig::default();
        let marked = |extra: Option<Vec3>| {
            let mut m = config.mesh.new_surface_voxels().unwrap();
            m.mark_frame(&depth, 320, &cam, &Se3::identity(), 10.0);
            m.mark_free_space(&depth, 320, &cam, &Se3::identity(), 10.0, config.render.trunc_m);
            if let Some(p) = extra {
                m.mark(&p);
            }
            m
        };
        // One small face at each place: on the wall, in the free space, in the free space by a measured
        // point, beside the view, behind the wall, and in the free space of a second submap moved 5 m
        // along x.
        let places =
            [[0.0f32, 0.0, 3.0], [0.1, 0.1, 1.5], [0.0, 0.0, 2.0], [10.0, 0.0, 1.5], [0.0, 0.0, 3.5], [5.1, 0.1, 1.5]];
        let scene = || {
            let mut scene = SceneMesh::default();
            for p in places {
                let b = scene.mesh.positions.len() as u32;
                scene.mesh.positions.extend([p, [p[0] + 0.01, p[1], p[2]], [p[0], p[1] + 0.01, p[2]]]);
                scene.mesh.faces.push([b, b + 1, b + 2]);
            }
            scene
        };
        let (a, b) = (marked(Some(Vec3::new(0.0, 0.0, 2.02))), marked(None));
        let shift = Se3::new(s3slam_math::So3::identity(), Vec3::new(5.0, 0.0, 0.0));
        let kept = |out: &SceneMesh| -> Vec<bool> {
            places.iter().map(|p| out.mesh.positions.iter().any(|q| q == p)).collect()
        };
        let out = without_seen_free_faces(scene(), &WorldMarks::new(&[(Some(&a), None), (Some(&b), Some(shift))]));
        assert_eq!(out.seen_free_faces, 2);
        assert_eq!(kept(&out), [true, false, true, true, true, false]);
        // Unmoved, the second submap's free space lies where the first's does.
        let out = without_seen_free_faces(scene(), &WorldMarks::new(&[(Some(&a), None), (Some(&b), None)]));
        assert_eq!(kept(&out), [true, false, true, true, true, true]);
        // Without free space (`mesh.free_voxel_m = 0`, or a run saved before it) nothing goes.
        let mut off = config.clone();
        off.mesh.free_voxel_m = 0.0;
        let mut c = off.mesh.new_surface_voxels().unwrap();
        c.mark_free_space(&depth, 320, &cam, &Se3::identity(), 10.0, off.render.trunc_m);
        let out = without_seen_free_faces(scene(), &WorldMarks::new(&[(Some(&c), None)]));
        assert_eq!((out.seen_free_faces, out.mesh.faces.len()), (0, places.len()));
    }

    /// A wide camera (about 136° across), so that a keyframe 1 m from the test wall sees all of it.
    fn wide() -> PinholeCamera {
        PinholeCamera::new(100, 100, 20.0, 20.0, 49.5, 49.5).unwrap()
    }

    /// A keyframe at (x, y, 0.5) looking along +y (`towards_plus_y`) or −y, of `submap`.
    fn keyframe(x: f64, y: f64, towards_plus_y: bool, submap: usize) -> MeshOwner {
        let angle = if towards_plus_y { -std::f64::consts::FRAC_PI_2 } else { std::f64::consts::FRAC_PI_2 };
        let rotation = s3slam_math::So3::exp(&Vec3::new(angle, 0.0, 0.0));
        MeshOwner { world_from_cam: Se3::new(rotation, Vec3::new(x, y, 0.5)), submap }
    }

    fn merge_submap_meshes(parts: Vec<SceneMesh>, bounds: &[Option<Aabb>], owners: &[MeshOwner]) -> SceneMesh {
        let mut merge = SubmapMeshMerge::new(bounds, owners, &wide(), 10.0).unwrap();
        for (s, part) in parts.into_iter().enumerate() {
            merge.add(s, part);
        }
        merge.finish()
    }

    /// A 2 × 1 m wall at y = 1 split into `n` × `n / 2` squares, two faces each, all vertices coloured `rgb`,
    /// facing −y.
    fn wall(n: u32, rgb: [u8; 3]) -> SceneMesh {
        let mut mesh = TriMesh::default();
        let (nx, nz) = (n, n / 2);
        for i in 0..=nx {
            for k in 0..=nz {
                mesh.positions.push([2.0 * i as f32 / nx as f32, 1.0, k as f32 / nz as f32]);
                mesh.colors.push(rgb);
            }
        }
        let at = |i: u32, k: u32| i * (nz + 1) + k;
        for i in 0..nx {
            for k in 0..nz {
                mesh.faces.push([at(i, k), at(i + 1, k), at(i + 1, k + 1)]);
                mesh.faces.push([at(i, k), at(i + 1, k + 1), at(i, k + 1)]);
            }
        }
        SceneMesh { mesh, carved_faces: 1, ..Default::default() }
    }

    #[test]
    fn merged_submap_meshes_keep_one_copy_of_a_surface_both_saw() {
        // Both submaps meshed the whole wall; submap 0's keyframe stands at x = 0.5, submap 1's at
        // x = 1.5, both 1 m in front of it, so faces left of x = 1 are 0's and the rest 1's.
        let owners = [keyframe(0.5, 0.0, true, 0), keyframe(1.5, 0.0, true, 1)];
        assert!(
            wide().project(&owners[0].world_from_cam.inverse().transform_point(&Vec3::new(2.0, 1.0, 1.0))).is_some()
        );
        let both = Some(Aabb::new(Vec3::new(-1.0, 0.0, -1.0), Vec3::new(3.0, 2.0, 2.0)));
        let merged = merge_submap_meshes(vec![wall(8, [255, 0, 0]), wall(8, [0, 0, 255])], &[both, both], &owners);
        let one = wall(8, [0; 3]).mesh;
        assert_eq!(merged.mesh.faces.len(), one.faces.len(), "each face once");
        assert_eq!(merged.carved_faces, 2);
        // Red faces (submap 0) lie left of x = 1, blue ones right of it; both halves are there.
        let mut halves = [0usize; 2];
        for f in &merged.mesh.faces {
            let c = f.map(|i| merged.mesh.vertex(i as usize));
            let x = (c[0].x + c[1].x + c[2].x) / 3.0;
            let red = merged.mesh.colors[f[0] as usize][0] == 255;
            assert_eq!(red, x < 1.0, "face at x = {x}");
            halves[usize::from(!red)] += 1;
        }
        assert_eq!(halves, [one.faces.len() / 2; 2]);
        // Only used vertices are kept: one column of 5 at x = 1 is shared by both halves' meshes.
        assert_eq!(merged.mesh.positions.len(), one.positions.len() + 5);
        assert_eq!(merged.mesh.colors.len(), merged.mesh.positions.len());
        // Where submap 1's bounds end (x = 1.5), submap 0 owns the rest even nearer to 1's keyframe:
        // nothing is lost where only one part meshed the surface.
        let short = Some(Aabb::new(Vec3::new(-1.0, 0.0, -1.0), Vec3::new(1.5, 2.0, 2.0)));
        let merged = merge_submap_meshes(vec![wall(8, [255, 0, 0]), wall(8, [0, 0, 255])], &[both, short], &owners);
        assert_eq!(merged.mesh.faces.len(), one.faces.len());
        for f in &merged.mesh.faces {
            let x = f.map(|i| merged.mesh.vertex(i as usize).x).iter().sum::<f64>() / 3.0;
            assert_eq!(merged.mesh.colors[f[0] as usize][0] == 255, !(1.0..1.5).contains(&x), "face at x = {x}");
        }
        // Submap 0's keyframe stands behind the wall, nearer than submap 1's in front: it saw the
        // wall's back, so submap 1, which saw its front, keeps the whole of it.
        let owners = [keyframe(1.0, 1.5, false, 0), keyframe(1.0, -0.5, true, 1)];
        let merged = merge_submap_meshes(vec![wall(8, [255, 0, 0]), wall(8, [0, 0, 255])], &[both, both], &owners);
        assert_eq!(merged.mesh.faces.len(), one.faces.len());
        assert!(merged.mesh.colors.iter().all(|c| *c == [0, 0, 255]), "all of submap 1's");
        // With only keyframes that see its back, the nearest keyframe decides as before.
        let owners = [keyframe(1.0, 1.5, false, 0), keyframe(1.0, 2.5, false, 1)];
        let merged = merge_submap_meshes(vec![wall(8, [255, 0, 0]), wall(8, [0, 0, 255])], &[both, both], &owners);
        assert_eq!(merged.mesh.faces.len(), one.faces.len());
        assert!(merged.mesh.colors.iter().all(|c| *c == [255, 0, 0]), "all of submap 0's");
        // A single part comes back whole; with no owners every face is kept.
        let alone = merge_submap_meshes(vec![wall(4, [9; 3])], &[None], &[]);
        assert_eq!(alone.mesh.faces.len(), wall(4, [9; 3]).mesh.faces.len());
    }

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

    /// A slab whose SDF crosses zero at z = 1.0, the surface a camera at the origin measured, and again
    /// at z = 1.3 behind it, as a field's unconstrained back does. Both are in the keyframe's view;
    /// with the frame's surface voxels and `mesh.measured_surfaces_only` only the measured one is
    /// meshed, and all of it. By default the keyframe's cells are meshed and so are the cells near
    /// what a frame measured outside the keyframe's view.
    #[test]
    fn cells_no_frame_measured_are_not_meshed() {
        struct Slab;
        impl SceneQuery for Slab {
            fn param_count(&self) -> usize {
                0
            }
            fn param_bytes(&self) -> usize {
                0
            }
            fn query_sdf_m(&self, p: &[[f32; 3]], out: &mut [f32]) -> Result<(), SlamError> {
                for (o, q) in out.iter_mut().zip(p) {
                    *o = 0.15 - (q[2] - 1.15).abs();
                }
                Ok(())
            }
            fn query_rgb(&self, p: &[[f32; 3]], out: &mut [[f32; 3]]) -> Result<(), SlamError> {
                out[..p.len()].fill([0.5; 3]);
                Ok(())
            }
            fn query_point_grads(&self, _: &[[f32; 3]], _: &mut [crate::model::PointSample]) -> Result<(), SlamError> {
                Err(crate::test_support::not_modelled("Slab", "gradients"))
            }
            fn render_view(&self, _: &PinholeCamera, _: &Se3) -> Result<s3slam_render::RenderedView, SlamError> {
                Err(crate::test_support::not_modelled("Slab", "rendering"))
            }
            fn memory_bytes(&self) -> Vec<(&'static str, usize)> {
                Vec::new()
            }
            fn phase_times_s(&self) -> Vec<(&'static str, f64)> {
                Vec::new()
            }
        }
        let cam = PinholeCamera { width: 64, height: 48, fx: 40.0, fy: 40.0, cx: 31.5, cy: 23.5 };
        let pose = Se3::identity();
        let mut config = SlamConfig::default();
        config.mesh.free_space_carving = false;
        config.mesh.back_face_carving = false;
        let bounds = Aabb::new(Vec3::new(-0.3, -0.3, 0.8), Vec3::new(0.3, 0.3, 1.5));
        let mut surface = SurfaceVoxels::new(0.05);
        surface.mark_frame(&vec![1.0f32; 64 * 48], 64, &cam, &pose, 10.0);
        let faces_at = |config: &SlamConfig, keyframe: &Se3, s: Option<&SurfaceVoxels>| {
            let m = mesh_keyframes(&Slab, config, &cam, &[*keyframe], None, s, &bounds, 0.02).unwrap().mesh;
            let at = |z: f32| {
                m.faces.iter().filter(|f| f.iter().all(|&v| (m.positions[v as usize][2] - z).abs() < 0.01)).count()
            };
            (at(1.0), at(1.3), m.faces.len())
        };
        let (front, back, all) = faces_at(&config, &pose, None);
        assert!(front > 1000 && back > 1000 && front + back == all, "{front} {back} {all}");
        // The frame's marks cover what the keyframe saw: nothing to add by default.
        assert_eq!(faces_at(&config, &pose, Some(&surface)), (front, back, all));
        let mut measured_only = config.clone();
        measured_only.mesh.measured_surfaces_only = true;
        assert_eq!(faces_at(&measured_only, &pose, Some(&surface)), (front, 0, front));
        // A keyframe 0.9 m to the side sees only a third of the slab: a frame between keyframes measured
        // the rest, which is meshed by default from its marks, and the back sheet only where the keyframe looks.
        let aside = Se3::new(s3slam_math::So3::identity(), Vec3::new(0.9, 0.0, 0.0));
        let (front_kf, back_kf, _) = faces_at(&config, &aside, None);
        assert!(front_kf > 100 && front_kf < front * 3 / 4, "{front_kf} of {front}");
        let (front_all, back_all, _) = faces_at(&config, &aside, Some(&surface));
        assert_eq!((front_all, back_all), (front, back_kf));
        assert_eq!(faces_at(&measured_only, &aside, Some(&surface)), (front, 0, front));
    }
}
