//! Submaps and the loops closed between them (docs/model.md §Submaps, §Loop closure): the retired
//! submaps with their rigid corrections, the revisit search at each new keyframe, and the pose graph
//! over submap anchors whose solution moves whole submaps, fields and keyframes together.

use crate::keyframe::Keyframe;
use crate::loop_closure::{
    DepthView, LoopGate, LoopVerdict, Registration, RegistrationError, RegistrationOptions, register, verify,
};
use crate::model::SceneModel;
use s3slam_math::pose_graph::{PoseEdge, PoseGraph, PoseGraphError, PoseGraphOptions};
use s3slam_math::{Aabb, PinholeCamera, Se3, Vec3};
use serde::{Deserialize, Serialize};

/// A submap the camera has left: its box and field, kept for meshing and no longer trained.
pub struct Submap {
    /// Its box, in the world frame it was mapped in.
    pub scene_box: Aabb,
    /// Its field, in that frame.
    pub model: Box<dyn SceneModel>,
    /// Its first keyframe; its keyframes run up to the next submap's first.
    pub first_keyframe: usize,
    /// `world_from_mapped`: how loop closure has moved the submap since it was mapped (`None` until
    /// a loop moves it). Its keyframes' poses include it; its field answers at `correction⁻¹ · p`.
    pub correction: Option<Se3>,
    /// Where its frames measured surfaces, in the frame it was mapped in (meshing keeps cells near them).
    pub surface: Option<crate::surface_voxels::SurfaceVoxels>,
}

/// A revisit candidate is an older keyframe whose camera centre lies within this distance of the
/// new keyframe's, under the tracked poses. Metres: the drift budget of the gate (docs/model.md
/// §Loop closure) after about 60 m of path.
pub const SEARCH_RADIUS_M: f64 = 2.0;

/// ... and whose optical axis is within this angle of the new keyframe's (radians, about 35°), so
/// that the two views share most of what they see.
pub const SEARCH_MAX_ANGLE_RAD: f64 = 0.6;

/// Information of the edges between consecutive submaps (1 / (5 cm)², 1 / (0.02 rad)²) and of the
/// loop edges (1 / (1 cm)², 1 / (0.005 rad)²): a verified registration is trusted well above the
/// tracked path, so the graph spreads the loop's error along the chain of submaps.
pub const ODOMETRY_INFORMATION: (f64, f64) = (400.0, 2500.0);
/// See [`ODOMETRY_INFORMATION`].
pub const LOOP_INFORMATION: (f64, f64) = (1.0e4, 4.0e4);

/// An accepted loop: `from_to ≈ anchor_from⁻¹ · anchor_to`, between the anchors (first keyframes)
/// of two submaps, measured through the registered keyframes.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct LoopEdge {
    /// The older submap (the target keyframe's).
    pub from_submap: usize,
    /// The active submap at the time (the new keyframe's).
    pub to_submap: usize,
    /// The measured relative pose of the two anchors.
    #[serde(with = "crate::resume::exact_pose")]
    pub from_to: Se3,
}

/// The keyframe among `keyframes[..older_than]` nearest to `keyframes[source]` that passes the
/// search radius and angle, by distance plus 1 m per radian of axis angle. `None` if none does.
pub fn revisit_candidate(keyframes: &[Keyframe], source: usize, older_than: usize) -> Option<usize> {
    let s = keyframes.get(source)?;
    let axis = |k: &Keyframe| k.world_from_cam.rotation.rotate(&Vec3::z());
    let (centre, forward) = (s.world_from_cam.translation, axis(s));
    let mut best: Option<(f64, usize)> = None;
    for (t, kf) in keyframes.iter().enumerate().take(older_than.min(source)) {
        let distance = (kf.world_from_cam.translation - centre).norm();
        let angle = axis(kf).dot(&forward).clamp(-1.0, 1.0).acos();
        if distance > SEARCH_RADIUS_M || angle > SEARCH_MAX_ANGLE_RAD || kf.loop_depth.depth_m.is_empty() {
            continue;
        }
        let score = distance + angle;
        if best.is_none_or(|(b, _)| score < b) {
            best = Some((score, t));
        }
    }
    best.map(|(_, t)| t)
}

/// Registers keyframe `source` onto keyframe `target` from their tracked relative pose and judges
/// the result with `gate`; `path_length_m` is the tracked path between the two.
pub fn register_revisit(
    source: &Keyframe,
    target: &Keyframe,
    camera: &PinholeCamera,
    path_length_m: f64,
    gate: &LoopGate,
) -> Result<(Registration, LoopVerdict), RegistrationError> {
    let view = |k: &Keyframe, what: &'static str| {
        k.loop_depth.camera(camera).ok_or(RegistrationError::TooFewPoints { what, valid: 0, needed: 1 })
    };
    let (source_cam, target_cam) = (view(source, "source")?, view(target, "target")?);
    let source_view = DepthView { camera: &source_cam, depth_m: &source.loop_depth.depth_m };
    let target_view = DepthView { camera: &target_cam, depth_m: &target.loop_depth.depth_m };
    let tracked = target.world_from_cam.inverse() * source.world_from_cam;
    // Every sample: the loop depth is already about 160 columns wide.
    let options = RegistrationOptions { stride_px: 1, ..RegistrationOptions::default() };
    let registration = register(&source_view, &target_view, &tracked, &options)?;
    let verdict = verify(&registration, &tracked, path_length_m, gate);
    Ok((registration, verdict))
}

