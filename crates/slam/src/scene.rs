//! Scene-box geometry (docs/model.md §Scene box, §Meshing): the `auto` box from the first frame, the
//! share of a frame's view that lies inside the box, and the tight box around everything the keyframes
//! observed, which bounds marching cubes.

use crate::config::{AutoCenter, SceneConfig};
use crate::keyframe::Keyframe;
use s3slam_io::Frame;
use s3slam_io::frame::is_valid_depth;
use s3slam_math::{Aabb, PinholeCamera, Se3, Vec3};

/// An `auto` box for `frame` under `world_from_cam` (docs/model.md §Scene box): a cube centred on the
/// camera or on the centre of the bounding box of the back-projected valid points (`center`), with side
/// `max(2 × the scene.auto_depth_quantile of the valid depths, scene.min_side_m)`. The first box is
/// centred by `scene.auto_center`, a submap's always on its view (§Submaps). `None` when the frame has
/// no valid depth.
pub fn auto_scene_box(
    frame: &Frame,
    cam: &PinholeCamera,
    world_from_cam: &Se3,
    center: AutoCenter,
    scene: &SceneConfig,
    depth_max_m: f32,
) -> Option<Aabb> {
    let w = frame.width as usize;
    let (mut depths_m, mut points_box) = (Vec::new(), Aabb::empty());
    for (i, &d) in frame.depth_m.iter().enumerate() {
        if !is_valid_depth(d, depth_max_m) {
            continue;
        }
        depths_m.push(d);
        if center == AutoCenter::View {
            let p_cam = cam.backproject((i % w) as f64, (i / w) as f64, d as f64);
            points_box.grow(&world_from_cam.transform_point(&p_cam));
        }
    }
    if depths_m.is_empty() {
        return None;
    }
    let center = match center {
        AutoCenter::Camera => world_from_cam.translation,
        AutoCenter::View => points_box.center(),
    };
    // Nearest rank: the quantile is one of the depths, and 1 gives the farthest.
    let rank = ((depths_m.len() - 1) as f64 * scene.auto_depth_quantile).round() as usize;
    let (_, &mut depth_m, _) = depths_m.select_nth_unstable_by(rank, f32::total_cmp);
    Some(Aabb::cube(center, (2.0 * depth_m as f64).max(scene.min_side_m)))
}

/// Below this share of a frame's valid depth points inside the scene box the frame is flagged
/// `OutsideSceneBox`: the field has no features outside the box, so that part of the view is neither
/// tracked against nor mapped. Half the view is where tracking starts to lean on too little of it.
pub const MIN_INSIDE_FRACTION: f64 = 0.5;

/// With submaps, below this share a new submap starts (docs/model.md §Submaps). Earlier than the
/// flag: on the floor scene, with the hand-off at one half, the pose slid from 5 to 50 cm off in the
/// 20 frames before one hand-off, as the far wall of the view left the box. 0.8 was chosen on that
/// scene (`crates/slam/NOTES.md`, "Submaps and loop closure").
pub const SUBMAP_MIN_INSIDE_FRACTION: f64 = 0.8;

/// ... and only once the camera is at least this share of the active box's largest side away from
/// the submap's first keyframe. A camera that turns where it stands to look at far surfaces has not
/// left the region its field covers; a new field there would start over in the same place (the TUM
/// fr1/rpy head travels 0.13 m, 0.02 of its 7 m box). A walking camera leaves a box centred on it
/// soon: on the floor scene the first view is under 0.8 inside after 1.25 m, 0.08 of its 14.8 m box
/// (`crates/slam/NOTES.md`, "The first box around the camera").
pub const SUBMAP_MIN_TRAVEL_SIDES: f64 = 0.1;

/// The share of `frame`'s valid depth points, back-projected under `world_from_cam`, that lie inside
/// `scene_box`, over every `stride`-th pixel of every `stride`-th row. `None` without valid depth there.
pub fn inside_fraction(
    frame: &Frame,
    cam: &PinholeCamera,
    world_from_cam: &Se3,
    scene_box: &Aabb,
    depth_max_m: f32,
    stride: usize,
) -> Option<f64> {
    let (w, h) = (frame.width as usize, frame.height as usize);
    let stride = stride.max(1);
    let (mut valid, mut inside) = (0usize, 0usize);
    for row in (0..h).step_by(stride) {
        for col in (0..w).step_by(stride) {
            let d = frame.depth_m[row * w + col];
            if !is_valid_depth(d, depth_max_m) {
                continue;
            }
            valid += 1;
            let p_cam = cam.backproject(col as f64, row as f64, d as f64);
            inside += usize::from(scene_box.contains(&world_from_cam.transform_point(&p_cam)));
        }
    }
    (valid > 0).then(|| inside as f64 / valid as f64)
}

