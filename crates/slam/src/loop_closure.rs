//! Loop-closure verification (docs/model.md §Loop closure): point-to-plane ICP of one keyframe's depth
//! map against another's, with projective data association, and the gate that accepts a revisit only
//! when the registration is good and its correction of the tracked poses fits the drift they can have.

use s3slam_math::{Mat6, PinholeCamera, Se3, Tangent6, Vec3, hat};

/// Depth beyond this is not used: far points have the largest noise and, through doors, the least
/// reliable projective correspondences (a small rotation moves them most), metres.
pub const MAX_DEPTH_M: f64 = 10.0;
/// The largest translation and rotation of one ICP step (metres, radians).
const MAX_STEP_M: f64 = 0.02;
const MAX_STEP_RAD: f64 = 0.01;
/// Scale of the Huber weight on point-to-plane residuals, metres.
const HUBER_M: f64 = 0.01;

/// A depth map with its camera; 0 (or any non-finite or non-positive value) is no measurement.
#[derive(Clone, Copy, Debug)]
pub struct DepthView<'a> {
    /// The camera the depth belongs to.
    pub camera: &'a PinholeCamera,
    /// Row-major depth along z, metres, `camera.num_pixels()` of them.
    pub depth_m: &'a [f32],
}

impl DepthView<'_> {
    fn depth_at(&self, col: i64, row: i64) -> Option<f64> {
        let (w, h) = (self.camera.width as i64, self.camera.height as i64);
        if col < 0 || row < 0 || col >= w || row >= h {
            return None;
        }
        let d = self.depth_m[(row * w + col) as usize] as f64;
        (d.is_finite() && d > 0.0 && d <= MAX_DEPTH_M).then_some(d)
    }

    fn point_at(&self, col: i64, row: i64) -> Option<Vec3> {
        self.depth_at(col, row).map(|d| self.camera.backproject(col as f64, row as f64, d))
    }

    /// The point and unit normal (facing the camera) at a pixel, from its four neighbours; `None`
    /// where a neighbour is missing or lies across a depth step.
    fn point_and_normal(&self, col: i64, row: i64) -> Option<(Vec3, Vec3)> {
        let p = self.point_at(col, row)?;
        let (l, r) = (self.point_at(col - 1, row)?, self.point_at(col + 1, row)?);
        let (u, d) = (self.point_at(col, row - 1)?, self.point_at(col, row + 1)?);
        // A neighbour more than 5 % of the depth away lies across an occlusion edge.
        let step = 0.05 * p.z;
        if [l, r, u, d].iter().any(|q| (q.z - p.z).abs() > step) {
            return None;
        }
        let n = (r - l).cross(&(d - u));
        let len = n.norm();
        if len.is_nan() || len <= 0.0 {
            return None;
        }
        let n = n / len;
        Some((p, if n.dot(&p) > 0.0 { -n } else { n }))
    }

    fn check(&self, what: &str) -> Result<(), RegistrationError> {
        self.camera.validate().map_err(|e| RegistrationError::BadInput(format!("{what}: camera: {e}")))?;
        if self.depth_m.len() != self.camera.num_pixels() {
            return Err(RegistrationError::BadInput(format!(
                "{what}: {} depth values for a {}×{} camera",
                self.depth_m.len(),
                self.camera.width,
                self.camera.height
            )));
        }
        Ok(())
    }
}

/// What stops a registration.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum RegistrationError {
    /// Sizes that do not match, or a camera that cannot project.
    #[error("registration: {0}")]
    BadInput(String),
    /// A view has too few valid depth pixels to register.
    #[error("registration: the {what} view has {valid} valid depth points (at least {needed} needed)")]
    TooFewPoints { what: &'static str, valid: usize, needed: usize },
    /// The initial pose is not finite.
    #[error("registration: the initial pose is not finite")]
    NonFinitePose,
}

/// ICP settings.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RegistrationOptions {
    /// Gauss-Newton iterations at most, per stage of the gate schedule.
    pub max_iterations: usize,
    /// A pair farther apart than this (after the current estimate) is no correspondence, metres.
    pub max_pair_distance_m: f64,
    /// Use every `stride_px`-th source pixel in both directions.
    pub stride_px: usize,
    /// Stop once the update is below this (metres and radians).
    pub step_tolerance: f64,
}