/// The loop edge of an accepted registration `target_from_source` between keyframes of submaps
/// `from_submap` (anchored at `target_anchor`) and `to_submap` (anchored at `source_anchor`).
pub fn loop_edge(
    from_submap: usize,
    to_submap: usize,
    target_anchor: &Se3,
    target: &Se3,
    source_anchor: &Se3,
    source: &Se3,
    target_from_source: &Se3,
) -> LoopEdge {
    // anchor_t⁻¹ · anchor_s = (anchor_t⁻¹ · kf_t) · (kf_t⁻¹ · kf_s) · (anchor_s⁻¹ · kf_s)⁻¹.
    let local_t = target_anchor.inverse() * *target;
    let local_s = source_anchor.inverse() * *source;
    LoopEdge { from_submap, to_submap, from_to: local_t * *target_from_source * local_s.inverse() }
}

/// New corrections for every submap after optimising the graph of their anchors: consecutive
/// submaps are tied by the relative pose of their anchors as tracked (`anchors` are the current
/// poses, `corrections` the current corrections, so `corrections[i]⁻¹ · anchors[i]` is the anchor
/// as tracked), and `loops` add the verified revisits. The first submap stays fixed, so the world
/// frame stays that of the first frame.
pub fn solve_corrections(anchors: &[Se3], corrections: &[Se3], loops: &[LoopEdge]) -> Result<Vec<Se3>, PoseGraphError> {
    let tracked: Vec<Se3> = anchors.iter().zip(corrections).map(|(a, c)| c.inverse() * *a).collect();
    let mut graph = PoseGraph::default();
    for a in anchors {
        graph.add_node(*a);
    }
    if let Some(first) = graph.fixed.first_mut() {
        *first = true;
    }
    let (wt, wr) = ODOMETRY_INFORMATION;
    for i in 1..tracked.len() {
        graph.edges.push(PoseEdge::new(i - 1, i, tracked[i - 1].inverse() * tracked[i], wt, wr));
    }
    let (wt, wr) = LOOP_INFORMATION;
    for l in loops {
        graph.edges.push(PoseEdge::new(l.from_submap, l.to_submap, l.from_to, wt, wr));
    }
    graph.optimise(&PoseGraphOptions::default())?;
    Ok(graph.poses.iter().zip(&tracked).map(|(p, t)| *p * t.inverse()).collect())
}

