//! The per-frame S3-SLAM pipeline (paper §5, DESIGN §1, §4.7–§4.10, §5): start on the first frame
//! with valid depth (ground-truth pose if any, else identity; 500 mapping iterations), then per
//! frame: constant-velocity guess → tracking → failure checks → keyframe test → HBA; at the end,
//! mesh, checkpoint and the self-describing run folder.
//!
//! Defined behaviour on bad input (issue 5): leading frames without valid depth are skipped
//! (logged, listed in `metrics.json`, no trajectory row); a later frame without depth keeps the
//! constant-velocity pose and is not mapped (flagged); a loss or pose jump is flagged and, by
//! default, that frame is not mapped, so a failure does not corrupt the map.
//!
//! Frame poses are stored relative to the newest keyframe at the time they were estimated, so
//! later HBA refinements of that keyframe carry over to the frames it anchors (as Co-SLAM does).

use crate::SlamError;
use crate::config::{SceneBounds, SlamConfig};
use crate::keyframe::{KeyframeStore, reprojection_overlap};
use crate::mapper::{CurrentFrame, MapParams, Mapper};
use crate::model::SceneModel;
use crate::pose_adam::PoseAdamParams;
use crate::report::{
    FlagRecord, FrameProgress, PhaseTimings, RunLog, RunMetrics, RunObserver, RunSummary, TrackingRecord,
    peak_rss_bytes,
};
use crate::sampler::MappingPlan;
use crate::scene::{auto_scene_box, corners, observed_bounds};
use crate::tracker::{FailureDetector, FrameFlag, TrackParams, Tracker, constant_velocity};
use s3slam_io::{Dataset, Frame};
use s3slam_math::{Aabb, PinholeCamera, Rng, Se3, Trajectory, TriMesh, Vec3};
use std::path::Path;
use std::time::Instant;

/// Builds the scene model once the scene box and camera are known.
pub type ModelFactory<'a> = dyn FnMut(&Aabb, &PinholeCamera) -> Result<Box<dyn SceneModel>, SlamError> + 'a;

/// RNG sub-streams, one per purpose and frame, so that a skipped step does not shift the others.
#[derive(Clone, Copy)]
enum Stream {
    Tracking = 0,
    Mapping = 1,
    KeyframePixels = 2,
}

fn stream(root: &Rng, frame: usize, s: Stream) -> Rng {
    root.fork(frame as u64 * 4 + s as u64)
}

/// Where a processed frame's pose lives: relative to the keyframe that was newest when it was estimated.
#[derive(Clone, Copy, Debug)]
struct FramePose {
    timestamp: f64,
    anchor_keyframe: usize,
    kf_from_cam: Se3,
    gt: Option<Se3>,
}

/// The pipeline's state between frames.
struct Pipeline<'a> {
    cfg: &'a SlamConfig,
    cam: PinholeCamera,
    model: Box<dyn SceneModel>,
    store: KeyframeStore,
    tracker: Tracker,
    mapper: Mapper,
    detector: FailureDetector,
    rng: Rng,
    poses: Vec<FramePose>,
    prev: Se3,
    prev2: Option<Se3>,
    timings: PhaseTimings,
    tracking: Vec<TrackingRecord>,
    flagged: Vec<FlagRecord>,
    depth_max_m: f32,
}

/// Runs the full pipeline on `dataset` with the neural field and writes the run folder `out_dir`.
pub fn run(
    dataset: &dyn Dataset,
    cfg: &SlamConfig,
    out_dir: &Path,
    hooks: &mut dyn RunObserver,
) -> Result<RunSummary, SlamError> {
    run_with_model(dataset, cfg, out_dir, hooks, &mut |scene_box, cam| {
        crate::neural::NeuralModel::boxed(cfg, scene_box, cam)
    })
}

