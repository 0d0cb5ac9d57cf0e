//! Culling a mesh to what a trajectory saw (docs/model.md §Evaluation), in the two published rules:
//!
//! - **frustum** (NICE-SLAM `cull_mesh.py`): a vertex is seen if, for at least one camera, it lies
//!   in front (z > 0) and projects strictly inside the image, 0 < u < W and 0 < v < H. NICE-SLAM
//!   applies no depth limit.
//! - **frustum+occlusion** (Co-SLAM's evaluation, `neural_slam_eval/cull_mesh.py`): a vertex is
//!   seen if, for at least one camera, it projects to 0 ≤ u ≤ W−1, 0 ≤ v ≤ H−1 with z > 0 and
//!   z < D + ε, where D is the depth that camera renders of the same mesh (both sides of every
//!   face, near 0.01 m, far 10 m; 0 where nothing is hit) at the vertex's pixel and ε = 3 cm.
//!
//! Under both rules a face is kept when at least one of its vertices is seen; vertices no kept
//! face uses are dropped. The rendered depth is only computed at the pixels that vertices project
//! to (a subset of the full image render, tested equal to it).

use crate::EvalError;
use crate::sampling::check_mesh;
use rayon::prelude::*;
use s3slam_math::{PinholeCamera, Se3, TriMesh, Vec3};
use s3slam_mesh::MeshRaycaster;
use serde::{Deserialize, Serialize};

/// Which culling rule.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub enum CullRule {
    /// Evaluate the meshes as they are.
    #[default]
    #[serde(rename = "none")]
    None,
    /// NICE-SLAM's frustum culling.
    #[serde(rename = "frustum")]
    Frustum,
    /// Co-SLAM's frustum + self-occlusion culling.
    #[serde(rename = "frustum+occlusion")]
    FrustumOcclusion,
}

impl CullRule {
    /// The name used in reports: "none", "frustum", "frustum+occlusion".
    pub fn as_str(self) -> &'static str {
        match self {
            Self::None => "none",
            Self::Frustum => "frustum",
            Self::FrustumOcclusion => "frustum+occlusion",
        }
    }

    /// Parses a report name (also accepts "occlusion").
    pub fn parse(s: &str) -> Option<Self> {
        match s {
            "none" => Some(Self::None),
            "frustum" => Some(Self::Frustum),
            "frustum+occlusion" | "occlusion" => Some(Self::FrustumOcclusion),
            _ => None,
        }
    }
}

/// Co-SLAM's occlusion tolerance (docs/model.md §Evaluation: 3 cm).
pub const OCCLUSION_EPS_M: f64 = 0.03;
/// Near plane of Co-SLAM's depth renders.
pub const RENDER_NEAR_M: f64 = 0.01;
/// Far plane of Co-SLAM's depth renders.
pub const RENDER_FAR_M: f64 = 10.0;

/// The cameras to cull against.
#[derive(Clone, Debug, PartialEq)]
pub struct CullOptions {
    /// Rule to apply.
    pub rule: CullRule,
    /// Intrinsics and image size of the trajectory's camera.
    pub camera: PinholeCamera,
    /// Camera poses (ground-truth trajectory).
    pub world_from_cams: Vec<Se3>,
    /// Use every n-th pose (1 = all; NICE-SLAM uses all, Co-SLAM's script defaults to 2).
    pub frame_stride: usize,
    /// Occlusion tolerance, metres (frustum+occlusion only).
    pub occlusion_eps_m: f64,
}

impl CullOptions {
    /// Options with the published defaults for `rule`: every pose, ε = 3 cm.
    pub fn new(rule: CullRule, camera: PinholeCamera, world_from_cams: Vec<Se3>) -> Self {
        Self { rule, camera, world_from_cams, frame_stride: 1, occlusion_eps_m: OCCLUSION_EPS_M }
    }
}

/// A culled mesh and what was removed.
#[derive(Clone, Debug, PartialEq)]
pub struct CulledMesh {
    /// The kept faces over the vertices they use (colours carried along).
    pub mesh: TriMesh,
    /// Faces before culling.
    pub faces_before: usize,
    /// Vertices of the input that some face uses but no camera saw (NICE-SLAM's "unseen" points,
    /// which keep Depth L1's virtual views away from unobserved regions).
    pub unseen_vertices: Vec<Vec3>,
}