/// The box around the keyframes' stored rays with valid depth, back-projected with the keyframes'
/// current poses (moved by `mapped_from_world` when given: a submap's frame), padded by `pad_m` and
/// clipped to `scene_box`. `None` without such a ray.
pub fn observed_bounds(
    keyframes: &[Keyframe],
    mapped_from_world: Option<&Se3>,
    cam: &PinholeCamera,
    scene_box: &Aabb,
    pad_m: f64,
    depth_max_m: f32,
) -> Option<Aabb> {
    let mut b = Aabb::empty();
    for kf in keyframes {
        let pose = mapped_from_world.map_or(kf.world_from_cam, |m| *m * kf.world_from_cam);
        for r in kf.rays.iter().filter(|r| is_valid_depth(r.depth_m, depth_max_m)) {
            let p_cam = cam.backproject(r.col as f64, r.row as f64, r.depth_m as f64);
            b.grow(&pose.transform_point(&p_cam));
        }
    }
    if !b.is_valid() {
        return None;
    }
    let padded = b.padded(pad_m);
    let clipped = Aabb::new(padded.min.sup(&scene_box.min), padded.max.inf(&scene_box.max));
    let positive = (0..3).all(|i| clipped.max[i] > clipped.min[i]);
    positive.then_some(clipped)
}