/// [`run`] with the scene model made by `factory` (tests and benchmarks plug in other models).
pub fn run_with_model(
    dataset: &dyn Dataset,
    cfg: &SlamConfig,
    out_dir: &Path,
    hooks: &mut dyn RunObserver,
    factory: &mut ModelFactory<'_>,
) -> Result<RunSummary, SlamError> {
    let t_start = Instant::now();
    cfg.validate()?;
    let cam = dataset.camera();
    cam.validate()?;
    std::fs::create_dir_all(out_dir).map_err(|e| SlamError::os(out_dir, e))?;
    let config_path = out_dir.join("config.toml");
    std::fs::write(&config_path, cfg.to_toml_string()?).map_err(|e| SlamError::os(&config_path, e))?;
    let mut log = RunLog::create(&out_dir.join("log.txt"))?;
    log.info(hooks, &format!("dataset {} ({} frames, {}x{})", dataset.name(), dataset.len(), cam.width, cam.height))?;
    for note in dataset.notes() {
        log.warn(hooks, &format!("reader: {note}"))?;
    }

    let start = cfg.run.start_frame;
    let end = if cfg.run.max_frames == 0 {
        dataset.len()
    } else {
        dataset.len().min(start.saturating_add(cfg.run.max_frames))
    };
    if start >= end {
        return Err(SlamError::BadSequence {
            dataset: dataset.name(),
            msg: format!("no frames to process (start_frame {start}, {} frames in the sequence)", dataset.len()),
        });
    }
    hooks.on_start(end - start);
    let depth_max_m = cfg.render.depth_max_m as f32;
    let min_valid = |f: &Frame| {
        let n = f.depth_m.len().max(1);
        f.num_valid_depth(depth_max_m) as f64 / n as f64
    };

    // Find the first usable frame.
    let mut timings = PhaseTimings::default();
    let mut skipped = Vec::new();
    let mut first: Option<Frame> = None;
    for i in start..end {
        let t = Instant::now();
        let frame = dataset.frame(i)?;
        timings.io_s += t.elapsed().as_secs_f64();
        check_frame(&frame, &cam, dataset)?;
        let usable_depth = min_valid(&frame) >= cfg.tracking.min_valid_depth_fraction && min_valid(&frame) > 0.0;
        let usable_pose = !cfg.run.gt_poses || frame.world_from_cam_gt.is_some();
        if usable_depth && usable_pose {
            first = Some(frame);
            break;
        }
        let why = if usable_depth { "no ground-truth pose (gt_poses mode)" } else { "no valid depth" };
        log.warn(hooks, &format!("frame {i}: skipped before the map starts: {why}"))?;
        skipped.push(i);
    }
    let Some(first) = first else {
        return Err(SlamError::BadSequence {
            dataset: dataset.name(),
            msg: format!(
                "none of frames {start}..{end} has valid depth{}",
                if cfg.run.gt_poses { " and a ground-truth pose" } else { "" }
            ),
        });
    };
    // Ground-truth files can be off SO(3) by 1e-4 (7-Scenes): project before anything builds on it.
    let pose0 = crate::pose_adam::reorthonormalize(&first.world_from_cam_gt.unwrap_or_else(Se3::identity));
    let scene_box = match &cfg.scene.bounds {
        SceneBounds::Fixed { min, max } => Aabb::new(Vec3::from(*min), Vec3::from(*max)),
        SceneBounds::Auto => {
            auto_scene_box(&first, &cam, &pose0, cfg.scene.min_side_m, depth_max_m).ok_or_else(|| {
                SlamError::BadSequence {
                    dataset: dataset.name(),
                    msg: format!("frame {}: no valid depth for the auto box", first.index),
                }
            })?
        }
    };
    let (bmin, bmax) = corners(&scene_box);
    log.info(hooks, &format!("scene box {bmin:?} .. {bmax:?} (side {:.2} m)", scene_box.largest_side()))?;
    let model = factory(&scene_box, &cam)?;
    log.info(hooks, &format!("field: {} parameters, {} bytes", model.param_count(), model.param_bytes()))?;

    let mut p = Pipeline {
        cfg,
        cam,
        model,
        store: KeyframeStore::new(),
        tracker: Tracker::new(),
        mapper: Mapper::new(),
        detector: FailureDetector::new(
            cfg.tracking.loss_jump_factor,
            cfg.tracking.loss_ema_alpha,
            cfg.tracking.max_step_m,
            cfg.tracking.max_step_deg,
        ),
        rng: Rng::new(cfg.seed),
        poses: Vec::new(),
        prev: pose0,
        prev2: None,
        timings,
        tracking: Vec::new(),
        flagged: skipped
            .iter()
            .map(|&frame| FlagRecord { frame, flags: vec![FrameFlag::SkippedBeforeStart] })
            .collect(),
        depth_max_m,
    };

    let t_loop = Instant::now();
    let t = Instant::now();
    p.initialise(&first, pose0)?;
    let dt = t.elapsed().as_secs_f64();
    p.timings.first_frame_mapping_s = dt;
    log.info(
        hooks,
        &format!("frame {}: map initialised ({} iterations, {dt:.2} s)", first.index, cfg.mapping.first_frame_iters),
    )?;
    let mut processed = 1;
    hooks.on_frame(&FrameProgress {
        frame_index: first.index,
        processed,
        total: end - start,
        keyframes: p.store.len(),
        tracking_loss: None,
        frame_time_s: dt,
        is_keyframe: true,
        flags: Vec::new(),
    });

    for i in first.index + 1..end {
        let t_frame = Instant::now();
        let t = Instant::now();
        let frame = dataset.frame(i)?;
        p.timings.io_s += t.elapsed().as_secs_f64();
        check_frame(&frame, &p.cam, dataset)?;
        let outcome = p.process(&frame, min_valid(&frame))?;
        processed += 1;
        for flag in &outcome.flags {
            log.warn(hooks, &format!("frame {i}: {}", describe_flag(flag)))?;
        }
        if outcome.is_keyframe {
            log.info(hooks, &format!("frame {i}: keyframe {}", p.store.len() - 1))?;
        }
        hooks.on_frame(&FrameProgress {
            frame_index: i,
            processed,
            total: end - start,
            keyframes: p.store.len(),
            tracking_loss: outcome.tracking_loss,
            frame_time_s: t_frame.elapsed().as_secs_f64(),
            is_keyframe: outcome.is_keyframe,
            flags: outcome.flags,
        });
    }
    let loop_s = t_loop.elapsed().as_secs_f64();
    p.finish(dataset, out_dir, &mut log, hooks, &scene_box, processed, loop_s, t_start)
}