/// Pixel (u, v) and depth z of a world point, if it projects inside the image under `rule`.
pub(crate) fn project(
    rule: CullRule,
    camera: &PinholeCamera,
    cam_from_world: &Se3,
    p_world: &Vec3,
) -> Option<(f64, f64, f64)> {
    let p = cam_from_world.transform_point(p_world);
    let (u, v) = camera.project(&p)?;
    let (w, h) = (camera.width as f64, camera.height as f64);
    let inside = match rule {
        CullRule::Frustum => u > 0.0 && u < w && v > 0.0 && v < h,
        _ => u >= 0.0 && u <= w - 1.0 && v >= 0.0 && v <= h - 1.0,
    };
    inside.then_some((u, v, p.z))
}

/// Depth (z, metres) that `rc` renders through pixel centre (col, row) of `camera` at
/// `world_from_cam`, clipped to [near, far] like a rasteriser: 0 when nothing is hit in range.
/// The ray is the one `MeshRaycaster::render_depth` casts for that pixel, started at the near
/// plane (so geometry nearer than it is not seen).
pub fn clipped_pixel_depth(
    rc: &MeshRaycaster,
    camera: &PinholeCamera,
    world_from_cam: &Se3,
    col: u32,
    row: u32,
) -> f64 {
    let dir_world = world_from_cam.transform_vector(&camera.ray_dir(col as f64, row as f64));
    let origin = world_from_cam.translation + dir_world * RENDER_NEAR_M;
    rc.cast(origin, dir_world, RENDER_FAR_M - RENDER_NEAR_M).map_or(0.0, |h| h.t + RENDER_NEAR_M)
}

/// Culls `mesh` (named `what` in errors) against the cameras of `opts`.
pub fn cull_mesh(mesh: &TriMesh, opts: &CullOptions, what: &str) -> Result<CulledMesh, EvalError> {
    check_mesh(mesh, what)?;
    opts.camera.validate().map_err(|e| EvalError::math("culling camera", e))?;
    if opts.frame_stride == 0 {
        return Err(EvalError::BadOption("culling frame stride must be at least 1".into()));
    }
    if !(opts.occlusion_eps_m.is_finite() && opts.occlusion_eps_m >= 0.0) {
        return Err(EvalError::BadOption(format!("occlusion tolerance must be ≥ 0, got {}", opts.occlusion_eps_m)));
    }
    let n = mesh.num_vertices();
    let seen: Vec<bool> = match opts.rule {
        CullRule::None => vec![true; n],
        rule => {
            if opts.world_from_cams.is_empty() {
                return Err(EvalError::BadOption(format!("culling rule '{}' needs a trajectory", rule.as_str())));
            }
            if let Some(i) = opts.world_from_cams.iter().position(|p| !p.is_finite()) {
                return Err(EvalError::BadOption(format!("culling pose {i} is not finite")));
            }
            let rc = match rule {
                CullRule::FrustumOcclusion => Some(
                    MeshRaycaster::new(mesh).map_err(|source| EvalError::Raycast { what: what.to_string(), source })?,
                ),
                _ => None,
            };
            seen_vertices(mesh, opts, rc.as_ref())
        }
    };
    Ok(keep_seen(mesh, &seen))
}

/// Per vertex: seen by at least one camera under the rule (pose-major, one pass per camera over
/// the vertices not yet seen; with occlusion, depth is cast once per distinct pixel).
fn seen_vertices(mesh: &TriMesh, opts: &CullOptions, rc: Option<&MeshRaycaster>) -> Vec<bool> {
    let n = mesh.num_vertices();
    let points: Vec<Vec3> = (0..n).map(|i| mesh.vertex(i)).collect();
    let mut seen = vec![false; n];
    let cam = &opts.camera;
    for world_from_cam in opts.world_from_cams.iter().step_by(opts.frame_stride) {
        let cam_from_world = world_from_cam.inverse();
        // (vertex, pixel index, z) of every not-yet-seen vertex inside this view.
        let hits: Vec<(usize, usize, f64)> = (0..n)
            .into_par_iter()
            .filter(|&i| !seen[i])
            .filter_map(|i| {
                let (u, v, z) = project(opts.rule, cam, &cam_from_world, &points[i])?;
                let (col, row) = (u.round() as usize, v.round() as usize);
                Some((i, row * cam.width as usize + col, z))
            })
            .collect();
        match rc {
            None => hits.iter().for_each(|&(i, _, _)| seen[i] = true),
            Some(rc) => {
                let mut pixels: Vec<usize> = hits.iter().map(|h| h.1).collect();
                pixels.sort_unstable();
                pixels.dedup();
                let width = cam.width as usize;
                let depth: Vec<f64> = pixels
                    .par_iter()
                    .map(|&p| clipped_pixel_depth(rc, cam, world_from_cam, (p % width) as u32, (p / width) as u32))
                    .collect();
                for &(i, p, z) in &hits {
                    // `pixels` holds every p of `hits`, so the search always finds it.
                    if let Ok(k) = pixels.binary_search(&p)
                        && z < depth[k] + opts.occlusion_eps_m
                    {
                        seen[i] = true;
                    }
                }
            }
        }
    }
    seen
}

