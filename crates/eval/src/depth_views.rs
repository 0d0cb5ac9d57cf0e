//! Depth L1 over random virtual views (docs/model.md §Evaluation), NICE-SLAM's `calc_2d_metric` as Co-SLAM's
//! evaluation runs it:
//!
//! - cameras 500×500, f = 300, principal point (249.5, 249.5);
//! - camera centres uniform in the ground-truth mesh's oriented bounding box, its extents (sorted
//!   ascending) scaled by (0.3, 0.7, 0.7) and its centre raised 0.4 m along the world up axis
//!   (the Replica settings); viewing direction towards a point uniform in the cube [−10⁴, 10⁴]³,
//!   image "up" along the world up axis;
//! - a view is drawn again while any unseen ground-truth vertex (left out by culling) projects into
//!   it, so views look at observed geometry only;
//! - both meshes are rendered (both face sides, far plane 20 m); per view the mean |gt − rec| over
//!   pixels with gt depth in (0, 19 m) (`not_counting_missing_depth`; views with ≤ 100 such pixels
//!   are skipped), or over all pixels for NICE-SLAM's original mean; Depth L1 is the mean over views.
//!
//! The oriented box is the minimum-volume box among those with one axis along the world up axis
//! (searched in 0.25° steps): trimesh's `oriented_bounds` searches all 3-D orientations, which
//! gives the same box for gravity-aligned rooms.

use crate::EvalError;
use crate::cull::{CullRule, project};
use crate::image_metrics::{DepthL1Pixels, depth_abs_sum};
use crate::stats::ErrorStats;
use rayon::prelude::*;
use s3slam_math::{Mat3, PinholeCamera, Rng, Se3, So3, TriMesh, Vec3};
use s3slam_mesh::MeshRaycaster;
use serde::{Deserialize, Serialize};

/// Far plane of the virtual renders (Open3D `set_constant_z_far(20)` in the reference).
pub const VIEW_FAR_M: f32 = 20.0;
/// Ground-truth depth counted when below this (Co-SLAM: `gt_depth < 19`).
pub const VIEW_GT_MAX_M: f32 = 19.0;
/// Views with at most this many counted pixels are skipped (Co-SLAM).
pub const MIN_VIEW_PIXELS: usize = 100;

/// Settings of the virtual views. The defaults are NICE-SLAM's for Replica.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct DepthViewOptions {
    /// Number of views (0 disables Depth L1). Default 1000.
    pub n_views: usize,
    /// Image width and height in pixels. Default 500.
    pub size_px: u32,
    /// Focal length in pixels. Default 300.
    pub focal_px: f64,
    /// Which pixels are averaged. Default: gt-valid (Co-SLAM).
    pub pixels: DepthL1Pixels,
    /// Scale of the sorted oriented-box extents for camera centres. Default (0.3, 0.7, 0.7).
    pub box_scale: [f64; 3],
    /// Offset of the box centre along the world up axis, metres. Default 0.4.
    pub box_raise_m: f64,
    /// The world up axis. Default +z (Replica, ScanNet).
    pub world_up: [f64; 3],
    /// Draws allowed per view (on average) before giving up on finding views that avoid unseen
    /// regions; NICE-SLAM draws without limit. Default 10 000 (a rejected draw is cheap).
    pub max_draws_per_view: usize,
}

impl Default for DepthViewOptions {
    fn default() -> Self {
        Self {
            n_views: 1000,
            size_px: 500,
            focal_px: 300.0,
            pixels: DepthL1Pixels::GtValid,
            box_scale: [0.3, 0.7, 0.7],
            box_raise_m: 0.4,
            world_up: [0.0, 0.0, 1.0],
            max_draws_per_view: 10_000,
        }
    }
}

impl DepthViewOptions {
    /// The virtual camera.
    pub fn camera(&self) -> Result<PinholeCamera, EvalError> {
        let c = (self.size_px as f64) / 2.0 - 0.5;
        PinholeCamera::new(self.size_px, self.size_px, self.focal_px, self.focal_px, c, c)
            .map_err(|e| EvalError::math("Depth L1 virtual camera", e))
    }
}

/// The outcome of the Depth L1 protocol.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct DepthViewsResult {
    /// Mean over used views of the per-view mean |gt − rec|, cm (`None` if no view was usable).
    pub depth_l1_cm: Option<f64>,
    /// The spread of the per-view values, cm: a few views with holes or floaters can carry the mean.
    pub per_view_cm: Option<ErrorStats>,
    /// Views that entered the mean.
    pub n_views_used: usize,
    /// Views drawn (accepted by the unseen-region test).
    pub n_views_sampled: usize,
    /// Sampled views skipped for having ≤ 100 gt-valid pixels.
    pub n_views_skipped: usize,
    /// Draws rejected because an unseen vertex was in view.
    pub n_draws_rejected: usize,
}