/// Rejects frames whose size disagrees with the camera (a reader bug or a mixed folder).
fn check_frame(frame: &Frame, cam: &PinholeCamera, dataset: &dyn Dataset) -> Result<(), SlamError> {
    let n = cam.num_pixels();
    if frame.width != cam.width || frame.height != cam.height || frame.rgb.len() != n || frame.depth_m.len() != n {
        return Err(SlamError::BadSequence {
            dataset: dataset.name(),
            msg: format!(
                "frame {}: {}x{} image ({} colour, {} depth values) does not match the {}x{} camera",
                frame.index,
                frame.width,
                frame.height,
                frame.rgb.len(),
                frame.depth_m.len(),
                cam.width,
                cam.height
            ),
        });
    }
    Ok(())
}

fn describe_flag(flag: &FrameFlag) -> String {
    match flag {
        FrameFlag::NoDepth { valid_fraction } => {
            format!("only {:.2} % valid depth: constant-velocity pose kept, not mapped", 100.0 * valid_fraction)
        }
        FrameFlag::LossJump { loss, running_mean } => {
            format!("tracking failure? best loss {loss:.4e} vs running mean {running_mean:.4e}")
        }
        FrameFlag::TrajectoryJump { step_m, step_deg } => {
            format!("trajectory jump of {step_m:.3} m / {step_deg:.1} deg since the previous frame")
        }
        FrameFlag::NonFiniteLoss => "no tracking pass gave a finite loss: initial guess kept".into(),
        FrameFlag::SkippedBeforeStart => "skipped before the map started".into(),
        FrameFlag::NoGroundTruth => {
            "no ground-truth pose in gt_poses mode: constant-velocity pose kept, not mapped".into()
        }
    }
}

/// What happened to one frame.
struct Outcome {
    tracking_loss: Option<f64>,
    is_keyframe: bool,
    flags: Vec<FrameFlag>,
}