/// Keeps faces with at least one seen vertex, compacts the vertices, lists the unseen ones.
fn keep_seen(mesh: &TriMesh, seen: &[bool]) -> CulledMesh {
    let n = mesh.num_vertices();
    let mut used = vec![false; n];
    let mut faces: Vec<[u32; 3]> = Vec::new();
    for face in &mesh.faces {
        if face.iter().any(|&i| seen[i as usize]) {
            faces.push(*face);
            face.iter().for_each(|&i| used[i as usize] = true);
        }
    }
    let mut in_some_face = vec![false; n];
    mesh.faces.iter().flatten().for_each(|&i| in_some_face[i as usize] = true);
    let unseen_vertices = (0..n).filter(|&i| in_some_face[i] && !seen[i]).map(|i| mesh.vertex(i)).collect();
    let mut new_index = vec![u32::MAX; n];
    let mut out = TriMesh::default();
    let has_colors = mesh.colors.len() == n;
    for i in (0..n).filter(|&i| used[i]) {
        new_index[i] = out.positions.len() as u32;
        out.positions.push(mesh.positions[i]);
        if has_colors {
            out.colors.push(mesh.colors[i]);
        }
    }
    out.faces = faces.iter().map(|f| f.map(|i| new_index[i as usize])).collect();
    CulledMesh { mesh: out, faces_before: mesh.num_faces(), unseen_vertices }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use crate::sampling::tests::rect;

    fn cam() -> PinholeCamera {
        PinholeCamera::new(64, 48, 50.0, 50.0, 31.5, 23.5).unwrap()
    }

    fn tri(center: [f32; 3], s: f32) -> TriMesh {
        let [x, y, z] = center;
        TriMesh {
            positions: vec![[x - s, y - s, z], [x + s, y - s, z], [x, y + s, z]],
            colors: vec![],
            faces: vec![[0, 1, 2]],
        }
    }

    #[test]
    fn frustum_keeps_what_is_in_front_and_inside() {
        // Camera at the origin looking along +z. Triangle 0 in view at z = 2, triangle 1 behind
        // the camera at z = −2, triangle 2 far to the side (x = 10 at z = 2 projects to u ≫ W).
        let mut m = tri([0.0, 0.0, 2.0], 0.1);
        m.append(&tri([0.0, 0.0, -2.0], 0.1));
        m.append(&tri([10.0, 0.0, 2.0], 0.1));
        let opts = CullOptions::new(CullRule::Frustum, cam(), vec![Se3::identity()]);
        let c = cull_mesh(&m, &opts, "t").unwrap();
        assert_eq!(c.faces_before, 3);
        assert_eq!(c.mesh.num_faces(), 1);
        assert_eq!(c.mesh.num_vertices(), 3);
        assert!(c.mesh.positions.iter().all(|p| p[2] == 2.0));
        assert_eq!(c.unseen_vertices.len(), 6);
        // A second camera turned around sees the one behind: two faces kept.
        let back = Se3::new(s3slam_math::So3::exp(&Vec3::new(0.0, std::f64::consts::PI, 0.0)), Vec3::zeros());
        let opts2 = CullOptions::new(CullRule::Frustum, cam(), vec![Se3::identity(), back]);
        assert_eq!(cull_mesh(&m, &opts2, "t").unwrap().mesh.num_faces(), 2);
        // One seen vertex keeps a face: a big triangle with one corner in view.
        let big = TriMesh {
            positions: vec![[0.0, 0.0, 2.0], [50.0, 0.0, 2.0], [0.0, 50.0, 2.0]],
            colors: vec![],
            faces: vec![[0, 1, 2]],
        };
        assert_eq!(cull_mesh(&big, &opts, "t").unwrap().mesh.num_faces(), 1);
        // Rule "none" keeps everything; a rule without cameras is an error.
        let none = CullOptions::new(CullRule::None, cam(), vec![]);
        assert_eq!(cull_mesh(&m, &none, "t").unwrap().mesh, m);
        let empty = CullOptions::new(CullRule::Frustum, cam(), vec![]);
        assert!(matches!(cull_mesh(&m, &empty, "t"), Err(EvalError::BadOption(_))));
    }

    #[test]
    fn occlusion_removes_hidden_faces_within_a_3cm_band() {
        // A wall at z = 1 covering the whole view; behind it a triangle at z = 1.02 (inside the
        // 3 cm band: observed) and one at z = 1.5 (hidden). The wall's corners lie outside the
        // image (half-width 0.64 m at 1 m), so both rules drop the wall: the rules judge faces by
        // their vertices, as the published scripts do. Frustum keeps both small triangles.
        let mut m = rect(-3.0, 3.0, -3.0, 3.0, 1.0);
        m.append(&tri([0.1, 0.0, 1.02], 0.05));
        m.append(&tri([-0.1, 0.0, 1.5], 0.05));
        let frustum = CullOptions::new(CullRule::Frustum, cam(), vec![Se3::identity()]);
        assert_eq!(cull_mesh(&m, &frustum, "t").unwrap().mesh.num_faces(), 2);
        let occl = CullOptions::new(CullRule::FrustumOcclusion, cam(), vec![Se3::identity()]);
        let c = cull_mesh(&m, &occl, "t").unwrap();
        let zs: Vec<f32> = c.mesh.positions.iter().map(|p| p[2]).collect();
        assert!(zs.iter().all(|&z| z == 1.02), "{zs:?}");
        assert_eq!(c.mesh.num_faces(), 1);
        // A camera far enough back to see the wall's corners (9 m away, inside the 10 m far
        // plane) keeps the wall too.
        let far = Se3::new(s3slam_math::So3::identity(), Vec3::new(0.0, 0.0, -8.0));
        let occl2 = CullOptions::new(CullRule::FrustumOcclusion, cam(), vec![Se3::identity(), far]);
        assert_eq!(cull_mesh(&m, &occl2, "t").unwrap().mesh.num_faces(), 3);
    }

    #[test]
    fn pixel_depth_subset_equals_the_full_render() {
        let mut m = rect(-1.0, 1.0, -1.0, 1.0, 2.0);
        m.append(&tri([0.2, 0.1, 1.0], 0.3));
        let rc = MeshRaycaster::new(&m).unwrap();
        let pose = Se3::new(s3slam_math::So3::exp(&Vec3::new(0.05, -0.1, 0.02)), Vec3::new(0.1, 0.0, -0.2));
        let c = cam();
        let full = rc.render_depth(&c, &pose);
        for row in 0..c.height {
            for col in 0..c.width {
                let want = full[(row * c.width + col) as usize] as f64;
                let got = clipped_pixel_depth(&rc, &c, &pose, col, row);
                // Starting at the near plane shifts t by 0.01 exactly in exact arithmetic.
                assert!((got - want).abs() < 1e-6, "({col},{row}): {got} vs {want}");
            }
        }
        // Geometry nearer than the near plane or beyond the far plane is not seen.
        let near = MeshRaycaster::new(&rect(-1.0, 1.0, -1.0, 1.0, 0.005)).unwrap();
        assert_eq!(clipped_pixel_depth(&near, &c, &Se3::identity(), 32, 24), 0.0);
        let far = MeshRaycaster::new(&rect(-100.0, 100.0, -100.0, 100.0, 10.5)).unwrap();
        assert_eq!(clipped_pixel_depth(&far, &c, &Se3::identity(), 32, 24), 0.0);
    }

    #[test]
    fn culling_keeps_colours_and_reports_names() {
        let mut m = tri([0.0, 0.0, 2.0], 0.1);
        m.append(&tri([0.0, 0.0, -2.0], 0.1));
        m.colors = (0..6).map(|i| [i as u8, 0, 0]).collect();
        let c = cull_mesh(&m, &CullOptions::new(CullRule::Frustum, cam(), vec![Se3::identity()]), "t").unwrap();
        assert_eq!(c.mesh.colors, vec![[0, 0, 0], [1, 0, 0], [2, 0, 0]]);
        for r in [CullRule::None, CullRule::Frustum, CullRule::FrustumOcclusion] {
            assert_eq!(CullRule::parse(r.as_str()), Some(r));
        }
        assert_eq!(serde_json::to_string(&CullRule::FrustumOcclusion).unwrap(), "\"frustum+occlusion\"");
    }
}