/// A box with orthonormal axes; extents sorted ascending, axes in the same order.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct OrientedBox {
    /// Centre.
    pub center: Vec3,
    /// Unit axes.
    pub axes: [Vec3; 3],
    /// Full side lengths along the axes, ascending.
    pub extents: [f64; 3],
}

/// The minimum-volume box around `points` with one axis along `up` (0.25° search).
pub fn oriented_bounds_about_up(points: &[Vec3], up: &Vec3) -> Result<OrientedBox, EvalError> {
    let n = up.norm();
    if points.is_empty() || !(n.is_finite() && n > 0.0) {
        return Err(EvalError::BadOption("oriented bounds need points and a non-zero up axis".into()));
    }
    let up = up / n;
    // Any unit vector not parallel to up, made orthogonal to it.
    let seed = if up.x.abs() < 0.9 { Vec3::x() } else { Vec3::y() };
    let e1 = (seed - up * seed.dot(&up)).normalize();
    let e2 = up.cross(&e1);
    let span = |axis: &Vec3| {
        let (lo, hi) = points.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), p| {
            let d = p.dot(axis);
            (lo.min(d), hi.max(d))
        });
        (lo, hi)
    };
    let steps = 360;
    let best = (0..steps)
        .into_par_iter()
        .map(|k| {
            let th = (k as f64 * 0.25).to_radians();
            let a = e1 * th.cos() + e2 * th.sin();
            let b = up.cross(&a);
            let (sa, sb) = (span(&a), span(&b));
            ((sa.1 - sa.0) * (sb.1 - sb.0), k)
        })
        .reduce(|| (f64::INFINITY, usize::MAX), |x, y| if y.0 < x.0 || (y.0 == x.0 && y.1 < x.1) { y } else { x });
    let th = (best.1 as f64 * 0.25).to_radians();
    let a = e1 * th.cos() + e2 * th.sin();
    let b = up.cross(&a);
    let mut parts: Vec<(f64, Vec3, f64)> = [a, b, up]
        .iter()
        .map(|ax| {
            let (lo, hi) = span(ax);
            (hi - lo, *ax, 0.5 * (lo + hi))
        })
        .collect();
    let center = parts.iter().map(|(_, ax, mid)| ax * *mid).sum();
    parts.sort_by(|x, y| x.0.total_cmp(&y.0));
    Ok(OrientedBox {
        center,
        axes: [parts[0].1, parts[1].1, parts[2].1],
        extents: [parts[0].0, parts[1].0, parts[2].0],
    })
}

/// `world_from_cam` of a camera at `origin` looking along `dir`, image down along −`up`
/// (NICE-SLAM's `viewmatrix` with up = −world_up); `None` when `dir` is parallel to `up`.
fn look_along(origin: Vec3, dir: Vec3, up: &Vec3) -> Option<Se3> {
    let z = dir.try_normalize(1e-12)?;
    let x = (-up).cross(&z).try_normalize(1e-9)?;
    let y = z.cross(&x);
    let r = Mat3::from_columns(&[x, y, z]);
    Some(Se3::new(So3::from_matrix(&r).ok()?, origin))
}

/// Draws `opts.n_views` virtual views inside the box of `gt_points`, rejecting any in which an
/// `unseen` point projects. Returns the views and the number of rejected draws.
pub fn sample_views(
    gt_points: &[Vec3],
    unseen: &[Vec3],
    opts: &DepthViewOptions,
    seed: u64,
) -> Result<(Vec<Se3>, usize), EvalError> {
    let camera = opts.camera()?;
    let up = Vec3::from(opts.world_up);
    let bbox = oriented_bounds_about_up(gt_points, &up)?;
    let up = up.normalize();
    let center = bbox.center + up * opts.box_raise_m;
    let half: [f64; 3] = std::array::from_fn(|k| 0.5 * bbox.extents[k] * opts.box_scale[k]);
    let mut rng = Rng::new(seed);
    let (mut views, mut rejected) = (Vec::with_capacity(opts.n_views), 0usize);
    let max_draws = opts.n_views.saturating_mul(opts.max_draws_per_view.max(1));
    let mut draws = 0usize;
    while views.len() < opts.n_views && draws < max_draws {
        draws += 1;
        let origin = center + (0..3).map(|k| bbox.axes[k] * rng.uniform_f64(-half[k], half[k])).sum::<Vec3>();
        let target = Vec3::new(rng.uniform_f64(-1e4, 1e4), rng.uniform_f64(-1e4, 1e4), rng.uniform_f64(-1e4, 1e4));
        let Some(world_from_cam) = look_along(origin, target - origin, &up) else {
            continue;
        };
        let cam_from_world = world_from_cam.inverse();
        if unseen.par_iter().any(|p| project(CullRule::Frustum, &camera, &cam_from_world, p).is_some()) {
            rejected += 1;
            continue;
        }
        views.push(world_from_cam);
    }
    Ok((views, rejected))
}