impl Default for RegistrationOptions {
    fn default() -> Self {
        Self { max_iterations: 30, max_pair_distance_m: 0.1, stride_px: 2, step_tolerance: 1e-7 }
    }
}

/// The result of registering a source view onto a target view.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Registration {
    /// The estimated `target_cam_from_source_cam`.
    pub target_from_source: Se3,
    /// Fraction of the source's valid points with a target correspondence within
    /// `max_pair_distance_m` at the final estimate.
    pub inlier_fraction: f64,
    /// Fraction of the source's valid points that the target view could have seen at the final
    /// estimate: they project onto a target pixel with depth, and no more than
    /// `max_pair_distance_m` behind it (a point further behind is hidden from the target).
    pub overlap_fraction: f64,
    /// Root mean square point-to-plane distance over those correspondences, metres.
    pub rmse_m: f64,
    /// How well the inlier pairs pin the pose: the smallest eigenvalue of their mean
    /// point-to-plane information matrix, with rotations scaled by the pairs' mean depth so that
    /// all six directions are in metres. About 1/3 for normals spread evenly over all directions;
    /// near 0 when some motion (sliding along a wall or a corridor) leaves every residual unchanged.
    pub conditioning: f64,
    /// Iterations run.
    pub iterations: usize,
}

/// Source points (camera frame) used by the registration.
fn source_points(source: &DepthView, stride: usize) -> Vec<Vec3> {
    let (w, h) = (source.camera.width as i64, source.camera.height as i64);
    let stride = stride.max(1);
    let mut points = Vec::new();
    for row in (0..h).step_by(stride) {
        for col in (0..w).step_by(stride) {
            if let Some(p) = source.point_at(col, row) {
                points.push(p);
            }
        }
    }
    points
}

/// The target pixel (nearest) a point in the target camera's frame projects to, if inside the image.
fn target_pixel(target: &DepthView, q_target: &Vec3) -> Option<(i64, i64)> {
    let (u, v) = target.camera.project(q_target)?;
    target.camera.contains(u, v).then(|| (u.round() as i64, v.round() as i64))
}

/// The target correspondence of a source point at `target_from_source`: the target pixel it
/// projects to, with that pixel's point and normal.
fn correspond(target: &DepthView, q_target: &Vec3) -> Option<(Vec3, Vec3)> {
    let (col, row) = target_pixel(target, q_target)?;
    target.point_and_normal(col, row)
}

/// The point-to-plane residual `nᵀ(T p − q)` and its Jacobian with respect to a right perturbation
/// `T ← T · exp(δ)`, `δ = [ρ; φ]`: `[nᵀR, −nᵀR[p]×]`.
pub fn point_to_plane(target_from_source: &Se3, p_source: &Vec3, q_target: &Vec3, n_target: &Vec3) -> (f64, [f64; 6]) {
    let r = target_from_source.rotation.matrix();
    let e = n_target.dot(&(target_from_source.transform_point(p_source) - q_target));
    let nr = r.transpose() * n_target;
    let d_phi = -(hat(p_source).transpose() * nr);
    (e, [nr.x, nr.y, nr.z, d_phi.x, d_phi.y, d_phi.z])
}

/// Gate widths of the coarse-to-fine stages, as multiples of `max_pair_distance_m`.
const GATE_SCHEDULE: [f64; 3] = [4.0, 2.0, 1.0];

/// Point-to-plane Gauss-Newton iterations at one gate width, Huber-weighted; returns the count.
fn gauss_newton(
    points: &[Vec3],
    target: &DepthView,
    pose: &mut Se3,
    gate_m: f64,
    huber_m: f64,
    options: &RegistrationOptions,
) -> usize {
    let max_d2 = gate_m * gate_m;
    for iteration in 1..=options.max_iterations {
        let (mut h, mut g, mut pairs) = (Mat6::zeros(), Tangent6::zeros(), 0usize);
        for p in points {
            let q = pose.transform_point(p);
            let Some((qt, n)) = correspond(target, &q) else { continue };
            if (q - qt).norm_squared() > max_d2 {
                continue;
            }
            let (e, j) = point_to_plane(pose, p, &qt, &n);
            let j = Tangent6::from_row_slice(&j);
            let w = if e.abs() <= huber_m { 1.0 } else { huber_m / e.abs() };
            h += j * j.transpose() * w;
            g += j * (w * e);
            pairs += 1;
        }
        if pairs < 6 {
            return iteration;
        }
        let Some(chol) = h.cholesky() else { return iteration };
        let mut delta = chol.solve(&(-g));
        // A step along a weakly constrained direction (a wall seen head-on lets the camera slide
        // along it) can leap far on the first, poorly associated iterations: cap each step.
        let scale = (delta.fixed_rows::<3>(0).norm() / MAX_STEP_M).max(delta.fixed_rows::<3>(3).norm() / MAX_STEP_RAD);
        if scale > 1.0 {
            delta /= scale;
        }
        *pose = *pose * Se3::exp(&delta);
        if delta.amax() < options.step_tolerance {
            return iteration;
        }
    }
    options.max_iterations
}