/// The axis-aligned box around `b` moved by `pose`.
pub fn moved_box(b: &Aabb, pose: &Se3) -> Aabb {
    let mut out = Aabb::empty();
    for corner in 0..8 {
        let pick = |axis: usize| if corner >> axis & 1 == 0 { b.min[axis] } else { b.max[axis] };
        out.grow(&pose.transform_point(&Vec3::new(pick(0), pick(1), pick(2))));
    }
    out
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use s3slam_math::{So3, Tangent6};

    fn pose(x: f64, y: f64, yaw: f64) -> Se3 {
        Se3::new(So3::exp(&Vec3::new(0.0, 0.0, yaw)), Vec3::new(x, y, 0.0))
    }

    fn close(a: &Se3, b: &Se3, tol: f64) -> bool {
        let d = a.inverse() * *b;
        d.translation.norm() < tol && d.rotation.angle() < tol
    }

    /// Three submaps anchored 1 m apart along x. A loop from submap 0 to 2 measures them 1.9 m
    /// apart, not 2. Submap 0 stays at x = 0; with chain weight w and loop weight L = 25 w
    /// (1e4 / 400), minimising w(x1 − 1)² + w(x2 − x1 − 1)² + L(x2 − 1.9)² gives x1 = x2 / 2 and
    /// 25.5 x2 = 48.5: submap 2 moves 2.5 / 25.5 = 0.098 m towards −x, submap 1 half that.
    #[test]
    fn a_loop_spreads_its_error_over_the_chain_of_submaps() {
        let anchors = [pose(0.0, 0.0, 0.0), pose(1.0, 0.0, 0.0), pose(2.0, 0.0, 0.0)];
        let id = [Se3::identity(); 3];
        let edge = LoopEdge { from_submap: 0, to_submap: 2, from_to: pose(1.9, 0.0, 0.0) };
        let c = solve_corrections(&anchors, &id, &[edge]).unwrap();
        assert!(close(&c[0], &Se3::identity(), 1e-12), "the first submap stays: {:?}", c[0]);
        let shift2 = -2.5 / 25.5;
        assert!((c[2].translation.x - shift2).abs() < 1e-6, "{:?}", c[2]);
        assert!((c[1].translation.x - shift2 / 2.0).abs() < 1e-6, "{:?}", c[1]);
        for k in &c {
            assert!(k.translation.y.abs() < 1e-9 && k.rotation.angle() < 1e-9);
        }
        // Applying the corrections to tracked anchors that already carry them changes nothing.
        let moved: Vec<Se3> = anchors.iter().zip(&c).map(|(a, k)| *k * *a).collect();
        let again = solve_corrections(&moved, &c, &[edge]).unwrap();
        for (a, b) in again.iter().zip(&c) {
            assert!(close(a, b, 1e-9));
        }
    }

    fn keyframe_at(world_from_cam: Se3, with_depth: bool) -> Keyframe {
        let loop_depth = crate::keyframe::LoopDepth {
            stride: 1,
            cols: 2,
            rows: 1,
            depth_m: if with_depth { vec![1.0, 1.0] } else { Vec::new() },
        };
        Keyframe {
            frame_index: 0,
            timestamp: 0.0,
            world_from_cam,
            best_loss: 0.0,
            loss_ema: 0.0,
            rays: Vec::new(),
            depth_limit: crate::test_support::depth_limit(1.0),
            loop_depth,
        }
    }

    #[test]
    fn the_candidate_is_the_nearest_older_keyframe_within_reach() {
        // Turned about the camera's y axis, so that the optical axis (camera z) turns.
        let turned = |x: f64, y: f64, angle: f64| Se3::new(So3::exp(&Vec3::new(0.0, angle, 0.0)), Vec3::new(x, y, 0.0));
        let kfs = vec![
            keyframe_at(pose(0.0, 0.0, 0.0), true),   // 0: 1.0 m away, same heading
            keyframe_at(pose(0.6, 0.0, 0.0), true),   // 1: 0.4 m away: the nearest
            keyframe_at(turned(1.0, 0.1, 1.2), true), // 2: right there, but turned 1.2 rad
            keyframe_at(pose(1.2, 0.0, 0.0), false),  // 3: near, without loop depth
            keyframe_at(pose(3.5, 0.0, 0.0), true),   // 4: 2.5 m away
            keyframe_at(pose(1.0, 0.0, 0.0), true),   // 5: the new keyframe
        ];
        assert_eq!(revisit_candidate(&kfs, 5, 5), Some(1));
        // Only keyframes before `older_than` are searched.
        assert_eq!(revisit_candidate(&kfs, 5, 1), Some(0));
        assert_eq!(revisit_candidate(&kfs, 5, 0), None);
        // Every keyframe older than keyframe 4 is more than 2 m from it.
        assert_eq!(revisit_candidate(&kfs, 4, 4), None);
    }

    #[test]
    fn without_loops_nothing_moves() {
        let anchors = [pose(0.0, 0.0, 0.0), pose(3.0, 1.0, 0.4), pose(5.0, -2.0, 1.0)];
        let c = solve_corrections(&anchors, &[Se3::identity(); 3], &[]).unwrap();
        assert!(c.iter().all(|k| close(k, &Se3::identity(), 1e-12)));
    }

    #[test]
    fn the_loop_edge_is_the_anchors_relative_pose_through_the_keyframes() {
        let (anchor_t, anchor_s) = (pose(0.0, 0.0, 0.1), pose(4.0, 1.0, 2.0));
        let kf_t = anchor_t * pose(0.3, -0.2, 0.05);
        let kf_s = anchor_s * pose(-0.5, 0.1, -0.3);
        let edge = loop_edge(0, 3, &anchor_t, &kf_t, &anchor_s, &kf_s, &(kf_t.inverse() * kf_s));
        assert!(close(&edge.from_to, &(anchor_t.inverse() * anchor_s), 1e-12));
        assert_eq!((edge.from_submap, edge.to_submap), (0, 3));
    }

    #[test]
    fn a_moved_box_holds_the_moved_corners() {
        let b = Aabb::new(Vec3::new(0.0, 0.0, 0.0), Vec3::new(2.0, 1.0, 1.0));
        let p = Se3::exp(&Tangent6::new(0.5, -0.2, 0.1, 0.0, 0.0, 0.7));
        let m = moved_box(&b, &p);
        for c in [Vec3::new(0.0, 0.0, 0.0), Vec3::new(2.0, 1.0, 1.0), Vec3::new(2.0, 0.0, 1.0)] {
            let q = p.transform_point(&c);
            assert!((0..3).all(|i| q[i] >= m.min[i] - 1e-12 && q[i] <= m.max[i] + 1e-12));
        }
    }
}