/// The corners of a box as arrays (for logs and metrics).
pub fn corners(b: &Aabb) -> ([f64; 3], [f64; 3]) {
    let v = |p: &Vec3| [p.x, p.y, p.z];
    (v(&b.min), v(&b.max))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::KeyframeStore;
    use s3slam_math::{Rng, So3};

    fn wall(depth: f32) -> (Frame, PinholeCamera) {
        let cam = PinholeCamera::new(40, 30, 20.0, 20.0, 19.5, 14.5).unwrap();
        let mut depth_m = vec![depth; 1200];
        depth_m[0] = 0.0; // one hole: ignored
        let frame = Frame {
            index: 0,
            timestamp: 0.0,
            width: 40,
            height: 30,
            rgb: vec![[0; 3]; 1200],
            depth_m,
            world_from_cam_gt: None,
        };
        (frame, cam)
    }

    #[test]
    fn auto_box_by_hand() {
        // A fronto-parallel wall at 2 m: points span x ∈ 2·[−19.5, 19.5]/20, y ∈ 2·[−14.5, 14.5]/20,
        // z = 2, so the view's centre is (0, 0, 2); side max(2·2, 3) = 4, or the 12 m floor.
        let (frame, cam) = wall(2.0);
        let view =
            |min_side_m, auto_depth_quantile| SceneConfig { auto_depth_quantile, min_side_m, ..SceneConfig::default() };
        let b = auto_scene_box(&frame, &cam, &Se3::identity(), AutoCenter::View, &view(3.0, 1.0), 10.0).unwrap();
        assert!((b.center() - Vec3::new(0.0, 0.0, 2.0)).norm() < 1e-12);
        assert!((b.largest_side() - 4.0).abs() < 1e-12);
        let b = auto_scene_box(&frame, &cam, &Se3::identity(), AutoCenter::View, &view(12.0, 1.0), 10.0).unwrap();
        assert!((b.largest_side() - 12.0).abs() < 1e-12);
        // Moved camera: the centre moves with the pose; centred on the camera it sits at the camera.
        let pose = Se3::new(So3::identity(), Vec3::new(1.0, 2.0, 3.0));
        let b = auto_scene_box(&frame, &cam, &pose, AutoCenter::View, &view(3.0, 1.0), 10.0).unwrap();
        assert!((b.center() - Vec3::new(1.0, 2.0, 5.0)).norm() < 1e-12);
        let b = auto_scene_box(&frame, &cam, &pose, AutoCenter::Camera, &view(3.0, 1.0), 10.0).unwrap();
        assert!((b.center() - Vec3::new(1.0, 2.0, 3.0)).norm() < 1e-12);
        let (empty, _) = wall(0.0);
        assert!(auto_scene_box(&empty, &cam, &Se3::identity(), AutoCenter::View, &view(3.0, 1.0), 10.0).is_none());
    }

    #[test]
    fn auto_box_depth_quantile_by_hand() {
        // 1199 valid pixels: 1187 at 2 m and 12 at 5 m (a window). The 0.99 quantile's rank is
        // round(1198 · 0.99) = 1186, a 2 m pixel: side 4. Quantile 1 takes the 5 m: side 10.
        let (mut frame, cam) = wall(2.0);
        for d in &mut frame.depth_m[1188..] {
            *d = 5.0;
        }
        let scene = |auto_depth_quantile| SceneConfig { auto_depth_quantile, min_side_m: 3.0, ..Default::default() };
        let side = |q| {
            auto_scene_box(&frame, &cam, &Se3::identity(), AutoCenter::Camera, &scene(q), 10.0).unwrap().largest_side()
        };
        assert_eq!(side(0.99), 4.0);
        assert_eq!(side(1.0), 10.0);
        // Rank 1187 (quantile 1187/1198) is the first 5 m pixel.
        assert_eq!(side(1187.0 / 1198.0), 10.0);
        assert_eq!(side(1186.4 / 1198.0), 4.0);
    }

    #[test]
    fn inside_fraction_counts_the_wall_points_in_the_box() {
        // The 2 m wall: column c lies at x = 2·(c − 19.5)/20, so columns 20..40 have x > 0. A box
        // holding x > 0 holds 20 of 40 columns; the hole (pixel 0, column 0) is not counted.
        let (frame, cam) = wall(2.0);
        let right = Aabb::new(Vec3::new(0.0, -5.0, 0.0), Vec3::new(5.0, 5.0, 5.0));
        let f = inside_fraction(&frame, &cam, &Se3::identity(), &right, 10.0, 1).unwrap();
        assert_eq!(f, 600.0 / 1199.0);
        // Every other pixel of every other row: columns 0, 2, .., 38 (10 of 20 with x > 0), rows
        // 0, 2, .., 28, less the hole.
        let f = inside_fraction(&frame, &cam, &Se3::identity(), &right, 10.0, 2).unwrap();
        assert_eq!(f, 150.0 / 299.0);
        // Moved 3 m to the right the whole wall is inside; 10 m up none of it.
        let pose = Se3::new(So3::identity(), Vec3::new(3.0, 0.0, 0.0));
        assert_eq!(inside_fraction(&frame, &cam, &pose, &right, 10.0, 1), Some(1.0));
        let pose = Se3::new(So3::identity(), Vec3::new(0.0, 10.0, 0.0));
        assert_eq!(inside_fraction(&frame, &cam, &pose, &right, 10.0, 1), Some(0.0));
        let (empty, _) = wall(0.0);
        assert_eq!(inside_fraction(&empty, &cam, &Se3::identity(), &right, 10.0, 1), None);
    }

    #[test]
    fn observed_bounds_cover_the_stored_points_and_clip_to_the_box() {
        let (frame, cam) = wall(2.0);
        let mut store = KeyframeStore::new();
        store.add(&frame, Se3::identity(), 1.0, crate::RayBudget::fraction(1.0), &mut Rng::new(0)).unwrap();
        let scene = Aabb::cube(Vec3::new(0.0, 0.0, 2.0), 12.0);
        let b = observed_bounds(store.keyframes(), None, &cam, &scene, 0.1, 10.0).unwrap();
        assert!((b.min.z - 1.9).abs() < 1e-6 && (b.max.z - 2.1).abs() < 1e-6);
        assert!((b.max.x - (2.0 * 19.5 / 20.0 + 0.1)).abs() < 1e-6);
        let small = Aabb::new(Vec3::new(-0.5, -0.5, 0.0), Vec3::new(0.5, 0.5, 2.05));
        let c = observed_bounds(store.keyframes(), None, &cam, &small, 0.1, 10.0).unwrap();
        assert_eq!(c.max.z, 2.05);
        assert_eq!(c.min.x, -0.5);
    }
}