/// Registers `source` onto `target` by point-to-plane Gauss-Newton from `initial` (an estimate of
/// `target_cam_from_source_cam`), re-associating projectively at every iteration.
pub fn register(
    source: &DepthView,
    target: &DepthView,
    initial: &Se3,
    options: &RegistrationOptions,
) -> Result<Registration, RegistrationError> {
    source.check("source")?;
    target.check("target")?;
    if !initial.is_finite() {
        return Err(RegistrationError::NonFinitePose);
    }
    const MIN_POINTS: usize = 64;
    let points = source_points(source, options.stride_px);
    if points.len() < MIN_POINTS {
        return Err(RegistrationError::TooFewPoints { what: "source", valid: points.len(), needed: MIN_POINTS });
    }
    let target_valid =
        target.depth_m.iter().filter(|d| d.is_finite() && **d > 0.0 && **d as f64 <= MAX_DEPTH_M).count();
    if target_valid < MIN_POINTS {
        return Err(RegistrationError::TooFewPoints { what: "target", valid: target_valid, needed: MIN_POINTS });
    }
    let mut pose = *initial;
    let mut iterations = 0;
    // Coarse to fine in the pair gate: a wide gate first, so that a start a few degrees off still
    // finds the right planes, then the given one. (A narrow gate from a poor start lets the pose
    // slide along the planes it sees head-on.)
    for widen in GATE_SCHEDULE {
        let (gate_m, huber_m) = (widen * options.max_pair_distance_m, widen * HUBER_M);
        iterations += gauss_newton(&points, target, &mut pose, gate_m, huber_m, options);
    }
    let measured = measure(&points, target, &pose, options.max_pair_distance_m);
    Ok(Registration {
        target_from_source: pose,
        inlier_fraction: measured.inliers as f64 / points.len() as f64,
        overlap_fraction: measured.overlap as f64 / points.len() as f64,
        rmse_m: measured.rmse_m,
        conditioning: measured.conditioning,
        iterations,
    })
}

/// What the final estimate's pairs say: see [`Registration`].
struct Measured {
    inliers: usize,
    overlap: usize,
    rmse_m: f64,
    conditioning: f64,
}

fn measure(points: &[Vec3], target: &DepthView, pose: &Se3, max_pair_distance_m: f64) -> Measured {
    let max_d2 = max_pair_distance_m * max_pair_distance_m;
    let (mut inliers, mut overlap, mut sq) = (0usize, 0usize, 0.0);
    let mut pairs: Vec<(Vec3, Vec3)> = Vec::new();
    for p in points {
        let q = pose.transform_point(p);
        let Some((col, row)) = target_pixel(target, &q) else { continue };
        if target.depth_at(col, row).is_some_and(|d| q.z <= d + max_pair_distance_m) {
            overlap += 1;
        }
        if let Some((qt, n)) = target.point_and_normal(col, row)
            && (q - qt).norm_squared() <= max_d2
        {
            inliers += 1;
            sq += n.dot(&(q - qt)).powi(2);
            pairs.push((*p, n));
        }
    }
    let rmse_m = if inliers > 0 { (sq / inliers as f64).sqrt() } else { f64::INFINITY };
    Measured { inliers, overlap, rmse_m, conditioning: conditioning(pose, &pairs) }
}

/// The smallest eigenvalue of the mean information matrix `Σ j̃ j̃ᵀ / n` of point-to-plane pairs
/// (source point, target normal), where `j̃` is [`point_to_plane`]'s Jacobian with its rotation
/// part divided by the pairs' mean depth; 0 for fewer than six pairs.
fn conditioning(pose: &Se3, pairs: &[(Vec3, Vec3)]) -> f64 {
    if pairs.len() < 6 {
        return 0.0;
    }
    let mean_depth = pairs.iter().map(|(p, _)| p.norm()).sum::<f64>() / pairs.len() as f64;
    let mut h = Mat6::zeros();
    for (p, n) in pairs {
        let (_, j) = point_to_plane(pose, p, &Vec3::zeros(), n);
        let mut j = Tangent6::from_row_slice(&j);
        for k in 3..6 {
            j[k] /= mean_depth;
        }
        h += j * j.transpose();
    }
    h /= pairs.len() as f64;
    h.symmetric_eigenvalues().min().max(0.0)
}

