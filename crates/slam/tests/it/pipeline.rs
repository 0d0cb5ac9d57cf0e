//! End-to-end runs of the pipeline on a tiny analytic room (80×60 pixels, reduced field and
//! iteration counts so each run takes seconds): the run folder is complete and self-consistent,
//! the same seed gives the same trajectory, and faults get their defined behaviour (leading frames
//! without depth skipped, a depth dropout keeps the constant-velocity pose, a jump is flagged).

use crate::box_room::BoxRoom;
use s3slam_io::{Dataset, Frame, IoError};
use s3slam_math::{PinholeCamera, Se3, So3, Trajectory, Vec3};
use s3slam_slam::{NullObserver, RunObserver, SlamConfig, run};
use s3slam_synth::default_trajectory;
use std::path::{Path, PathBuf};

pub fn tiny_camera() -> PinholeCamera {
    PinholeCamera { width: 80, height: 60, fx: 65.625, fy: 65.625, cx: 39.5, cy: 29.5 }
}

pub fn sequence(trajectory: Trajectory) -> BoxRoom {
    BoxRoom { camera: tiny_camera(), trajectory, room: crate::box_room::ROOM }
}

/// The files every complete run folder holds (docs/formats.md §Run folder).
pub const RUN_FILES: [&str; 7] =
    ["config.toml", "trajectory.txt", "keyframes.txt", "mesh.ply", "field.safetensors", "metrics.json", "log.txt"];

/// Asserts that `dir` holds a complete run folder.
pub fn assert_complete(dir: &Path) {
    for f in RUN_FILES {
        assert!(dir.join(f).is_file(), "{f} missing in {}", dir.display());
    }
}

/// Small enough to run in seconds, large enough to track a few frames.
pub fn tiny_config() -> SlamConfig {
    let mut c = SlamConfig::default();
    c.field.levels = 8;
    c.field.log2_table_size = 14;
    c.field.finest_cell_m = 0.04;
    c.render.samples_per_ray = 24;
    c.tracking.iters = 8;
    c.tracking.rays = 256;
    c.tracking.border_px = 4;
    c.mapping.iters = 4;
    c.mapping.rays = 512;
    c.mapping.first_frame_iters = 100;
    // Enough to exercise the final refinement everywhere (resume included) at a tenth of its cost.
    c.mapping.final_iters = 30;
    c.mesh.voxel_m = 0.05;
    c.validate().unwrap();
    c
}

pub fn out_dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("s3slam-it-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

/// A dataset whose frames pass through `edit(index, frame)` on the way out: faults on demand.
pub struct EditedFrames<D, F> {
    pub inner: D,
    /// Appended to the inner dataset's name.
    pub what: &'static str,
    pub edit: F,
}

impl<D: Dataset, F: Fn(usize, &mut Frame) + Send + Sync> Dataset for EditedFrames<D, F> {
    fn name(&self) -> String {
        format!("{} {}", self.inner.name(), self.what)
    }
    fn len(&self) -> usize {
        self.inner.len()
    }
    fn camera(&self) -> PinholeCamera {
        self.inner.camera()
    }
    fn frame(&self, index: usize) -> Result<Frame, IoError> {
        let mut f = self.inner.frame(index)?;
        (self.edit)(index, &mut f);
        Ok(f)
    }
}

/// `inner` with all depth gone from the frames listed in `zero_depth`.
pub fn depth_dropout<D: Dataset>(inner: D, zero_depth: Vec<usize>) -> impl Dataset {
    let edit = move |index: usize, f: &mut Frame| {
        if zero_depth.contains(&index) {
            f.depth_m.fill(0.0);
        }
    };
    EditedFrames { inner, what: "with depth dropouts", edit }
}

#[derive(Default)]
struct Recorder {
    frames: Vec<usize>,
    started: Option<usize>,
}

impl RunObserver for Recorder {
    fn on_start(&mut self, total: usize) {
        self.started = Some(total);
    }
    fn on_frame(&mut self, p: &s3slam_slam::FrameProgress) {
        self.frames.push(p.frame_index);
    }
}

pub fn metrics(dir: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(dir.join("metrics.json")).unwrap()).unwrap()
}

