//! The fault matrix on the analytic box room: file-level faults in a 7-Scenes folder
//! written by the synthesiser (a corrupt colour image, a depth file that disappears during the
//! run, a frame of another size), and in-memory faults (a depth map full of outliers, a pass
//! whose loss is NaN, a frame without valid depth). Each run must finish with a complete run
//! folder whose `metrics.json` lists what happened to which frame.

use crate::box_room::BoxRoom;
use crate::pipeline::{EditedFrames, assert_complete, metrics, out_dir, sequence, tiny_camera, tiny_config};
use s3slam_io::{Dataset, Frame, IoError, ReaderOptions, open_dataset};
use s3slam_math::{PinholeCamera, Rng, Se3, Tangent6};
use s3slam_render::{RayBatch, RenderedView};
use s3slam_slam::config::TrackingMethod;
use s3slam_slam::model::{PointSample, SceneQuery};
use s3slam_slam::{
    NeuralModel, NullObserver, PassLoss, PassMode, SceneModel, SlamError, SlotLoss, resume, run, run_with_model,
};
use s3slam_synth::{Layout, WriteOptions, default_trajectory, write_sequence};
use std::path::Path;

fn frames_of(list: &serde_json::Value) -> Vec<u64> {
    list.as_array().unwrap().iter().map(|r| r["frame"].as_u64().unwrap()).collect()
}

fn flags_of(m: &serde_json::Value, frame: u64) -> Vec<String> {
    m["flagged"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|r| r["frame"] == frame)
        .flat_map(|r| r["flags"].as_array().unwrap().iter().map(|f| f["kind"].as_str().unwrap().to_string()))
        .collect()
}

fn keyframe_frames(dir: &Path) -> Vec<usize> {
    std::fs::read_to_string(dir.join("keyframes.txt"))
        .unwrap()
        .lines()
        .filter(|l| !l.starts_with('#'))
        .map(|l| l.split_whitespace().next().unwrap().parse().unwrap())
        .collect()
}

#[test]
fn unreadable_frames_are_skipped_logged_and_listed() {
    let root = out_dir("files");
    let data = root.join("seq");
    write_sequence(&sequence(default_trajectory(10)), &data, Layout::SevenScenes, &WriteOptions::default()).unwrap();
    // Frame 3: a colour file that is not an image.
    std::fs::write(data.join("frame-000003.color.png"), b"this is not a PNG file").unwrap();
    // Frame 6: images of another size (from a 40x30 rendering of the same room).
    let small = root.join("small");
    let cam = PinholeCamera { width: 40, height: 30, fx: 32.8, fy: 32.8, cx: 19.5, cy: 14.5 };
    write_sequence(
        &BoxRoom { camera: cam, trajectory: default_trajectory(1), room: crate::box_room::ROOM },
        &small,
        Layout::SevenScenes,
        &WriteOptions::default(),
    )
    .unwrap();
    for kind in ["color", "depth"] {
        std::fs::copy(small.join(format!("frame-000000.{kind}.png")), data.join(format!("frame-000006.{kind}.png")))
            .unwrap();
    }
    let dataset = open_dataset(&data, None, &ReaderOptions::default()).unwrap();
    assert_eq!(dataset.len(), 10);
    // Frame 5: its depth file disappears after the folder was opened (a network share, a cleanup).
    std::fs::remove_file(data.join("frame-000005.depth.png")).unwrap();

    let dir = root.join("run");
    let summary = run(dataset.as_ref(), &tiny_config(), &dir, &mut NullObserver).unwrap();
    assert_complete(&dir);
    assert!(!summary.interrupted);
    assert_eq!(summary.frames, 7, "10 frames, 3 skipped");
    let m = metrics(&dir);
    assert_eq!(frames_of(&m["skipped_frames"]), vec![3, 5, 6], "{}", m["skipped_frames"]);
    let reason = |i: usize| m["skipped_frames"][i]["reason"].as_str().unwrap().to_string();
    assert!(reason(0).contains("frame-000003.color.png"), "{}", reason(0));
    assert!(reason(1).contains("frame-000005.depth.png"), "{}", reason(1));
    assert!(reason(2).contains("40x30") || reason(2).contains("size"), "{}", reason(2));
    assert_eq!(m["interrupted"], false);
    let traj = s3slam_io::trajectory::read_tum(&dir.join("trajectory.txt")).unwrap();
    let stamps: Vec<i64> = traj.poses.iter().map(|p| (p.timestamp * 30.0).round() as i64).collect();
    assert_eq!(stamps, vec![0, 1, 2, 4, 7, 8, 9], "no rows for skipped frames");
    let log = std::fs::read_to_string(dir.join("log.txt")).unwrap();
    assert!(log.contains("frame 3: skipped") && log.contains("frame 5: skipped") && log.contains("frame 6: skipped"));
    // Tracking went on across the gap (frames 5 and 6 missing: three frame intervals).
    let ate = summary.ate_rmse_m.unwrap();
    assert!(ate < 0.05, "ATE {ate} m");
    let _ = std::fs::remove_dir_all(&root);
}