/// When a registered revisit is believed.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LoopGate {
    /// Least fraction of the source points the target view could have seen (`overlap_fraction`).
    pub min_overlap_fraction: f64,
    /// Least fraction of those overlapping points that must find a correspondence: points outside
    /// the target's view are no evidence either way, points inside it that find no partner are.
    pub min_inlier_fraction: f64,
    /// Largest point-to-plane RMSE, metres.
    pub max_rmse_m: f64,
    /// Least `conditioning`: below it, some direction of the pose is held by the start alone.
    pub min_conditioning: f64,
    /// The drift the tracked poses may have accumulated between the two keyframes, in translation:
    /// `drift_base_m + drift_per_m · path_length_m`.
    pub drift_base_m: f64,
    /// See `drift_base_m`.
    pub drift_per_m: f64,
    /// The same for rotation: `drift_base_rad + drift_rad_per_m · path_length_m`.
    pub drift_base_rad: f64,
    /// See `drift_base_rad`.
    pub drift_rad_per_m: f64,
}

impl Default for LoopGate {
    fn default() -> Self {
        Self {
            min_overlap_fraction: 0.3,
            min_inlier_fraction: 0.7,
            max_rmse_m: 0.02,
            min_conditioning: 0.01,
            drift_base_m: 0.1,
            drift_per_m: 0.03,
            drift_base_rad: 0.05,
            drift_rad_per_m: 0.005,
        }
    }
}

/// Why a revisit was rejected (or that it was accepted), with the numbers behind it.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum LoopDecision {
    /// The loop is believed.
    Accepted,
    /// Too few of the source points lie where the target view could see them.
    TooLittleOverlap,
    /// Too few of the overlapping points found a correspondence.
    TooFewInliers,
    /// The surfaces do not match closely enough.
    PoorFit,
    /// The pairs leave a direction of the pose unconstrained (a wall seen head-on, a corridor):
    /// the registration could have slid along it.
    Degenerate,
    /// The registration moves the tracked relative pose further than drift can explain: a
    /// different place that looks the same, or a registration that slid.
    CorrectionTooLarge,
}

impl LoopDecision {
    /// The name `metrics.json` records (docs/formats.md).
    pub fn name(self) -> &'static str {
        match self {
            LoopDecision::Accepted => "accepted",
            LoopDecision::TooLittleOverlap => "too_little_overlap",
            LoopDecision::TooFewInliers => "too_few_inliers",
            LoopDecision::PoorFit => "poor_fit",
            LoopDecision::Degenerate => "degenerate",
            LoopDecision::CorrectionTooLarge => "correction_too_large",
        }
    }
}

/// A judged revisit candidate.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LoopVerdict {
    /// The decision.
    pub decision: LoopDecision,
    /// Translation of the correction `tracked⁻¹ · registered`, metres.
    pub correction_m: f64,
    /// Its rotation angle, radians.
    pub correction_rad: f64,
}