#[test]
fn clean_run_writes_a_complete_run_folder_and_is_deterministic() {
    let seq = sequence(default_trajectory(8));
    let cfg = tiny_config();
    let dir = out_dir("clean");
    let mut rec = Recorder::default();
    let summary = run(&seq, &cfg, &dir, &mut rec).unwrap();
    assert_complete(&dir);
    assert_eq!(rec.started, Some(8));
    assert_eq!(rec.frames, (0..8).collect::<Vec<_>>());
    // The written config is the resolved one.
    let back = SlamConfig::load(Some(&dir.join("config.toml")), &[]).unwrap();
    assert_eq!(back, cfg);
    let traj = s3slam_io::trajectory::read_tum(&dir.join("trajectory.txt")).unwrap();
    assert_eq!(traj.len(), 8);
    let m = metrics(&dir);
    for key in [
        "frames",
        "keyframes",
        "param_bytes",
        "peak_rss_bytes",
        "time_per_frame_s",
        "ate_rmse_m",
        "timings",
        "tracking",
    ] {
        assert!(!m[key].is_null(), "metrics.json lacks {key}");
    }
    assert_eq!(m["frames"], 8);
    assert!(m["keyframes"].as_u64().unwrap() >= 1);
    assert_eq!(m["tracking"].as_array().unwrap().len(), 7);
    let ate = summary.ate_rmse_m.unwrap();
    assert!(ate < 0.05, "ATE {ate} m on 8 easy frames");
    let mesh = s3slam_io::read_ply(&dir.join("mesh.ply")).unwrap();
    assert!(mesh.num_faces() > 100, "{} faces", mesh.num_faces());
    assert_eq!(mesh.colors.len(), mesh.num_vertices());
    // Same seed, same trajectory (bit for bit in the file).
    let dir2 = out_dir("clean-again");
    let _ = run(&seq, &cfg, &dir2, &mut NullObserver).unwrap();
    let a = std::fs::read_to_string(dir.join("trajectory.txt")).unwrap();
    let b = std::fs::read_to_string(dir2.join("trajectory.txt")).unwrap();
    assert_eq!(a, b);
    let _ = std::fs::remove_dir_all(&dir);
    let _ = std::fs::remove_dir_all(&dir2);
}