impl Pipeline<'_> {
    fn map_params(&self, iters: u32, first_frame: bool) -> MapParams {
        let m = &self.cfg.mapping;
        let gt = self.cfg.run.gt_poses;
        MapParams {
            iters,
            plan: MappingPlan {
                n_rays: m.rays as usize,
                global_fraction: if first_frame { 0.0 } else { m.global_fraction },
                rho: m.rho,
                hba: m.hba,
            },
            window: m.window as usize,
            optimize_keyframe_poses: m.optimize_keyframe_poses && !gt && !first_frame,
            optimize_current_pose: m.optimize_current_pose && !gt && !first_frame,
            adam: PoseAdamParams::new(m.lr_trans, m.lr_rot),
            loss_ema_alpha: m.loss_ema_alpha,
        }
    }

    /// Keyframe 0 (the gauge) and the first frame's mapping iterations.
    fn initialise(&mut self, frame: &Frame, pose0: Se3) -> Result<(), SlamError> {
        let mut rng = stream(&self.rng, frame.index, Stream::KeyframePixels);
        let k = self.store.add(frame, pose0, f64::NAN, self.cfg.keyframes.ray_fraction, &mut rng)?;
        let mut pose = pose0;
        let params = self.map_params(self.cfg.mapping.first_frame_iters, true);
        let mut rng = stream(&self.rng, frame.index, Stream::Mapping);
        let current = CurrentFrame { frame, world_from_cam: &mut pose, loss: f64::NAN, keyframe: Some(k) };
        let _ = self.mapper.map_frame(self.model.as_mut(), &mut self.store, current, &params, &mut rng)?;
        let kf = &mut self.store.keyframes_mut()[k];
        kf.best_loss = kf.loss_ema;
        self.record(frame, pose0);
        Ok(())
    }

    /// Records `pose` for `frame` relative to the newest keyframe, and shifts the velocity history.
    fn record(&mut self, frame: &Frame, pose: Se3) {
        let anchor = self.store.len() - 1; // never empty after initialise
        let kf_from_cam = self.store.keyframes()[anchor].world_from_cam.inverse() * pose;
        self.poses.push(FramePose {
            timestamp: frame.timestamp,
            anchor_keyframe: anchor,
            kf_from_cam,
            gt: frame.world_from_cam_gt,
        });
        self.prev2 = Some(self.prev);
        self.prev = pose;
    }

    fn flag(&mut self, frame: usize, flags: &[FrameFlag]) {
        if !flags.is_empty() {
            self.flagged.push(FlagRecord { frame, flags: flags.to_vec() });
        }
    }

    /// One frame after the first.
    fn process(&mut self, frame: &Frame, valid_fraction: f64) -> Result<Outcome, SlamError> {
        let cfg = self.cfg;
        let predicted = match (cfg.tracking.constant_velocity, self.prev2) {
            (true, Some(prev2)) => constant_velocity(&prev2, &self.prev),
            _ => self.prev,
        };
        let mut flags = Vec::new();
        if valid_fraction < cfg.tracking.min_valid_depth_fraction || valid_fraction == 0.0 {
            flags.push(FrameFlag::NoDepth { valid_fraction });
            self.flag(frame.index, &flags);
            self.record(frame, predicted);
            return Ok(Outcome { tracking_loss: None, is_keyframe: false, flags });
        }

        // Pose: ground truth, or tracking from the prediction.
        let (mut pose, loss) = if cfg.run.gt_poses {
            match frame.world_from_cam_gt {
                Some(gt) => (gt, f64::NAN),
                None => {
                    flags.push(FrameFlag::NoGroundTruth);
                    self.flag(frame.index, &flags);
                    self.record(frame, predicted);
                    return Ok(Outcome { tracking_loss: None, is_keyframe: false, flags });
                }
            }
        } else {
            let t = Instant::now();
            let params = TrackParams {
                iters: cfg.tracking.iters,
                rays: cfg.tracking.rays as usize,
                border_px: cfg.tracking.border_px,
                adam: PoseAdamParams::new(cfg.tracking.lr_trans, cfg.tracking.lr_rot),
            };
            let mut rng = stream(&self.rng, frame.index, Stream::Tracking);
            let r = self.tracker.track(self.model.as_mut(), frame, predicted, &params, &mut rng)?;
            self.timings.tracking_s += t.elapsed().as_secs_f64();
            self.tracking.push(TrackingRecord {
                frame: frame.index,
                initial_loss: r.initial_loss,
                best_loss: r.best_loss,
            });
            self.detector.check(r.best_loss, &self.prev, &r.world_from_cam, &mut flags);
            (r.world_from_cam, r.best_loss)
        };
        let tracking_loss = loss.is_finite().then_some(loss);
        if !flags.is_empty() && cfg.tracking.skip_mapping_on_failure {
            self.flag(frame.index, &flags);
            self.record(frame, pose);
            return Ok(Outcome { tracking_loss, is_keyframe: false, flags });
        }

        // Keyframe test against the newest keyframe.
        let t = Instant::now();
        let last = self.store.last().map(|k| k.world_from_cam).unwrap_or(pose);
        let overlap = reprojection_overlap(
            &self.cam,
            &frame.depth_m,
            &pose,
            &last,
            cfg.keyframes.overlap_stride_px,
            self.depth_max_m,
        );
        let is_keyframe = overlap.is_some_and(|o| o < cfg.keyframes.overlap_threshold);
        let keyframe = if is_keyframe {
            let mut rng = stream(&self.rng, frame.index, Stream::KeyframePixels);
            Some(self.store.add(frame, pose, loss, cfg.keyframes.ray_fraction, &mut rng)?)
        } else {
            None
        };
        self.timings.keyframes_s += t.elapsed().as_secs_f64();

        // HBA.
        let t = Instant::now();
        let params = self.map_params(cfg.mapping.iters, false);
        let mut rng = stream(&self.rng, frame.index, Stream::Mapping);
        let current = CurrentFrame { frame, world_from_cam: &mut pose, loss, keyframe };
        let _ = self.mapper.map_frame(self.model.as_mut(), &mut self.store, current, &params, &mut rng)?;
        self.timings.mapping_s += t.elapsed().as_secs_f64();
        if !pose.is_finite() {
            return Err(SlamError::NonFinite { frame: frame.index, what: "pose after mapping" });
        }
        self.flag(frame.index, &flags);
        self.record(frame, pose);
        Ok(Outcome { tracking_loss, is_keyframe, flags })
    }

    /// Final poses: each frame through its anchor keyframe's refined pose.
    fn trajectory(&self) -> Trajectory {
        let mut t = Trajectory::default();
        for fp in &self.poses {
            t.push(fp.timestamp, self.store.keyframes()[fp.anchor_keyframe].world_from_cam * fp.kf_from_cam);
        }
        t
    }

    /// The box around what the keyframes observed (padded by 2·tr and a voxel), clipped to the scene box.
    fn mesh_bounds(&self, scene_box: &Aabb) -> Option<Aabb> {
        let pad = 2.0 * self.cfg.render.trunc_m + self.cfg.mesh.voxel_m;
        observed_bounds(&self.store, &self.cam, scene_box, pad, self.depth_max_m)
    }

    fn extract_mesh(&self, bounds: Option<&Aabb>) -> Result<TriMesh, SlamError> {
        let Some(bounds) = bounds else {
            return Ok(TriMesh::default());
        };
        let kfs = self.store.keyframes();
        let poses: Vec<Se3> = kfs.iter().map(|k| k.world_from_cam).collect();
        let limits: Vec<&s3slam_mesh::DepthLimit> = kfs.iter().map(|k| &k.depth_limit).collect();
        let views = crate::saved::observed_views(&self.cam, &poses, Some(&limits), self.cfg.mesh.depth_margin_m);
        crate::saved::mesh_scene(
            self.model.as_ref(),
            bounds,
            &views,
            self.cfg.mesh.voxel_m,
            self.cfg.render.depth_max_m,
        )
    }

    #[allow(clippy::too_many_arguments)]
    fn finish(
        mut self,
        dataset: &dyn Dataset,
        out_dir: &Path,
        log: &mut RunLog,
        hooks: &mut dyn RunObserver,
        scene_box: &Aabb,
        processed: usize,
        loop_s: f64,
        t_start: Instant,
    ) -> Result<RunSummary, SlamError> {
        let trajectory = self.trajectory();
        let t = Instant::now();
        let mesh_bounds = self.mesh_bounds(scene_box);
        let mesh = self.extract_mesh(mesh_bounds.as_ref())?;
        self.timings.mesh_s = t.elapsed().as_secs_f64();
        log.info(
            hooks,
            &format!(
                "mesh: {} vertices, {} faces ({:.2} s)",
                mesh.num_vertices(),
                mesh.num_faces(),
                self.timings.mesh_s
            ),
        )?;

        let t = Instant::now();
        s3slam_io::trajectory::write_tum(&out_dir.join("trajectory.txt"), &trajectory)?;
        // The ground truth of the processed frames, so `s3slam eval ate` needs nothing but the run folder.
        let mut gt_trajectory = Trajectory::default();
        for fp in &self.poses {
            if let Some(gt) = fp.gt {
                gt_trajectory.push(fp.timestamp, gt);
            }
        }
        if !gt_trajectory.is_empty() {
            s3slam_io::trajectory::write_tum(&out_dir.join("gt_trajectory.txt"), &gt_trajectory)?;
        }
        write_keyframes(&out_dir.join("keyframes.txt"), &self.store)?;
        crate::saved::write_run_info(out_dir, &self.cam, mesh_bounds.as_ref(), scene_box)?;
        let limits: Vec<&s3slam_mesh::DepthLimit> = self.store.keyframes().iter().map(|k| &k.depth_limit).collect();
        crate::saved::write_depth_limits(&out_dir.join(crate::saved::KEYFRAME_DEPTH_FILE), &limits)?;
        s3slam_io::write_ply(&out_dir.join("mesh.ply"), &mesh)?;
        self.model.save_checkpoint(&out_dir.join("field.safetensors"))?;
        self.timings.write_s = t.elapsed().as_secs_f64();

        // ATE over the frames that have ground truth.
        let (gt, est): (Vec<Se3>, Vec<Se3>) = self
            .poses
            .iter()
            .zip(&trajectory.poses)
            .filter_map(|(fp, sp)| fp.gt.map(|g| (g, sp.world_from_cam)))
            .unzip();
        let ate_rmse_m = if gt.len() >= 3 {
            match s3slam_eval::ate::compute_ate(&gt, &est, false) {
                Ok((report, _)) => Some(report.rmse_m),
                Err(e) => {
                    log.warn(hooks, &format!("ATE not computed: {e}"))?;
                    None
                }
            }
        } else {
            None
        };
        if let Some(ate) = ate_rmse_m {
            log.info(hooks, &format!("ATE RMSE {:.2} cm over {} frames", 100.0 * ate, gt.len()))?;
        }
        self.timings.total_s = t_start.elapsed().as_secs_f64();
        let frames = trajectory.len();
        let per_frame = |s: f64| if processed > 0 { s / processed as f64 } else { 0.0 };
        let (scene_box_min, scene_box_max) = corners(scene_box);
        let skipped_frames: Vec<usize> =
            self.flagged.iter().filter(|r| r.flags.contains(&FrameFlag::SkippedBeforeStart)).map(|r| r.frame).collect();
        let metrics = RunMetrics {
            dataset: dataset.name(),
            frames,
            keyframes: self.store.len(),
            gt_poses: self.cfg.run.gt_poses,
            param_count: self.model.param_count(),
            param_bytes: self.model.param_bytes(),
            keyframe_store_bytes: self.store.memory_bytes(),
            peak_rss_bytes: peak_rss_bytes(),
            time_per_frame_s: per_frame(loop_s),
            tracking_time_per_frame_s: per_frame(self.timings.tracking_s),
            mapping_time_per_frame_s: per_frame(self.timings.mapping_s + self.timings.first_frame_mapping_s),
            timings: self.timings,
            model_timings: self.model.phase_times_s().into_iter().map(|(k, v)| (k.to_string(), v)).collect(),
            ate_rmse_m,
            ate_frames: gt.len(),
            scene_box_min,
            scene_box_max,
            mesh_vertices: mesh.num_vertices(),
            mesh_faces: mesh.num_faces(),
            skipped_frames,
            n_flagged: self.flagged.len(),
            tracking: self.tracking,
            flagged: self.flagged,
        };
        let metrics_path = out_dir.join("metrics.json");
        let json = serde_json::to_string_pretty(&metrics).map_err(|e| SlamError::model("metrics.json", e))?;
        std::fs::write(&metrics_path, json + "\n").map_err(|e| SlamError::os(&metrics_path, e))?;
        log.info(
            hooks,
            &format!(
                "done: {frames} frames, {} keyframes, {:.3} s per frame",
                metrics.keyframes, metrics.time_per_frame_s
            ),
        )?;
        log.flush()?;
        Ok(RunSummary {
            out_dir: out_dir.to_path_buf(),
            frames,
            keyframes: metrics.keyframes,
            ate_rmse_m,
            time_per_frame_s: metrics.time_per_frame_s,
            flagged_frames: metrics.n_flagged,
            param_bytes: metrics.param_bytes,
            peak_rss_bytes: metrics.peak_rss_bytes,
        })
    }
}

/// `keyframes.txt`: one keyframe per line, `frame_index timestamp tx ty tz qx qy qz qw best_loss
/// running_loss stored_rays`, poses `world_from_cam` as in TUM files.
fn write_keyframes(path: &Path, store: &KeyframeStore) -> Result<(), SlamError> {
    let mut text = String::from("# frame_index timestamp tx ty tz qx qy qz qw best_loss running_loss stored_rays\n");
    for kf in store.keyframes() {
        let (t, q) = kf.world_from_cam.to_tum();
        text.push_str(&format!(
            "{} {:.6} {:.9} {:.9} {:.9} {:.9} {:.9} {:.9} {:.9} {:.6e} {:.6e} {}\n",
            kf.frame_index,
            kf.timestamp,
            t[0],
            t[1],
            t[2],
            q[0],
            q[1],
            q[2],
            q[3],
            kf.best_loss,
            kf.loss_ema,
            kf.rays.len()
        ));
    }
    std::fs::write(path, text).map_err(|e| SlamError::os(path, e))
}