/// Judges a registration against the tracked relative pose `tracked_target_from_source` of the same
/// two keyframes, which lie `path_length_m` apart along the tracked path.
pub fn verify(
    registration: &Registration,
    tracked_target_from_source: &Se3,
    path_length_m: f64,
    gate: &LoopGate,
) -> LoopVerdict {
    let correction = tracked_target_from_source.inverse() * registration.target_from_source;
    let (correction_m, correction_rad) = (correction.translation.norm(), correction.rotation.angle());
    // Each test is written so that NaN fails it.
    let r = registration;
    let overlaps = r.overlap_fraction >= gate.min_overlap_fraction;
    let enough_inliers = r.inlier_fraction >= gate.min_inlier_fraction * r.overlap_fraction;
    let fits = r.rmse_m <= gate.max_rmse_m;
    let constrained = r.conditioning >= gate.min_conditioning;
    let within_drift = correction_m <= gate.drift_base_m + gate.drift_per_m * path_length_m
        && correction_rad <= gate.drift_base_rad + gate.drift_rad_per_m * path_length_m;
    let decision = if !overlaps {
        LoopDecision::TooLittleOverlap
    } else if !enough_inliers {
        LoopDecision::TooFewInliers
    } else if !fits {
        LoopDecision::PoorFit
    } else if !constrained {
        LoopDecision::Degenerate
    } else if !within_drift {
        LoopDecision::CorrectionTooLarge
    } else {
        LoopDecision::Accepted
    };
    LoopVerdict { decision, correction_m, correction_rad }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use s3slam_math::{So3, TriMesh};
    use s3slam_mesh::MeshRaycaster;
    use std::sync::OnceLock;

    fn camera() -> PinholeCamera {
        PinholeCamera { width: 160, height: 120, fx: 131.25, fy: 131.25, cx: 79.5, cy: 59.5 }
    }

    fn floor() -> &'static MeshRaycaster {
        static FLOOR: OnceLock<MeshRaycaster> = OnceLock::new();
        FLOOR.get_or_init(|| {
            let mesh: TriMesh = s3slam_synth::procedural_floor(0);
            MeshRaycaster::new(&mesh).unwrap()
        })
    }

    fn view_depth(world_from_cam: &Se3) -> Vec<f32> {
        floor().render_depth(&camera(), world_from_cam)
    }

    fn perturb(pose: &Se3, xi: [f64; 6]) -> Se3 {
        *pose * Se3::exp(&Tangent6::from_row_slice(&xi))
    }

    #[test]
    fn the_point_to_plane_jacobian_matches_finite_differences() {
        let t = Se3::exp(&Tangent6::new(0.2, -0.4, 0.1, 0.3, -0.5, 0.2));
        let (p, q, n) = (Vec3::new(0.4, -0.3, 2.1), Vec3::new(0.1, 0.2, 1.8), Vec3::new(0.3, -0.2, -0.9).normalize());
        let (_, j) = point_to_plane(&t, &p, &q, &n);
        let h = 1e-6;
        for k in 0..6 {
            let mut d = [0.0; 6];
            d[k] = h;
            let plus = point_to_plane(&perturb(&t, d), &p, &q, &n).0;
            d[k] = -h;
            let minus = point_to_plane(&perturb(&t, d), &p, &q, &n).0;
            let num = (plus - minus) / (2.0 * h);
            assert!((num - j[k]).abs() < 1e-8, "component {k}: {num} vs {}", j[k]);
        }
    }

    /// Two views of the floor's first room 4 cm and 2° apart: ICP from the identity recovers their
    /// relative pose to a few millimetres.
    #[test]
    fn icp_recovers_a_small_offset_between_two_views() {
        let a = s3slam_synth::floor_pose(0.0);
        let b = perturb(&a, [0.03, -0.02, 0.015, 0.02, -0.025, 0.01]);
        let (da, db) = (view_depth(&a), view_depth(&b));
        let cam = camera();
        let target = DepthView { camera: &cam, depth_m: &da };
        let source = DepthView { camera: &cam, depth_m: &db };
        let reg = register(&source, &target, &Se3::identity(), &RegistrationOptions::default()).unwrap();
        let err = (a.inverse() * b).inverse() * reg.target_from_source;
        assert!(err.translation.norm() < 0.005 && err.rotation.angle() < 0.003, "{err:?} after {reg:?}");
        assert!(reg.inlier_fraction > 0.8 && reg.rmse_m < 0.005, "{reg:?}");
    }

    /// The lap's end (frame 1995, 0.15 m before the start pose) revisits its start: with the tracked relative pose off by 8 cm and 3° of
    /// drift, the registration finds the true one and the gate accepts it.
    #[test]
    fn a_true_revisit_is_found_and_accepted() {
        let start = s3slam_synth::floor_pose(0.0);
        let end = s3slam_synth::floor_pose(1995.0 / 30.0);
        let truth = start.inverse() * end;
        let tracked = perturb(&truth, [0.06, -0.04, 0.03, 0.03, 0.03, -0.03]);
        let (ds, de) = (view_depth(&start), view_depth(&end));
        let cam = camera();
        let target = DepthView { camera: &cam, depth_m: &ds };
        let source = DepthView { camera: &cam, depth_m: &de };
        let reg = register(&source, &target, &tracked, &RegistrationOptions::default()).unwrap();
        let err = truth.inverse() * reg.target_from_source;
        assert!(err.translation.norm() < 0.01 && err.rotation.angle() < 0.005, "{err:?} after {reg:?}");
        let verdict = verify(&reg, &tracked, 59.0, &LoopGate::default());
        assert_eq!(verdict.decision, LoopDecision::Accepted, "{verdict:?}");
        assert!(verdict.correction_m > 0.05, "the correction undoes the drift: {verdict:?}");
    }

    /// South rooms 1 and 2 are copies, 7.6 m apart. Seen from the same place in each, the views
    /// register perfectly onto each other from the identity, but the tracked poses say the
    /// keyframes are 7.6 m apart after 7.6 m of walking: the gate rejects the loop. Started from
    /// the tracked pose instead, the registration finds nothing to match.
    #[test]
    fn the_twin_rooms_do_not_make_a_loop() {
        let rooms = s3slam_synth::floor_rooms(0);
        let [a, b] = s3slam_synth::TWIN_ROOMS;
        let in_room = |room: &s3slam_synth::FloorRoom| {
            room.world_from_room * Se3::new(s3slam_synth::look_rotation(0.4, -0.1, 0.0), Vec3::new(-0.5, 0.3, 1.45))
        };
        let (pa, pb) = (in_room(&rooms[a]), in_room(&rooms[b]));
        let (da, db) = (view_depth(&pa), view_depth(&pb));
        let cam = camera();
        let target = DepthView { camera: &cam, depth_m: &da };
        let source = DepthView { camera: &cam, depth_m: &db };
        let tracked = pa.inverse() * pb;
        assert!((tracked.translation.norm() - 7.6).abs() < 1e-6);

        let by_looks = register(&source, &target, &Se3::identity(), &RegistrationOptions::default()).unwrap();
        assert!(by_looks.inlier_fraction > 0.9 && by_looks.rmse_m < 0.002, "identical rooms: {by_looks:?}");
        let verdict = verify(&by_looks, &tracked, 7.6, &LoopGate::default());
        assert_eq!(verdict.decision, LoopDecision::CorrectionTooLarge, "{verdict:?}");

        let by_pose = register(&source, &target, &tracked, &RegistrationOptions::default()).unwrap();
        let verdict = verify(&by_pose, &tracked, 7.6, &LoopGate::default());
        assert_ne!(verdict.decision, LoopDecision::Accepted, "{verdict:?}");
    }

    #[test]
    fn the_gate_names_each_reason() {
        let good = Registration {
            target_from_source: Se3::identity(),
            inlier_fraction: 0.45,
            overlap_fraction: 0.5,
            rmse_m: 0.01,
            conditioning: 0.3,
            iterations: 1,
        };
        let at =
            |x: f64| Registration { target_from_source: Se3::new(So3::identity(), Vec3::new(x, 0.0, 0.0)), ..good };
        let gate = LoopGate::default();
        let tracked = Se3::identity();
        let judge = |r: Registration| verify(&r, &tracked, 10.0, &gate).decision;
        // Budget after 10 m: 0.1 + 0.03 · 10 = 0.4 m.
        assert_eq!(judge(at(0.39)), LoopDecision::Accepted);
        assert_eq!(judge(at(0.41)), LoopDecision::CorrectionTooLarge);
        // 0.45 of all points is 90 % of a 0.5 overlap; 0.34 of them is 68 %, under 70 %.
        assert_eq!(judge(Registration { inlier_fraction: 0.34, ..good }), LoopDecision::TooFewInliers);
        assert_eq!(judge(Registration { inlier_fraction: 0.36, ..good }), LoopDecision::Accepted);
        assert_eq!(
            judge(Registration { overlap_fraction: 0.29, inlier_fraction: 0.29, ..good }),
            LoopDecision::TooLittleOverlap
        );
        assert_eq!(judge(Registration { rmse_m: 0.03, ..good }), LoopDecision::PoorFit);
        assert_eq!(judge(Registration { conditioning: 0.009, ..good }), LoopDecision::Degenerate);
        assert_eq!(judge(Registration { inlier_fraction: f64::NAN, ..good }), LoopDecision::TooFewInliers);
        assert_eq!(judge(Registration { overlap_fraction: f64::NAN, ..good }), LoopDecision::TooLittleOverlap);
        assert_eq!(judge(Registration { conditioning: f64::NAN, ..good }), LoopDecision::Degenerate);
    }

    /// Overlap counts the source points that land on a target pixel with depth, unless they lie
    /// more than the pair distance behind it; inliers need a target normal too.
    #[test]
    fn overlap_counts_what_the_target_could_see() {
        let cam = camera();
        let (w, h) = (cam.width as usize, cam.height as usize);
        let source_depth = vec![2.0f32; w * h];
        let points = source_points(&DepthView { camera: &cam, depth_m: &source_depth }, 1);
        // The target saw only the left 60 columns: the same wall, at the same pose.
        let left: Vec<f32> = (0..w * h).map(|i| if i % w < 60 { 2.0 } else { 0.0 }).collect();
        let m = measure(&points, &DepthView { camera: &cam, depth_m: &left }, &Se3::identity(), 0.1);
        assert_eq!(m.overlap, 60 * h);
        // A normal needs all four neighbours: not on the image border, nor on column 59.
        assert_eq!(m.inliers, 58 * (h - 2));
        assert!(m.rmse_m < 1e-9, "{}", m.rmse_m);
        // A target wall 0.5 m nearer hides the source's wall: no overlap and no inliers.
        let nearer = vec![1.5f32; w * h];
        let m = measure(&points, &DepthView { camera: &cam, depth_m: &nearer }, &Se3::identity(), 0.1);
        assert_eq!((m.overlap, m.inliers), (0, 0));
        // A target wall 0.5 m further was in view of every source point, which found no partner there.
        let further = vec![2.5f32; w * h];
        let m = measure(&points, &DepthView { camera: &cam, depth_m: &further }, &Se3::identity(), 0.1);
        assert_eq!((m.overlap, m.inliers), (w * h, 0));
    }

    /// One wall seen head-on leaves the camera free to slide along it (conditioning 0); two walls
    /// and the floor of a room corner pin every direction. Scaling the scene leaves the value
    /// unchanged, since rotations are measured at the pairs' mean depth.
    #[test]
    fn conditioning_finds_the_free_directions() {
        let grid = |f: &dyn Fn(f64, f64) -> (Vec3, Vec3)| -> Vec<(Vec3, Vec3)> {
            (0..20)
                .flat_map(|a| (0..20).map(move |b| (2.0 * a as f64 / 19.0 - 1.0, 2.0 * b as f64 / 19.0 - 1.0)))
                .map(|(a, b)| f(a, b))
                .collect()
        };
        let wall = grid(&|a, b| (Vec3::new(a, b, 2.0), Vec3::new(0.0, 0.0, -1.0)));
        assert!(conditioning(&Se3::identity(), &wall) < 1e-12);
        let mut corner = wall.clone();
        corner.extend(grid(&|a, b| (Vec3::new(-1.2, a, 2.0 + b), Vec3::new(1.0, 0.0, 0.0))));
        corner.extend(grid(&|a, b| (Vec3::new(a, 1.2, 2.0 + b), Vec3::new(0.0, -1.0, 0.0))));
        let c = conditioning(&Se3::identity(), &corner);
        assert!(c > 2.0 * LoopGate::default().min_conditioning, "{c}");
        let scaled: Vec<(Vec3, Vec3)> = corner.iter().map(|(p, n)| (*p * 3.0, *n)).collect();
        assert!((conditioning(&Se3::identity(), &scaled) - c).abs() < 1e-12 * c.max(1.0));
        assert_eq!(conditioning(&Se3::identity(), &corner[..5]), 0.0, "too few pairs");
    }

    #[test]
    fn bad_views_are_errors() {
        let cam = camera();
        let depth = vec![1.0f32; cam.num_pixels()];
        let good = DepthView { camera: &cam, depth_m: &depth };
        let short = DepthView { camera: &cam, depth_m: &depth[..10] };
        let opts = RegistrationOptions::default();
        assert!(register(&short, &good, &Se3::identity(), &opts).unwrap_err().to_string().contains("source"));
        let empty = vec![0.0f32; cam.num_pixels()];
        let none = DepthView { camera: &cam, depth_m: &empty };
        assert!(matches!(
            register(&good, &none, &Se3::identity(), &opts),
            Err(RegistrationError::TooFewPoints { what: "target", valid: 0, .. })
        ));
        let mut nan = Se3::identity();
        nan.translation.x = f64::NAN;
        assert_eq!(register(&good, &good, &nan, &opts), Err(RegistrationError::NonFinitePose));
    }
}