#[test]
fn missing_depth_is_skipped_at_the_start_and_bridged_later() {
    let seq = depth_dropout(sequence(default_trajectory(8)), vec![0, 1, 5]);
    let mut cfg = tiny_config();
    cfg.mapping.first_frame_iters = 40;
    let dir = out_dir("dropout");
    let summary = run(&seq, &cfg, &dir, &mut NullObserver).unwrap();
    assert_eq!(summary.frames, 6, "frames 0 and 1 have no pose");
    let m = metrics(&dir);
    let skipped: Vec<u64> =
        m["skipped_frames"].as_array().unwrap().iter().map(|r| r["frame"].as_u64().unwrap()).collect();
    assert_eq!(skipped, vec![0, 1]);
    assert!(m["skipped_frames"][0]["reason"].as_str().unwrap().contains("no valid depth"), "{}", m["skipped_frames"]);
    let flagged = m["flagged"].as_array().unwrap();
    let f5 = flagged.iter().find(|r| r["frame"] == 5).expect("frame 5 flagged");
    assert_eq!(f5["flags"][0]["kind"], "no_depth");
    let traj = s3slam_io::trajectory::read_tum(&dir.join("trajectory.txt")).unwrap();
    assert_eq!(traj.len(), 6);
    assert!((traj.poses[0].timestamp - 2.0 / 30.0).abs() < 1e-6, "first row is frame 2");
    let log = std::fs::read_to_string(dir.join("log.txt")).unwrap();
    assert!(log.contains("frame 0: skipped") && log.contains("frame 5:"), "{log}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_sequence_without_depth_is_a_clear_error() {
    let seq = depth_dropout(sequence(default_trajectory(3)), vec![0, 1, 2]);
    let dir = out_dir("nodepth");
    let err = run(&seq, &tiny_config(), &dir, &mut NullObserver).unwrap_err();
    assert!(err.to_string().contains("valid depth"), "{err}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_trajectory_jump_is_flagged() {
    // The camera teleports 0.4 m sideways and turns 35° between frames 4 and 5.
    let mut traj = default_trajectory(8);
    let jump = Se3::new(So3::exp(&Vec3::new(0.0, 0.0, 35f64.to_radians())), Vec3::new(0.4, 0.0, 0.0));
    for p in traj.poses.iter_mut().skip(5) {
        p.world_from_cam = jump * p.world_from_cam;
    }
    let seq = sequence(traj);
    let dir = out_dir("jump");
    let summary = run(&seq, &tiny_config(), &dir, &mut NullObserver).unwrap();
    assert_complete(&dir);
    assert!(summary.flagged_frames >= 1);
    let m = metrics(&dir);
    let flagged = m["flagged"].as_array().unwrap();
    let f5 = flagged.iter().find(|r| r["frame"] == 5).unwrap_or_else(|| panic!("frame 5 not flagged: {flagged:?}"));
    let kind = f5["flags"][0]["kind"].as_str().unwrap();
    assert!(kind == "loss_jump" || kind == "trajectory_jump", "{kind}");
    assert!(flagged.iter().all(|r| r["frame"].as_u64().unwrap() >= 5), "no false alarm before the jump: {flagged:?}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// What a viewer-like observer was sent: per-frame data and the live views.
#[derive(Default)]
struct LiveRecorder {
    every: Option<usize>,
    data: Vec<(usize, bool)>,
    views: Vec<LiveSeen>,
}

#[derive(Debug, PartialEq)]
struct LiveSeen {
    frame: usize,
    trajectory_len: usize,
    keyframes: usize,
    mesh: bool,
    rendered: Option<(u32, u32)>,
    surface_pixels: usize,
    is_final: bool,
}

impl RunObserver for LiveRecorder {
    fn on_frame_data(&mut self, d: &s3slam_slam::FrameData<'_>) {
        assert_eq!(d.frame.rgb.len(), d.camera.num_pixels());
        self.data.push((d.frame.index, d.is_keyframe));
    }
    fn live_every_frames(&self) -> Option<usize> {
        self.every
    }
    /// Meshes at 0.1 m and renders at 1/4 resolution through the handle, as the viewer does.
    fn on_live(&mut self, v: &s3slam_slam::LiveView<'_>) {
        let live_mesh = (!v.is_final).then(|| v.slam.mesh(0.1).unwrap());
        let mesh = v.final_mesh.or(live_mesh.as_ref());
        let cam = v.slam.camera();
        let small = cam.scaled(cam.width / 4, cam.height / 4);
        let view = (!v.is_final).then(|| v.slam.render(&v.slam.pose().unwrap(), &small).unwrap().unwrap());
        if let Some(view) = &view {
            assert_eq!((small.width, small.height), (view.width, view.height));
        }
        self.views.push(LiveSeen {
            frame: v.frame_index,
            trajectory_len: v.slam.trajectory().len(),
            keyframes: v.slam.keyframes().len(),
            mesh: mesh.is_some_and(|m| m.num_faces() > 0),
            rendered: view.as_ref().map(|r| (r.width, r.height)),
            surface_pixels: view.as_ref().map_or(0, |r| r.depth_m.iter().filter(|&&d| d > 0.0).count()),
            is_final: v.is_final,
        });
    }
}

#[test]
fn live_views_come_every_n_frames_only_when_asked() {
    let seq = sequence(default_trajectory(5));
    let cfg = tiny_config();
    let dir = out_dir("live");
    let mut rec = LiveRecorder { every: Some(2), ..LiveRecorder::default() };
    run(&seq, &cfg, &dir, &mut rec).unwrap();
    assert_eq!(rec.data.iter().map(|d| d.0).collect::<Vec<_>>(), (0..5).collect::<Vec<_>>());
    assert!(rec.data[0].1, "the first frame is keyframe 0");
    let n_keyframes = rec.data.iter().filter(|d| d.1).count();
    // After 2 and 4 processed frames (frames 1 and 3), then the final view with the final mesh.
    let frames: Vec<usize> = rec.views.iter().map(|v| v.frame).collect();
    assert_eq!(frames, vec![1, 3, 4]);
    for (v, len) in rec.views[..2].iter().zip([2, 4]) {
        assert_eq!(v.trajectory_len, len);
        assert!(v.mesh && !v.is_final, "{v:?}");
        assert_eq!(v.rendered, Some((20, 15)), "80x60 at 1/4");
        assert!(v.surface_pixels > 150, "the room's walls fill the view: {v:?}");
    }
    let last = &rec.views[2];
    assert!(last.is_final && last.mesh && last.rendered.is_none(), "{last:?}");
    assert_eq!((last.trajectory_len, last.keyframes), (5, n_keyframes));
    let log = std::fs::read_to_string(dir.join("log.txt")).unwrap();
    assert!(log.contains("live viewer:"));

    // Without a request: the final view only, and no live work logged.
    let dir2 = out_dir("live-off");
    let mut plain = LiveRecorder::default();
    run(&seq, &cfg, &dir2, &mut plain).unwrap();
    assert_eq!(plain.data.len(), 5);
    assert_eq!(plain.views.len(), 1);
    assert!(plain.views[0].is_final && plain.views[0].rendered.is_none());
    assert!(!std::fs::read_to_string(dir2.join("log.txt")).unwrap().contains("live viewer:"));
    let _ = std::fs::remove_dir_all(&dir);
    let _ = std::fs::remove_dir_all(&dir2);
}

/// Keyframe frame indices from a run folder's `keyframes.txt`.
pub fn keyframe_frames(dir: &Path) -> Vec<usize> {
    let text = std::fs::read_to_string(dir.join("keyframes.txt")).unwrap();
    text.lines()
        .filter(|l| !l.starts_with('#'))
        .map(|l| l.split_whitespace().next().unwrap().parse().unwrap())
        .collect()
}

/// Yaw 0° → 8° → 0° in 2° steps from the default trajectory's first pose (10 frames).
pub fn swing_trajectory() -> Trajectory {
    let base = default_trajectory(1).poses[0].world_from_cam;
    let yaw_deg = [0.0, 2.0, 4.0, 6.0, 8.0, 8.0, 6.0, 4.0, 2.0, 0.0];
    let mut traj = Trajectory::default();
    for (i, &deg) in yaw_deg.iter().enumerate() {
        let turn = Se3::new(So3::exp(&Vec3::new(0.0, f64::to_radians(deg), 0.0)), Vec3::zeros());
        traj.push(i as f64 / 30.0, base * turn);
    }
    traj
}

/// The tiny config at ground-truth poses: the swing tests are about keyframe selection only.
pub fn swing_config() -> SlamConfig {
    let mut cfg = tiny_config();
    cfg.run.gt_poses = true;
    cfg.mapping.first_frame_iters = 20;
    cfg
}

#[test]
fn a_view_that_swings_out_and_back_gets_a_turn_back_keyframe() {
    // Yaw 0° → 8° → 0° in 2° steps. The 62° wide view keeps about 87 % overlap with the first
    // keyframe at the extreme, so the paper's rule (< 0.8) makes no keyframe, though about 13 % of
    // that view lies outside it. The turn-back rule adds one on the way back, once the unseen share
    // has fallen to 0.8 of its peak, while the view still holds most of that surface.
    let (seq, mut cfg) = (sequence(swing_trajectory()), swing_config());
    let dir = out_dir("turn-back");
    run(&seq, &cfg, &dir, &mut NullObserver).unwrap();
    let with = keyframe_frames(&dir);
    assert_eq!(metrics(&dir)["turn_back_keyframes"], 1, "keyframes {with:?}");
    assert_eq!(with.len(), 2, "{with:?}");
    assert!((6..=8).contains(&with[1]), "on the way back: {with:?}");
    cfg.keyframes.turn_back = false;
    let dir_off = out_dir("turn-back-off");
    run(&seq, &cfg, &dir_off, &mut NullObserver).unwrap();
    assert_eq!(keyframe_frames(&dir_off), vec![0], "the paper's rule alone keeps only the first keyframe");
    assert_eq!(metrics(&dir_off)["turn_back_keyframes"], 0);
    let _ = std::fs::remove_dir_all(&dir);
    let _ = std::fs::remove_dir_all(&dir_off);
}

#[test]
fn a_view_that_leaves_the_scene_box_is_flagged_and_warned_once_and_the_run_goes_on() {
    // A fixed box just around the room (0.3 m margin). From frame 4 on every depth is tripled, so
    // most of each view (1–4 m away before, 3–10 m after) lies outside the room, as if the camera
    // looked out of the box; the depth limit (10 m) drops the farthest.
    let mut cfg = tiny_config();
    cfg.run.gt_poses = true;
    cfg.mapping.first_frame_iters = 20;
    cfg.scene.bounds = s3slam_slam::SceneBounds::Fixed { min: [-2.8, -2.3, -0.3], max: [2.8, 2.3, 2.9] };
    let edit = |index: usize, f: &mut Frame| {
        if index >= 4 {
            f.depth_m.iter_mut().for_each(|d| *d *= 3.0);
        }
    };
    let seq = EditedFrames { inner: sequence(default_trajectory(8)), what: "looking out of the box", edit };
    let dir = out_dir("outside-box");
    run(&seq, &cfg, &dir, &mut NullObserver).unwrap();
    assert_complete(&dir);
    let m = metrics(&dir);
    let mut outside = Vec::new();
    for r in m["flagged"].as_array().unwrap() {
        for f in r["flags"].as_array().unwrap().iter().filter(|f| f["kind"] == "outside_scene_box") {
            let share = f["inside_fraction"].as_f64().unwrap();
            assert!((0.0..0.5).contains(&share), "frame {}: inside share {share}", r["frame"]);
            outside.push(r["frame"].as_u64().unwrap());
        }
    }
    assert_eq!(outside, vec![4, 5, 6, 7], "{}", m["flagged"]);
    // One warning for the stretch, at its first frame; the frames are still mapped and written.
    let log = std::fs::read_to_string(dir.join("log.txt")).unwrap();
    let warnings: Vec<&str> = log.lines().filter(|l| l.contains("inside the scene box")).collect();
    assert_eq!(warnings.len(), 1, "{log}");
    assert!(warnings[0].contains("frame 4:"), "{}", warnings[0]);
    let traj = s3slam_io::trajectory::read_tum(&dir.join("trajectory.txt")).unwrap();
    assert_eq!(traj.len(), 8);
    let _ = std::fs::remove_dir_all(&dir);
}
