//! Submaps end to end (docs/model.md §Submaps): a camera walking down a corridor leaves its first
//! `auto` box, a new submap starts where it left, tracking and mapping go on in it, the mesh spans
//! both, and a run stopped after the hand-off resumes to the uninterrupted result bit for bit.

use crate::box_room::{BoxRoom, CORRIDOR};
use crate::pipeline::{assert_complete, metrics, out_dir, tiny_camera, tiny_config};
use s3slam_math::{Se3, Trajectory, Vec3};
use s3slam_slam::{NullObserver, SlamConfig, run};
use s3slam_synth::{FPS, look_rotation};

/// 40 frames sideways along the corridor, 0.12 m apart, facing its +y wall 2.5 m away.
pub fn corridor_walk() -> BoxRoom {
    walk((0..40).map(|i| 0.12 * i as f64))
}

/// The camera at `x = -1.5 + offset` for each offset, facing the corridor's +y wall.
fn walk(offsets: impl Iterator<Item = f64>) -> BoxRoom {
    let mut trajectory = Trajectory::default();
    let rotation = look_rotation(std::f64::consts::FRAC_PI_2, -0.25, 0.0);
    for (i, dx) in offsets.enumerate() {
        let position = Vec3::new(-1.5 + dx, -0.5, 1.3);
        trajectory.push(i as f64 / FPS, Se3::new(rotation, position));
    }
    BoxRoom { camera: tiny_camera(), trajectory, room: CORRIDOR }
}

/// Out along the corridor for 8 m and back to the start: the way back leaves the far submap's box
/// and returns over the first submap's keyframes.
pub fn there_and_back() -> BoxRoom {
    let out = (0..67).map(|i| 0.12 * i as f64);
    walk(out.clone().chain(out.rev()))
}

/// The tiny config with an `auto` box as small as the first view allows (side 2 × its farthest
/// depth), so that the walk leaves it within a few metres.
pub fn submap_config() -> SlamConfig {
    let mut cfg = tiny_config();
    cfg.scene.min_side_m = 1.0;
    cfg.validate().unwrap();
    cfg
}