#[test]
fn a_missing_folder_or_an_empty_sequence_stays_fatal() {
    let root = out_dir("fatal");
    // A missing folder fails when the dataset is opened, before any run starts.
    let e = open_dataset(&root.join("nothing-here"), None, &ReaderOptions::default()).err().unwrap();
    assert!(e.to_string().contains("nothing-here"), "{e}");
    // Every frame unreadable: no map can start, a clear error (and no run folder claims success).
    struct Broken;
    impl Dataset for Broken {
        fn name(&self) -> String {
            "broken".into()
        }
        fn len(&self) -> usize {
            4
        }
        fn camera(&self) -> PinholeCamera {
            tiny_camera()
        }
        fn frame(&self, index: usize) -> Result<Frame, IoError> {
            Err(IoError::Image { path: format!("frame{index}.png").into(), msg: "truncated".into() })
        }
    }
    let e = run(&Broken, &tiny_config(), &root.join("run"), &mut NullObserver).unwrap_err();
    assert!(e.to_string().contains("readable"), "{e}");
    assert!(!root.join("run").join("metrics.json").exists());
    let _ = std::fs::remove_dir_all(&root);
}

// The detector judges loss jumps after 3 tracked frames: the outliers come after that.
const OUTLIER_FRAME: usize = 5;
const NAN_FRAME: usize = 3;
const NO_DEPTH_FRAME: usize = 7;

/// The box room with an outlier depth map at frame 5 and no valid depth at frame 7.
fn faulty(inner: BoxRoom) -> impl Dataset {
    let edit = |index: usize, f: &mut Frame| {
        if index == OUTLIER_FRAME {
            // Two pixels in three get a random depth in [0.2, 6] m (a sensor gone wild).
            let mut rng = Rng::new(77);
            for (i, d) in f.depth_m.iter_mut().enumerate() {
                if i % 3 != 0 {
                    *d = rng.uniform_f32(0.2, 6.0);
                }
            }
        }
        if index == NO_DEPTH_FRAME {
            f.depth_m.fill(f32::NAN);
        }
    };
    EditedFrames { inner, what: "with faults", edit }
}

/// The neural model, except that the tracking passes of [`NAN_FRAME`] return a NaN loss and NaN
/// pose gradients (every frame before it is tracked with `iters` passes).
struct NanTracking {
    inner: NeuralModel,
    tracking_passes: usize,
    nan: std::ops::Range<usize>,
}

impl SceneModel for NanTracking {
    fn forward_backward(
        &mut self,
        rays: &RayBatch,
        world_from_cam: &[Se3],
        mode: PassMode,
        pose_grads: &mut [Tangent6],
        slot_losses: &mut [SlotLoss],
    ) -> Result<PassLoss, SlamError> {
        let loss = self.inner.forward_backward(rays, world_from_cam, mode, pose_grads, slot_losses)?;
        if matches!(mode, PassMode::Tracking | PassMode::Evaluate) {
            self.tracking_passes += 1;
            if self.nan.contains(&(self.tracking_passes - 1)) {
                pose_grads.iter_mut().for_each(|g| g.fill(f64::NAN));
                return Ok(PassLoss { total: f64::NAN, ..loss });
            }
        }
        Ok(loss)
    }
    fn step_field(&mut self) -> Result<bool, SlamError> {
        self.inner.step_field()
    }
    fn save_checkpoint(&self, path: &Path) -> Result<(), SlamError> {
        self.inner.save_checkpoint(path)
    }
    fn resume_counter(&self) -> u64 {
        self.inner.resume_counter()
    }
    fn restore(&mut self, checkpoint: &Path, counter: u64) -> Result<(), SlamError> {
        self.inner.restore(checkpoint, counter)
    }
    fn freeze(&mut self) {
        self.inner.freeze()
    }
    fn thaw(&mut self) {
        self.inner.thaw()
    }
}

/// Queries go to the neural model unchanged.
impl SceneQuery for NanTracking {
    fn param_count(&self) -> usize {
        self.inner.param_count()
    }
    fn param_bytes(&self) -> usize {
        self.inner.param_bytes()
    }
    fn query_sdf_m(&self, p: &[[f32; 3]], out: &mut [f32]) -> Result<(), SlamError> {
        self.inner.query_sdf_m(p, out)
    }
    fn query_rgb(&self, p: &[[f32; 3]], out: &mut [[f32; 3]]) -> Result<(), SlamError> {
        self.inner.query_rgb(p, out)
    }
    fn query_point_grads(&self, p: &[[f32; 3]], out: &mut [PointSample]) -> Result<(), SlamError> {
        self.inner.query_point_grads(p, out)
    }
    fn render_view(&self, camera: &PinholeCamera, world_from_cam: &Se3) -> Result<RenderedView, SlamError> {
        self.inner.render_view(camera, world_from_cam)
    }
    fn memory_bytes(&self) -> Vec<(&'static str, usize)> {
        self.inner.memory_bytes()
    }
    fn phase_times_s(&self) -> Vec<(&'static str, f64)> {
        self.inner.phase_times_s()
    }
}