/// Sum of |gt − rec| and the counted pixels of one virtual view.
pub fn view_depth_sum(
    gt: &MeshRaycaster,
    rec: &MeshRaycaster,
    camera: &PinholeCamera,
    world_from_cam: &Se3,
    pixels: DepthL1Pixels,
) -> Result<(f64, usize), EvalError> {
    let clip = |mut d: Vec<f32>| {
        d.iter_mut().filter(|x| **x > VIEW_FAR_M).for_each(|x| *x = 0.0);
        d
    };
    let d_gt = clip(gt.render_depth(camera, world_from_cam));
    let d_rec = clip(rec.render_depth(camera, world_from_cam));
    depth_abs_sum(&d_gt, &d_rec, pixels, VIEW_GT_MAX_M)
}

/// The whole Depth L1 protocol for two (already culled) meshes. `unseen_gt` are the ground-truth
/// vertices culling removed (empty without culling).
pub fn depth_l1_views(
    gt: &TriMesh,
    rec: &TriMesh,
    unseen_gt: &[Vec3],
    opts: &DepthViewOptions,
    seed: u64,
) -> Result<DepthViewsResult, EvalError> {
    let camera = opts.camera()?;
    let gt_points: Vec<Vec3> = (0..gt.num_vertices()).map(|i| gt.vertex(i)).collect();
    let (views, n_draws_rejected) = sample_views(&gt_points, unseen_gt, opts, seed)?;
    let rc_gt =
        MeshRaycaster::new(gt).map_err(|source| EvalError::Raycast { what: "ground-truth mesh".into(), source })?;
    let rc_rec =
        MeshRaycaster::new(rec).map_err(|source| EvalError::Raycast { what: "reconstructed mesh".into(), source })?;
    let mut per_view = Vec::with_capacity(views.len());
    let mut skipped = 0;
    for v in &views {
        let (sum, n) = view_depth_sum(&rc_gt, &rc_rec, &camera, v, opts.pixels)?;
        if opts.pixels == DepthL1Pixels::GtValid && n <= MIN_VIEW_PIXELS {
            skipped += 1;
            continue;
        }
        per_view.push(sum / n as f64);
    }
    let depth_l1_cm = (!per_view.is_empty()).then(|| 100.0 * per_view.iter().sum::<f64>() / per_view.len() as f64);
    let per_view_cm = match per_view.is_empty() {
        true => None,
        false => Some(ErrorStats::from_errors(&per_view, "depth L1 view")?.scaled(100.0)),
    };
    Ok(DepthViewsResult {
        depth_l1_cm,
        per_view_cm,
        n_views_used: per_view.len(),
        n_views_sampled: views.len(),
        n_views_skipped: skipped,
        n_draws_rejected,
    })
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
pub(crate) mod tests {
    use super::*;

    /// An axis-aligned closed box [0, sx] × [0, sy] × [0, sz] (12 triangles).
    pub(crate) fn room(sx: f32, sy: f32, sz: f32) -> TriMesh {
        let mut positions = Vec::new();
        for i in 0..8 {
            let pick = |bit: usize, s: f32| if i & bit != 0 { s } else { 0.0 };
            positions.push([pick(1, sx), pick(2, sy), pick(4, sz)]);
        }
        let quads = [[0, 4, 6, 2], [1, 3, 7, 5], [0, 1, 5, 4], [2, 6, 7, 3], [0, 2, 3, 1], [4, 5, 7, 6]];
        let faces = quads.iter().flat_map(|q| [[q[0], q[1], q[2]], [q[0], q[2], q[3]]]).collect();
        TriMesh { positions, colors: vec![], faces }
    }

    #[test]
    fn oriented_box_of_a_rotated_room() {
        let r = So3::exp(&Vec3::new(0.0, 0.0, 30f64.to_radians()));
        let m = room(4.0, 3.0, 2.5);
        let pts: Vec<Vec3> = (0..8).map(|i| r.rotate(&m.vertex(i)) + Vec3::new(1.0, 2.0, 3.0)).collect();
        let b = oriented_bounds_about_up(&pts, &Vec3::z()).unwrap();
        for (got, want) in b.extents.iter().zip([2.5, 3.0, 4.0]) {
            assert!((got - want).abs() < 1e-9, "{:?}", b.extents);
        }
        let want_center = r.rotate(&Vec3::new(2.0, 1.5, 1.25)) + Vec3::new(1.0, 2.0, 3.0);
        assert!((b.center - want_center).norm() < 1e-9);
        assert!((b.axes[0] - Vec3::z()).norm() < 1e-12);
        assert!(b.axes[2].dot(&r.rotate(&Vec3::x())).abs() > 1.0 - 1e-12);
    }

    #[test]
    fn views_are_inside_the_box_upright_and_avoid_unseen_points() {
        let m = room(4.0, 3.0, 2.5);
        let pts: Vec<Vec3> = (0..8).map(|i| m.vertex(i)).collect();
        let opts = DepthViewOptions { n_views: 200, ..Default::default() };
        let (views, rejected) = sample_views(&pts, &[], &opts, 3).unwrap();
        assert_eq!((views.len(), rejected), (200, 0));
        // Box: height 2.5·0.3 around z = 1.25 + 0.4; x in 2 ± 0.7·4/2, y in 1.5 ± 0.7·3/2.
        for v in &views {
            let o = v.translation;
            assert!(
                (o.z - 1.65).abs() <= 0.375 + 1e-9
                    && (o.x - 2.0).abs() <= 1.4 + 1e-9
                    && (o.y - 1.5).abs() <= 1.05 + 1e-9,
                "{o}"
            );
            // Image x axis is horizontal, image down has no upward component.
            let r = v.rotation.matrix();
            assert!(r.column(0).z.abs() < 1e-12 && r.column(1).z <= 1e-12);
        }
        // Deterministic.
        assert_eq!(sample_views(&pts, &[], &opts, 3).unwrap().0, views);
        // An unseen point in the middle of the floor: no accepted view may see it.
        let unseen = [Vec3::new(2.0, 1.5, 0.0)];
        let cam = opts.camera().unwrap();
        let (views, rejected) = sample_views(&pts, &unseen, &opts, 3).unwrap();
        assert!(rejected > 0 && views.len() == 200);
        assert!(views.iter().all(|v| project(CullRule::Frustum, &cam, &v.inverse(), &unseen[0]).is_none()));
    }

    #[test]
    fn one_view_of_a_shifted_wall_is_the_shift() {
        // Camera at the origin looking along +z at a wall z = 2 (covering the view); the
        // reconstruction's wall is at z = 2.03: every pixel errs by 3 cm.
        let wall = |z: f32| crate::sampling::tests::rect(-50.0, 50.0, -50.0, 50.0, z);
        let gt = MeshRaycaster::new(&wall(2.0)).unwrap();
        let rec = MeshRaycaster::new(&wall(2.03)).unwrap();
        let cam = DepthViewOptions::default().camera().unwrap();
        let (sum, n) = view_depth_sum(&gt, &rec, &cam, &Se3::identity(), DepthL1Pixels::GtValid).unwrap();
        assert_eq!(n, 250_000);
        assert!((sum / n as f64 - 0.03).abs() < 1e-6);
        // The reconstruction misses the wall entirely: the error is the gt depth, 2 m (ray z = 1).
        let elsewhere = MeshRaycaster::new(&crate::sampling::tests::rect(100.0, 101.0, 0.0, 1.0, 2.0)).unwrap();
        let (sum, n) = view_depth_sum(&gt, &elsewhere, &cam, &Se3::identity(), DepthL1Pixels::GtValid).unwrap();
        assert!((sum / n as f64 - 2.0).abs() < 1e-6);
    }

    #[test]
    fn identical_meshes_score_zero_and_a_missing_wall_does_not() {
        let m = room(4.0, 3.0, 2.5);
        let opts = DepthViewOptions { n_views: 20, size_px: 40, focal_px: 24.0, ..Default::default() };
        let same = depth_l1_views(&m, &m, &[], &opts, 1).unwrap();
        assert_eq!(same.depth_l1_cm, Some(0.0));
        assert_eq!(same.n_views_used, 20);
        let mut open = m.clone();
        open.faces.truncate(10);
        let r = depth_l1_views(&m, &open, &[], &opts, 1).unwrap();
        assert!(r.depth_l1_cm.unwrap() > 1.0, "{r:?}");
        // The per-view spread: its mean is Depth L1; views that miss the open wall score 0, so the
        // spread runs from 0 to more than the mean.
        let spread = r.per_view_cm.unwrap();
        assert_eq!(spread.n, r.n_views_used);
        assert!((spread.mean - r.depth_l1_cm.unwrap()).abs() < 1e-9);
        assert!(spread.min <= spread.median && spread.median <= spread.max && spread.max > spread.mean);
        assert_eq!(same.per_view_cm.unwrap().max, 0.0);
    }
}
