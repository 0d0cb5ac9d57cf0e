//! Carving an extracted mesh (docs/model.md §Meshing). Free-space carving: a face goes when one of
//! its vertices lies where a keyframe's depth image saw empty space, more than a margin in front of
//! the nearest surface it measured there (the mesh-side counterpart of the paper's free-space loss,
//! Eq. 9). Back-face carving: a face goes when every keyframe that has it in view sees its back.
//!
//! The field is fitted on a few rays per iteration, and the tri-plane shares every plane cell along
//! a whole axis, so zero crossings survive in space that the sensor saw through. In a static scene a
//! surface there contradicts a measurement, whatever the field says. The test is conservative:
//! it compares against the *smallest* depth of the pixel block the vertex projects into, and only
//! in blocks where every pixel was measured, so depth edges, thin structures and holes (which may
//! hide something close) never carve.

use crate::observed::PosedCamera;
use crate::{DepthLimit, MeshError};
use rayon::prelude::*;
use s3slam_math::{PinholeCamera, Se3, TriMesh, Vec3};

/// A keyframe as carving sees it: camera, pose and what it measured.
#[derive(Clone, Copy, Debug)]
pub struct DepthView<'a> {
    /// Its camera.
    pub camera: PinholeCamera,
    /// Its pose.
    pub world_from_cam: Se3,
    /// Its measured depth, with per-block minima ([`DepthLimit::has_min`]).
    pub depth: &'a DepthLimit,
}

/// One view, ready to project.
struct Prepared<'a> {
    view: PosedCamera,
    depth: &'a DepthLimit,
}

impl Prepared<'_> {
    /// Did this view see through `p_world`, more than `margin_m` in front of what it measured?
    fn sees_through(&self, p_world: &Vec3, margin_m: f64) -> bool {
        let p_cam = self.view.cam_point(p_world);
        let Some((u, v)) = self.view.pixel(&p_cam) else {
            return false;
        };
        let nearest_m = self.depth.min_at(u, v);
        nearest_m > 0.0 && p_cam.z < nearest_m as f64 - margin_m
    }
}

fn prepare<'a>(views: &[DepthView<'a>], margin_m: f64) -> Result<Vec<Prepared<'a>>, MeshError> {
    if !(margin_m.is_finite() && margin_m >= 0.0) {
        return Err(MeshError::InvalidMeshing(format!("carving margin {margin_m} must be finite and >= 0")));
    }
    views
        .iter()
        .enumerate()
        .map(|(i, view)| {
            let posed = PosedCamera::checked(i, &view.camera, &view.world_from_cam)?;
            if !view.depth.fits(view.camera.width, view.camera.height) || !view.depth.has_min() {
                return Err(MeshError::InvalidMeshing(format!(
                    "keyframe {i}: its depth blocks do not fit the camera or have no minima, which carving needs"
                )));
            }
            Ok(Prepared { view: posed, depth: view.depth })
        })
        .collect()
}