#[test]
fn outliers_nan_loss_and_missing_depth_are_flagged_and_the_run_goes_on() {
    let seq = faulty(sequence(default_trajectory(10)));
    let cfg = tiny_config();
    let dir = out_dir("faults");
    // Rendering passes per tracked frame: one per Adam step, or Gauss-Newton's two (at the guess
    // and at its solution).
    let passes = match cfg.tracking.method {
        TrackingMethod::Adam => cfg.tracking.iters as usize,
        TrackingMethod::GaussNewton => 2,
    };
    let nan = (NAN_FRAME - 1) * passes..NAN_FRAME * passes;
    let model_cfg = cfg.clone();
    let summary = run_with_model(
        &seq,
        &cfg,
        &dir,
        &mut NullObserver,
        Box::new(move |scene_box, _cam| {
            let inner = NeuralModel::new(&model_cfg, scene_box)?;
            Ok(Box::new(NanTracking { inner, tracking_passes: 0, nan: nan.clone() }))
        }),
    )
    .unwrap();
    assert_complete(&dir);
    let m = metrics(&dir);
    assert_eq!(summary.frames, 10, "every frame keeps a pose");
    assert!(frames_of(&m["skipped_frames"]).is_empty());
    let outlier = flags_of(&m, OUTLIER_FRAME as u64);
    assert!(outlier.iter().any(|k| k == "loss_jump"), "outlier frame flags {outlier:?}: {}", m["flagged"]);
    assert_eq!(flags_of(&m, NAN_FRAME as u64), vec!["non_finite_loss"], "{}", m["flagged"]);
    assert_eq!(flags_of(&m, NO_DEPTH_FRAME as u64), vec!["no_depth"], "{}", m["flagged"]);
    for quiet in [1, 2, 4, 6, 8, 9] {
        assert!(flags_of(&m, quiet).is_empty(), "frame {quiet} flagged: {}", m["flagged"]);
    }
    // A flagged frame never becomes a keyframe (its outliers would stay in the replay for good).
    let kfs = keyframe_frames(&dir);
    assert!(!kfs.contains(&OUTLIER_FRAME) && !kfs.contains(&NAN_FRAME), "{kfs:?}");
    // The NaN frame kept its constant-velocity guess (recorded with an infinite best loss), and
    // tracking recovered after every fault.
    let nan_rec = m["tracking"].as_array().unwrap().iter().find(|r| r["frame"] == NAN_FRAME as u64).unwrap().clone();
    assert!(nan_rec["best_loss"].is_null(), "non-finite best loss is written as null: {nan_rec}");
    let ate = summary.ate_rmse_m.unwrap();
    assert!(ate < 0.05, "ATE {ate} m");
    let _ = std::fs::remove_dir_all(&dir);
}

/// The box room whose frames from `gone_from` on cannot be read (a disk unplugged mid-run).
struct Vanishing {
    inner: BoxRoom,
    gone_from: usize,
}

impl Dataset for Vanishing {
    fn name(&self) -> String {
        self.inner.name()
    }
    fn len(&self) -> usize {
        self.inner.len()
    }
    fn camera(&self) -> PinholeCamera {
        self.inner.camera()
    }
    fn frame(&self, index: usize) -> Result<Frame, IoError> {
        if index >= self.gone_from {
            return Err(IoError::Os {
                path: format!("frame-{index:06}.depth.png").into(),
                source: std::io::Error::from(std::io::ErrorKind::NotFound),
            });
        }
        self.inner.frame(index)
    }
}

#[test]
fn a_source_that_vanishes_stops_the_run_resumably_before_the_first_lost_frame() {
    let n = 3 + 50;
    let gone = Vanishing { inner: sequence(default_trajectory(n)), gone_from: 3 };
    let dir = out_dir("vanish");
    let stopped = run(&gone, &tiny_config(), &dir, &mut NullObserver).unwrap();
    assert!(stopped.interrupted, "50 unreadable frames in a row stop the run");
    assert_eq!(stopped.frames, 3);
    assert_complete(&dir);
    let m = metrics(&dir);
    assert_eq!(m["interrupted"], true);
    assert!(
        frames_of(&m["skipped_frames"]).is_empty(),
        "the lost frames are left for the resume: {}",
        m["skipped_frames"]
    );
    let log = std::fs::read_to_string(dir.join("log.txt")).unwrap();
    assert!(log.contains("frames 3..=52 could not be read"), "{log}");
    // The files are back: the resume retries from frame 3.
    let done = resume(&sequence(default_trajectory(n)), &dir, &["run.max_frames=5".into()], &mut NullObserver).unwrap();
    assert!(!done.interrupted);
    assert_eq!(done.frames, 5);
    let _ = std::fs::remove_dir_all(&dir);
}