#[test]
fn a_camera_leaving_its_box_starts_a_submap_and_the_run_goes_on() {
    let seq = corridor_walk();
    let dir = out_dir("submaps");
    let summary = run(&seq, &submap_config(), &dir, &mut NullObserver).unwrap();
    assert_complete(&dir);
    let m = metrics(&dir);
    let starts = m["submap_starts"].as_array().expect("submap_starts in metrics.json");
    assert!(!starts.is_empty(), "the walk leaves the first box");
    assert_eq!(m["submaps"].as_u64().unwrap() as usize, starts.len() + 1);
    let keyframes: Vec<u64> = std::fs::read_to_string(dir.join("keyframes.txt"))
        .unwrap()
        .lines()
        .filter(|l| !l.starts_with('#'))
        .filter_map(|l| l.split_whitespace().next()?.parse::<u64>().ok())
        .collect();
    let mut previous_max_x = f64::NEG_INFINITY;
    for s in starts {
        // Made when under 80 % of the view was inside the old box, at a keyframe of its own frame.
        let share = s["inside_fraction"].as_f64().unwrap();
        assert!((0.0..0.8).contains(&share), "{s}");
        let frame = s["frame"].as_u64().unwrap();
        assert!(frame > 0 && frame < 40, "{s}");
        // Each new box lies further down the corridor than the last.
        let max_x = s["scene_box_max"][0].as_f64().unwrap();
        assert!(max_x > previous_max_x, "{s}");
        previous_max_x = max_x;
        let k = s["keyframe"].as_u64().unwrap() as usize;
        assert!(k < keyframes.len(), "{s}");
    }
    // The camera never left every box: no frame is flagged outside one.
    for r in m["flagged"].as_array().unwrap() {
        assert!(r["flags"].as_array().unwrap().iter().all(|f| f["kind"] != "outside_scene_box"), "{r}");
    }
    let log = std::fs::read_to_string(dir.join("log.txt")).unwrap();
    assert!(log.contains("submap 2 starts here"), "{log}");
    // Tracking held across the hand-off, and the parameters of every submap are counted.
    let ate = summary.ate_rmse_m.unwrap();
    eprintln!("{} submaps, starts {starts:?}, ATE {ate} m", m["submaps"]);
    assert!(ate < 0.05, "ATE {ate} m");
    let one_field = {
        let mut c = submap_config();
        c.scene.submaps = false;
        let d = out_dir("submaps-off");
        run(&corridor_walk(), &c, &d, &mut NullObserver).unwrap();
        let mm = metrics(&d);
        let _ = std::fs::remove_dir_all(&d);
        assert_eq!(mm["submaps"], 1);
        assert!(mm["flagged"].as_array().unwrap().iter().any(|r| r["flags"][0]["kind"] == "outside_scene_box"));
        mm["param_count"].as_u64().unwrap()
    };
    // Each submap's box is sized by its own first view: the total is the first box's count plus the
    // count of a field in each later box.
    let later: u64 = starts
        .iter()
        .map(|s| {
            let corner = |key: &str| {
                Vec3::new(s[key][0].as_f64().unwrap(), s[key][1].as_f64().unwrap(), s[key][2].as_f64().unwrap())
            };
            let scene_box = s3slam_math::Aabb::new(corner("scene_box_min"), corner("scene_box_max"));
            s3slam_field::Field::new(submap_config().field, scene_box, 0).unwrap().param_count() as u64
        })
        .sum();
    assert_eq!(m["param_count"].as_u64().unwrap(), one_field + later);
    // With zero-initialised tables the stored parameters are those the samples reached: the active
    // submap's checkpoint holds part of the total, and the total is well under the tables' full size.
    let stored = m["stored_param_count"].as_u64().unwrap();
    let ck = s3slam_field::load_checkpoint(&dir.join("field.safetensors"), None).unwrap();
    let active = ck.field.stored_param_count() as u64;
    assert!(active > ck.field.decoder_param_count() as u64 && active < stored, "{active} of {stored}");
    assert!(2 * stored < m["param_count"].as_u64().unwrap(), "{stored} of {}", m["param_count"]);
    // The mesh covers the wall from the walk's start (the first submap) to its end (the last).
    let mesh = s3slam_io::read_ply(&dir.join("mesh.ply")).unwrap();
    let count = |keep: &dyn Fn(f32) -> bool| mesh.positions.iter().filter(|p| keep(p[0])).count();
    let (start, end) = (count(&|x| x < -1.2), count(&|x| x > 3.0));
    assert!(start > 100 && end > 100, "{start} and {end} of {} vertices at the ends", mesh.positions.len());
    // The folder keeps every submap's field, so it re-meshes to the run's own mesh.
    assert_remesh_matches_run(&dir);
    // A folder that lists no submap fields (as versions before that list wrote) is refused, saying why.
    let info_path = dir.join("run_info.json");
    let mut info: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&info_path).unwrap()).unwrap();
    info.as_object_mut().unwrap().remove("submap_fields");
    std::fs::write(&info_path, info.to_string()).unwrap();
    let e = s3slam_slam::SavedRun::load(&dir, None).err().expect("no submap fields listed").to_string();
    assert!(e.contains("run_info.json") && e.contains("lists none of their fields"), "{e}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_camera_turning_where_it_stands_keeps_its_submap() {
    // From the walk's first pose, the camera pans from the near wall to face down the corridor,
    // whose far end (10 m off) lies outside the first box: the view leaves the box, but the camera
    // has not, so no submap starts; the frames mostly outside are flagged instead.
    let mut trajectory = Trajectory::default();
    let position = Vec3::new(-1.5, -0.5, 1.3);
    for i in 0..40 {
        let yaw = std::f64::consts::FRAC_PI_2 * (1.0 - (i as f64 / 39.0));
        trajectory.push(i as f64 / FPS, Se3::new(look_rotation(yaw, -0.25, 0.0), position));
    }
    let seq = BoxRoom { camera: tiny_camera(), trajectory, room: CORRIDOR };
    let dir = out_dir("submaps-turn");
    let summary = run(&seq, &submap_config(), &dir, &mut NullObserver).unwrap();
    let m = metrics(&dir);
    assert_eq!(m["submaps"], 1, "{}", m["submap_starts"]);
    let outside: Vec<f64> = m["flagged"]
        .as_array()
        .unwrap()
        .iter()
        .flat_map(|r| r["flags"].as_array().unwrap().iter())
        .filter(|f| f["kind"] == "outside_scene_box")
        .map(|f| f["inside_fraction"].as_f64().unwrap())
        .collect();
    assert!(!outside.is_empty() && outside.iter().all(|&f| f < 0.5), "{outside:?}");
    let ate = summary.ate_rmse_m.unwrap();
    eprintln!("{} frames flagged outside the box, ATE {ate} m", outside.len());
    assert!(ate < 0.05, "ATE {ate} m");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn walking_back_to_the_start_closes_a_loop_and_moves_the_later_submaps() {
    let seq = there_and_back();
    let dir = out_dir("loop");
    let summary = run(&seq, &submap_config(), &dir, &mut NullObserver).unwrap();
    let m = metrics(&dir);
    let submaps = m["submaps"].as_u64().unwrap();
    assert!(submaps >= 3, "{submaps} submaps: {}", m["submap_starts"]);
    eprintln!("{submaps} submaps: {}", m["submap_starts"]);
    let loops = m["loops"].as_array().expect("revisit candidates judged");
    eprintln!("{submaps} submaps, loops {loops:?}, ATE {:?}", summary.ate_rmse_m);
    let accepted: Vec<&serde_json::Value> = loops.iter().filter(|l| l["accepted"] == true).collect();
    assert!(!accepted.is_empty(), "{loops:?}");
    assert_eq!(m["loops_accepted"].as_u64().unwrap() as usize, accepted.len());
    assert_eq!(m["loops_accepted"].as_u64().unwrap() + m["loops_rejected"].as_u64().unwrap(), loops.len() as u64);
    for l in loops {
        // Only submaps older than the previous one are searched, from the way back.
        assert!(l["frame"].as_u64().unwrap() >= 67, "{l}");
        assert!(l["distance_m"].as_f64().unwrap() <= 2.0, "{l}");
    }
    for l in &accepted {
        assert_eq!(l["decision"], "accepted");
        let f = |k: &str| l[k].as_f64().unwrap();
        // The default gate (docs/model.md §Loop closure).
        assert!(f("rmse_m") <= 0.02 && f("overlap_fraction") >= 0.3, "{l}");
        assert!(f("inlier_fraction") >= 0.7 * f("overlap_fraction") && f("conditioning") >= 0.01, "{l}");
    }
    let log = std::fs::read_to_string(dir.join("log.txt")).unwrap();
    assert!(log.contains("loop candidate") && log.contains("closed"), "{log}");
    // The pose graph holds the first submap: the world frame stays the first frame's, which the
    // run started at its ground-truth pose, so the loops moved it by rounding at most.
    let trajectory = s3slam_io::trajectory::read_tum(&dir.join("trajectory.txt")).unwrap();
    let first = seq.trajectory.poses[0].world_from_cam.inverse() * trajectory.poses[0].world_from_cam;
    assert!(first.translation.norm() < 1e-9 && first.rotation.angle() < 1e-9, "{first:?}");
    // The run stays accurate with loop closure, and not much worse than without. On this short walk the
    // difference is within run-to-run variation: 2.15 vs 2.96 cm with the one-pass renderer, 2.41 vs
    // 2.04 cm with colour skipped below a weight of 1e-3, 2.11 vs 2.31 cm once the gate refused the
    // two degenerate registrations along the corridor, 2.28 vs 2.31 cm with the first submap held
    // instead of the active one; the bound allows that spread.
    // The submaps the loop moved re-mesh from the folder where the run put them.
    assert_remesh_matches_run(&dir);
    let ate = summary.ate_rmse_m.unwrap();
    let mut off = submap_config();
    off.scene.loop_closure = false;
    let dir_off = out_dir("loop-off");
    let ate_off = run(&seq, &off, &dir_off, &mut NullObserver).unwrap().ate_rmse_m.unwrap();
    assert!(metrics(&dir_off)["loops"].is_null());
    eprintln!("ATE {ate} m with loop closure, {ate_off} m without");
    assert!(ate < 0.05 && ate <= ate_off * 1.25, "ATE {ate} with loops, {ate_off} without");
    let _ = std::fs::remove_dir_all(&dir);
    let _ = std::fs::remove_dir_all(&dir_off);
}

#[test]
fn with_the_poses_given_the_walk_back_closes_no_loop_and_keeps_the_truth() {
    // The walk back passes over the first submap's keyframes, where a tracked run closes a loop
    // (above). With the ground-truth poses there is no drift to close: a loop's correction would
    // be registration noise, and it would move the poses off the truth.
    let seq = there_and_back();
    let mut cfg = submap_config();
    cfg.run.gt_poses = true;
    let dir = out_dir("loop-gt-poses");
    run(&seq, &cfg, &dir, &mut NullObserver).unwrap();
    let m = metrics(&dir);
    assert!(m["submaps"].as_u64().unwrap() >= 3, "{}", m["submap_starts"]);
    assert!(m["loops"].as_array().is_none_or(|l| l.is_empty()), "{}", m["loops"]);
    assert_eq!(m["loops_accepted"].as_u64().unwrap_or(0), 0);
    let trajectory = s3slam_io::trajectory::read_tum(&dir.join("trajectory.txt")).unwrap();
    assert_eq!(trajectory.poses.len(), seq.trajectory.poses.len());
    for (est, truth) in trajectory.poses.iter().zip(&seq.trajectory.poses) {
        // trajectory.txt keeps 9 decimals.
        let d = truth.world_from_cam.inverse() * est.world_from_cam;
        assert!(d.translation.norm() < 1e-8 && d.rotation.angle() < 1e-8, "frame at {} s: {d:?}", est.timestamp);
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// Re-meshing the run folder `dir` (`s3slam mesh`) at the run's voxel size gives the run's
/// `mesh.ply`: same faces, vertices within 1e-5 m. Not bit for bit, since `keyframes.txt` stores the
/// poses to 1e-9.
fn assert_remesh_matches_run(dir: &std::path::Path) {
    let saved = s3slam_slam::SavedRun::load(dir, None).unwrap();
    let submaps = saved.submaps.len();
    assert!(submaps > 1, "{submaps} submaps");
    let first_keyframes: Vec<usize> = saved.submaps.iter().map(|s| s.keyframes.start).collect();
    assert_eq!(first_keyframes[0], 0);
    let voxel_m = saved.config.mesh.voxel_m;
    let remeshed = s3slam_slam::meshing::mesh_saved_run(saved, voxel_m).unwrap().mesh;
    let run_mesh = s3slam_io::read_ply(&dir.join("mesh.ply")).unwrap();
    assert!(run_mesh.num_faces() > 100, "{} faces", run_mesh.num_faces());
    assert_eq!(remeshed.faces, run_mesh.faces, "{submaps} submaps, first keyframes {first_keyframes:?}");
    let worst = remeshed
        .positions
        .iter()
        .zip(&run_mesh.positions)
        .map(|(a, b)| (0..3).map(|i| (a[i] - b[i]).abs()).fold(0.0f32, f32::max))
        .fold(0.0f32, f32::max);
    assert!(worst < 1e-5, "vertices {worst} m apart");
}