/// The direct test for one point: did any view see through it by more than `margin_m`?
pub fn seen_through(views: &[DepthView<'_>], margin_m: f64) -> Result<impl Fn(&Vec3) -> bool + Sync, MeshError> {
    let prepared = prepare(views, margin_m)?;
    Ok(move |p: &Vec3| prepared.iter().any(|v| v.sees_through(p, margin_m)))
}

/// `mesh` without the faces that have a vertex some view saw through (by more than `margin_m`),
/// and without the vertices no face uses any more; also the number of faces removed. Vertex and
/// face order are kept, so the result is deterministic.
pub fn carve_free_space(mesh: &TriMesh, views: &[DepthView<'_>], margin_m: f64) -> Result<(TriMesh, usize), MeshError> {
    let through = seen_through(views, margin_m)?;
    let carved: Vec<bool> =
        mesh.positions.par_iter().map(|p| through(&Vec3::new(p[0] as f64, p[1] as f64, p[2] as f64))).collect();
    let is_carved = |i: u32| carved.get(i as usize).copied().unwrap_or(true);
    let kept_faces: Vec<[u32; 3]> = mesh.faces.iter().filter(|f| !f.iter().any(|&i| is_carved(i))).copied().collect();
    Ok(keep_faces(mesh, kept_faces))
}

/// Drops from `mesh`, in place, the faces with a vertex `dropped` holds for, and the vertices no face
/// uses any more; returns the number of faces removed. Vertex and face order are kept. In place for
/// the same reason as [`crate::drop_small_components`]: the final mesh is a large scene's largest
/// allocation.
pub fn drop_faces_at(mesh: &mut TriMesh, dropped: impl Fn([f32; 3]) -> bool + Sync) -> usize {
    let gone: Vec<bool> = mesh.positions.par_iter().map(|&p| dropped(p)).collect();
    let before = mesh.faces.len();
    mesh.faces.retain(|f| !f.iter().any(|&i| gone.get(i as usize).copied().unwrap_or(true)));
    drop(gone);
    let removed = before - mesh.faces.len();
    if removed > 0 {
        drop_unused_vertices(mesh, Vec::new());
    }
    removed
}

/// Removes the vertices `mesh`'s faces no longer use, in place, moving each kept one down to its new
/// number; `buffer` is reused for the numbers.
pub(crate) fn drop_unused_vertices(mesh: &mut TriMesh, buffer: Vec<u32>) {
    let (new_index, kept) = number_used_vertices(mesh.positions.len(), &mesh.faces, buffer);
    for (i, &n) in new_index.iter().enumerate().filter(|(_, n)| **n != u32::MAX) {
        mesh.positions[n as usize] = mesh.positions[i];
        if let Some(&c) = mesh.colors.get(i) {
            mesh.colors[n as usize] = c;
        }
    }
    mesh.positions.truncate(kept);
    mesh.colors.truncate(kept);
    for f in &mut mesh.faces {
        *f = f.map(|i| new_index[i as usize]);
    }
}

/// `mesh` reduced to `kept_faces` (some of its faces, in order) and the vertices they use, in their
/// old order; also the number of faces removed.
fn keep_faces(mesh: &TriMesh, kept_faces: Vec<[u32; 3]>) -> (TriMesh, usize) {
    let removed = mesh.faces.len() - kept_faces.len();
    let (new_index, kept) = number_used_vertices(mesh.positions.len(), &kept_faces, Vec::new());
    let mut out = TriMesh { positions: Vec::with_capacity(kept), ..TriMesh::default() };
    for (i, _) in new_index.iter().enumerate().filter(|(_, n)| **n != u32::MAX) {
        out.positions.push(mesh.positions[i]);
        if let Some(c) = mesh.colors.get(i) {
            out.colors.push(*c);
        }
    }
    if out.colors.len() != out.positions.len() {
        out.colors.clear();
    }
    out.faces = kept_faces.iter().map(|f| f.map(|i| new_index[i as usize])).collect();
    (out, removed)
}

/// The new number of each of `n_vertices` vertices once those `faces` do not use are gone, in their
/// old order (`u32::MAX` for the gone ones), written over `numbers` (any length; its buffer is reused);
/// also how many stay.
pub(crate) fn number_used_vertices(n_vertices: usize, faces: &[[u32; 3]], mut numbers: Vec<u32>) -> (Vec<u32>, usize) {
    numbers.clear();
    numbers.resize(n_vertices, u32::MAX);
    for f in faces {
        for &i in f {
            numbers[i as usize] = 0;
        }
    }
    let mut kept = 0u32;
    for n in numbers.iter_mut().filter(|n| **n == 0) {
        *n = kept;
        kept += 1;
    }
    (numbers, kept as usize)
}

/// A keyframe camera that tells which side of a face it sees: back-face carving and the submap merge
/// (docs/model.md §Meshing, §Submaps) ask it the same question.
#[derive(Clone, Copy, Debug)]
pub struct FacingView {
    view: PosedCamera,
    centre: Vec3,
    max_depth_m: f64,
}

impl FacingView {
    /// Keyframe `i`'s camera at `world_from_cam`, seeing up to `max_depth_m`; an error for a camera
    /// that cannot project or a pose that is not finite.
    pub fn new(i: usize, camera: &PinholeCamera, world_from_cam: &Se3, max_depth_m: f64) -> Result<Self, MeshError> {
        Ok(Self {
            view: PosedCamera::checked(i, camera, world_from_cam)?,
            centre: world_from_cam.translation,
            max_depth_m,
        })
    }

    /// The camera centre, world frame.
    pub fn centre(&self) -> Vec3 {
        self.centre
    }

    /// `None` when `p_world` is out of view (behind the camera, deeper than the limit or outside the
    /// image); else whether a face there with normal `normal` shows the camera its front.
    pub fn sees_front(&self, p_world: &Vec3, normal: &Vec3) -> Option<bool> {
        let p_cam = self.view.cam_point(p_world);
        if p_cam.z > self.max_depth_m {
            return None;
        }
        self.view.pixel(&p_cam)?;
        Some(normal.dot(&(self.centre - p_world)) > 0.0)
    }
}

/// `mesh` without the faces that are seen from behind by every view that has them in view (centroid
/// in front, closer than `max_depth_m`, projecting inside the image), and the number removed. A face
/// no view has in view stays. Marching cubes orients faces towards positive SDF, so a surface a
/// camera measured faces that camera. The back of the truncation band behind a measured surface
/// (under a floor, behind a wall) is where the field, never told otherwise, turns positive again:
/// a zero crossing there faces away from every camera that looked at the surface in front of it.
pub fn carve_back_faces(
    mesh: &TriMesh,
    views: &[(PinholeCamera, Se3)],
    max_depth_m: f64,
) -> Result<(TriMesh, usize), MeshError> {
    let facing: Vec<FacingView> =
        views.iter().enumerate().map(|(i, (c, p))| FacingView::new(i, c, p, max_depth_m)).collect::<Result<_, _>>()?;
    let back_facing: Vec<bool> = mesh
        .faces
        .par_iter()
        .map(|f| {
            let [a, b, c] = f.map(|i| mesh.vertex(i as usize));
            let normal = (b - a).cross(&(c - a));
            let centroid = (a + b + c) / 3.0;
            let mut sides = facing.iter().filter_map(|v| v.sees_front(&centroid, &normal));
            // Seen, and from behind by every view that sees it (`all` stops at the first front).
            sides.next().is_some_and(|front| !front && sides.all(|front| !front))
        })
        .collect();
    let kept: Vec<[u32; 3]> =
        mesh.faces.iter().zip(&back_facing).filter(|(_, back)| !**back).map(|(f, _)| *f).collect();
    Ok(keep_faces(mesh, kept))
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    /// A 40×30 camera at the origin looking along +z.
    fn camera() -> PinholeCamera {
        PinholeCamera::new(40, 30, 30.0, 30.0, 19.5, 14.5).unwrap()
    }

    /// A square of two faces at depth `z`, centred on the optical axis, `half` wide.
    fn square(z: f32, half: f32) -> TriMesh {
        TriMesh {
            positions: vec![[-half, -half, z], [half, -half, z], [half, half, z], [-half, half, z]],
            colors: vec![[1, 2, 3], [4, 5, 6], [7, 8, 9], [10, 11, 12]],
            faces: vec![[0, 1, 2], [0, 2, 3]],
        }
    }

    /// Faces with a dropped vertex go, the rest keep their order, and the kept vertices keep their
    /// colours under their new numbers.
    #[test]
    fn faces_at_dropped_vertices_go_in_place() {
        let mut mesh = TriMesh::default();
        for i in 0..=4 {
            mesh.positions.extend([[i as f32, 0.0, 0.0], [i as f32, 1.0, 0.0]]);
            mesh.colors.extend([[i as u8, 0, 0], [i as u8, 1, 0]]);
        }
        for i in 0..4u32 {
            mesh.faces.extend([[2 * i, 2 * i + 2, 2 * i + 3], [2 * i, 2 * i + 3, 2 * i + 1]]);
        }
        let before = mesh.clone();
        assert_eq!(drop_faces_at(&mut mesh, |_| false), 0);
        assert_eq!(mesh, before);
        // Dropping x = 3 removes the four faces of the two squares that touch it; the two left of them
        // stay, and the vertices at x = 4 go with their faces.
        assert_eq!(drop_faces_at(&mut mesh, |p| p[0] == 3.0), 4);
        assert_eq!(mesh.faces.len(), 4);
        assert_eq!(mesh.positions.len(), 6);
        assert!(mesh.positions.iter().all(|p| p[0] <= 2.0));
        for (p, c) in mesh.positions.iter().zip(&mesh.colors) {
            assert_eq!((c[0], c[1]), (p[0] as u8, p[1] as u8));
        }
        assert!(mesh.validate().is_ok());
    }

    #[test]
    fn carves_what_the_camera_saw_through_and_keeps_the_rest() {
        // A wall measured at 2 m everywhere.
        let depth = vec![2.0f32; 40 * 30];
        let limit = DepthLimit::from_depth(&depth, 40, 30, 8, 10.0).unwrap();
        let views = [DepthView { camera: camera(), world_from_cam: Se3::identity(), depth: &limit }];
        let through = seen_through(&views, 0.1).unwrap();
        assert!(through(&Vec3::new(0.0, 0.0, 1.0)), "1 m in front of the wall");
        assert!(!through(&Vec3::new(0.0, 0.0, 1.95)), "within the margin");
        assert!(!through(&Vec3::new(0.0, 0.0, 2.5)), "behind the wall");
        assert!(!through(&Vec3::new(0.0, 0.0, -1.0)), "behind the camera");
        assert!(!through(&Vec3::new(5.0, 0.0, 1.0)), "outside the image");

        // A floater at 1 m goes; the wall's own surface and what lies behind it stay.
        let mut mesh = square(1.0, 0.2);
        let wall = square(2.0, 0.5);
        let behind = square(3.0, 0.5);
        mesh.append(&wall);
        mesh.append(&behind);
        let (carved, removed) = carve_free_space(&mesh, &views, 0.1).unwrap();
        assert_eq!(removed, 2);
        assert_eq!(carved.num_faces(), 4);
        assert_eq!(carved.num_vertices(), 8);
        carved.validate().unwrap();
        assert_eq!(&carved.positions[..4], &wall.positions[..]);
        assert_eq!(&carved.colors[..4], &wall.colors[..]);
        assert_eq!(carved.faces[..2], [[0, 1, 2], [0, 2, 3]]);
    }

    #[test]
    fn holes_and_near_objects_protect_their_blocks() {
        // Wall at 2 m; the top-left 8×8 block has one hole, the block right of it one near pixel at 0.5 m.
        let mut depth = vec![2.0f32; 40 * 30];
        depth[3 * 40 + 3] = 0.0;
        depth[2 * 40 + 12] = 0.5;
        let limit = DepthLimit::from_depth(&depth, 40, 30, 8, 10.0).unwrap();
        assert_eq!(limit.min_depth_m[0], 0.0);
        assert_eq!(limit.min_depth_m[1], 0.5);
        assert_eq!(limit.min_depth_m[2], 2.0);
        assert_eq!(limit.max_depth_m[0], 2.0, "the maximum ignores holes");
        let views = [DepthView { camera: camera(), world_from_cam: Se3::identity(), depth: &limit }];
        let through = seen_through(&views, 0.1).unwrap();
        // Pixel (u, v) at depth z: x = (u − 19.5)·z/30, y = (v − 14.5)·z/30.
        let at = |u: f64, v: f64, z: f64| Vec3::new((u - 19.5) * z / 30.0, (v - 14.5) * z / 30.0, z);
        assert!(!through(&at(4.0, 4.0, 1.0)), "holed block");
        assert!(!through(&at(12.0, 4.0, 1.0)), "1 m is behind the near pixel of that block");
        assert!(through(&at(12.0, 4.0, 0.3)), "but 0.3 m is in front of it");
        assert!(through(&at(20.0, 4.0, 1.0)));
    }

    #[test]
    fn a_moved_camera_carves_in_world_coordinates() {
        // The camera 1 m along +x, still looking along +z, at a wall 2 m away.
        let depth = vec![2.0f32; 40 * 30];
        let limit = DepthLimit::from_depth(&depth, 40, 30, 8, 10.0).unwrap();
        let pose = Se3::new(s3slam_math::So3::identity(), Vec3::new(1.0, 0.0, 0.0));
        let views = [DepthView { camera: camera(), world_from_cam: pose, depth: &limit }];
        let through = seen_through(&views, 0.1).unwrap();
        assert!(through(&Vec3::new(1.0, 0.0, 1.0)));
        assert!(!through(&Vec3::new(-1.0, 0.0, 1.0)), "outside this camera's view");
    }

    #[test]
    fn rejects_bad_views() {
        let depth = vec![2.0f32; 40 * 30];
        let limit = DepthLimit::from_depth(&depth, 40, 30, 8, 10.0).unwrap();
        let ok = DepthView { camera: camera(), world_from_cam: Se3::identity(), depth: &limit };
        assert!(seen_through(&[ok], f64::NAN).is_err());
        assert!(seen_through(&[ok], -0.1).is_err());
        let no_min = DepthLimit { min_depth_m: Vec::new(), ..limit.clone() };
        assert!(seen_through(&[DepthView { depth: &no_min, ..ok }], 0.1).is_err());
        let other_size = PinholeCamera::new(64, 30, 30.0, 30.0, 31.5, 14.5).unwrap();
        assert!(seen_through(&[DepthView { camera: other_size, ..ok }], 0.1).is_err());
        // No views: nothing is carved.
        let mesh = square(1.0, 0.2);
        assert_eq!(carve_free_space(&mesh, &[], 0.1).unwrap(), (mesh.clone(), 0));
    }

    /// `square` winds its faces so that their normals point along +z, away from a camera at the
    /// origin looking along +z: it shows that camera its back.
    #[test]
    fn back_faces_go_when_every_view_sees_their_back() {
        let away = square(2.0, 0.3);
        let mut facing = away.clone();
        facing.faces = vec![[0, 2, 1], [0, 3, 2]];
        let at_origin = [(camera(), Se3::identity())];
        let (kept, removed) = carve_back_faces(&away, &at_origin, 10.0).unwrap();
        assert_eq!((kept.num_faces(), kept.num_vertices(), removed), (0, 0, 2));
        assert_eq!(carve_back_faces(&facing, &at_origin, 10.0).unwrap(), (facing.clone(), 0));
        // A camera behind the square, at z = 4 looking back along −z, sees the front of `away`:
        // one view seeing the front keeps a face.
        let behind =
            Se3::new(s3slam_math::So3::exp(&Vec3::new(0.0, std::f64::consts::PI, 0.0)), Vec3::new(0.0, 0.0, 4.0));
        let both = [(camera(), Se3::identity()), (camera(), behind)];
        assert_eq!(carve_back_faces(&away, &both, 10.0).unwrap(), (away.clone(), 0));
        // Out of every view's reach (beyond the depth limit, or out of the image) nothing is judged.
        assert_eq!(carve_back_faces(&away, &at_origin, 1.5).unwrap(), (away.clone(), 0));
        let aside =
            TriMesh { positions: away.positions.iter().map(|p| [p[0] + 50.0, p[1], p[2]]).collect(), ..away.clone() };
        assert_eq!(carve_back_faces(&aside, &at_origin, 10.0).unwrap(), (aside.clone(), 0));
        // One face of each kind: the kept one keeps its vertices (renumbered in order) and colours.
        let mixed = TriMesh { faces: vec![[0, 1, 2], [0, 3, 2]], ..away.clone() };
        let (kept, removed) = carve_back_faces(&mixed, &at_origin, 10.0).unwrap();
        assert_eq!(removed, 1);
        assert_eq!(kept.faces, vec![[0, 2, 1]], "face [0, 3, 2] over vertices 0, 2, 3");
        assert_eq!(kept.positions, vec![away.positions[0], away.positions[2], away.positions[3]]);
        assert_eq!(kept.colors, vec![away.colors[0], away.colors[2], away.colors[3]]);
        let mut nan = Se3::identity();
        nan.translation.x = f64::NAN;
        assert!(carve_back_faces(&away, &[(camera(), nan)], 10.0).is_err());
    }
}
