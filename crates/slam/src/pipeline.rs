//! The per-frame S3-SLAM pipeline (paper §5, docs/model.md §Data flow, §Tracking, §Keyframes, §Mapping,
//! §Meshing; docs/formats.md §Run folder): start on the first frame with valid depth (ground-truth pose if
//! any, else identity; 500 mapping iterations), then per frame: constant-velocity guess → tracking → failure
//! checks → keyframe test → HBA; at the end, mesh, checkpoint and the self-describing run folder.
//!
//! Defined behaviour on bad input: leading frames without valid depth are skipped
//! (logged, listed in `metrics.json`, no trajectory row); a later frame without depth keeps the
//! constant-velocity pose and is not mapped (flagged); a loss or pose jump is flagged and, by
//! default, that frame is not mapped, so a failure does not corrupt the map.
//!
//! Frame poses are stored relative to the newest keyframe at the time they were estimated, so
//! later HBA refinements of that keyframe carry over to the frames it anchors (as Co-SLAM does).

use crate::SlamError;
use crate::config::{SceneBounds, SlamConfig};
use crate::keyframe::{KeyframeStore, TurnBack, reprojection_overlap, unseen_fraction};
use crate::mapper::{CurrentFrame, MapParams, Mapper};
use crate::model::SceneModel;
use crate::pose_adam::PoseAdamParams;
use crate::report::{
    FlagRecord, FrameData, FrameProgress, FrameTiming, KeyframePose, LiveRequest, LiveView, MemoryAccount,
    MemorySample, PhaseTimings, RenderedFrame, RunLog, RunMetrics, RunObserver, RunSummary, SkipRecord, TrackingRecord,
    peak_rss_bytes, rss_bytes,
};
use crate::resume::{FrameRecord, PoseRecord, ResumeState};
use crate::sampler::MappingPlan;
use crate::saved::SceneMesh;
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
#[derive(Clone, Copy, Debug, PartialEq)]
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
    skipped: Vec<SkipRecord>,
    memory_samples: Vec<MemorySample>,
    frame_times: Vec<FrameTiming>,
    /// Times this run was resumed (0 for a fresh run).
    resumed: u32,
    /// Index of the newest frame with a pose.
    last_frame: usize,
    depth_max_m: f32,
    /// The turn-back rule's state since the last keyframe.
    turn_back: TurnBack,
    /// Keyframes the turn-back rule made.
    turn_back_keyframes: usize,
}

/// Runs the full pipeline on `dataset` with the neural field and writes the run folder `out_dir`.
pub fn run(
    dataset: &dyn Dataset,
    cfg: &SlamConfig,
    out_dir: &Path,
    hooks: &mut dyn RunObserver,
) -> Result<RunSummary, SlamError> {
    run_with_model(dataset, cfg, out_dir, hooks, &mut |scene_box, _cam| {
        crate::neural::NeuralModel::boxed(cfg, scene_box)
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
    session(dataset, cfg, out_dir, hooks, factory, None)
}

/// Continues the interrupted run in `out_dir` (see [`RunObserver::should_stop`]) on the same
/// `dataset`, with the run's own `config.toml` plus `overrides` (`--set KEY=VALUE`; for example a
/// larger `run.max_frames`). For a deterministic run the result equals an uninterrupted run's,
/// bit for bit. The run folder is updated in place.
pub fn resume(
    dataset: &dyn Dataset,
    out_dir: &Path,
    overrides: &[String],
    hooks: &mut dyn RunObserver,
) -> Result<RunSummary, SlamError> {
    let cfg = SlamConfig::load(Some(&out_dir.join("config.toml")), overrides)?;
    let resumed = crate::resume::load(out_dir)?;
    session(
        dataset,
        &cfg,
        out_dir,
        hooks,
        &mut |scene_box, _cam| crate::neural::NeuralModel::boxed(&cfg, scene_box),
        Some(resumed),
    )
}

/// Consecutive unreadable frames after which the source is taken as gone: the run then stops as
/// if interrupted, before the first of them, so a resume retries them once the files are back.
const MAX_CONSECUTIVE_SKIPS: usize = 50;

/// Resident memory is sampled into `metrics.json` every this many processed frames.
const MEMORY_SAMPLE_EVERY: usize = 25;

/// One run session: fresh, or continuing `resumed`.
fn session(
    dataset: &dyn Dataset,
    cfg: &SlamConfig,
    out_dir: &Path,
    hooks: &mut dyn RunObserver,
    factory: &mut ModelFactory<'_>,
    resumed: Option<(ResumeState, KeyframeStore)>,
) -> Result<RunSummary, SlamError> {
    let t_start = Instant::now();
    cfg.validate()?;
    let cam = dataset.camera();
    cam.validate()?;
    std::fs::create_dir_all(out_dir).map_err(|e| SlamError::os(out_dir, e))?;
    let config_path = out_dir.join("config.toml");
    std::fs::write(&config_path, cfg.to_toml_string()?).map_err(|e| SlamError::os(&config_path, e))?;
    let log_path = out_dir.join("log.txt");
    let mut log = if resumed.is_some() { RunLog::append(&log_path)? } else { RunLog::create(&log_path)? };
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
    // Live extras (mesh, rendered views) only when an observer asks: a plain run pays nothing.
    let live = hooks.live_request().filter(|r| r.every_frames >= 1);
    let mut live_s = 0.0;

    let t_loop = Instant::now();
    let fresh = resumed.is_none();
    let (mut p, scene_box, next, mut processed, prior_loop_s) = match resumed {
        Some((state, store)) => {
            let state_path = out_dir.join(crate::resume::STATE_FILE);
            if state.dataset != dataset.name() || state.dataset_frames != dataset.len() {
                return Err(SlamError::Resume {
                    path: state_path,
                    msg: format!(
                        "the run was on `{}` ({} frames), not on `{}` ({} frames)",
                        state.dataset,
                        state.dataset_frames,
                        dataset.name(),
                        dataset.len()
                    ),
                });
            }
            let scene_box = Aabb::new(Vec3::from(state.scene_box_min), Vec3::from(state.scene_box_max));
            let mut model = factory(&scene_box, &cam)?;
            model.restore(&out_dir.join("field.safetensors"), state.model_counter)?;
            let (next, processed, loop_s) = (state.next_frame, state.processed, state.loop_s);
            let p = Pipeline::from_state(cfg, cam, model, store, state, &state_path)?;
            log.info(
                hooks,
                &format!("resumed at frame {next}: {processed} frames processed, {} keyframes", p.store.len()),
            )?;
            (p, scene_box, next, processed, loop_s)
        }
        None => {
            let (p, scene_box, first_index) = start_map(dataset, cfg, cam, &mut log, hooks, factory, start, end)?;
            (p, scene_box, first_index + 1, 1, 0.0)
        }
    };
    if fresh {
        // The first frame's live view (a resumed run has sent it before).
        live_s += p.send_live(hooks, &mut log, live.as_ref(), processed, next - 1, &scene_box)?;
    }

    let mut stopped_at = None;
    // A run of unreadable frames: where it began and the state before it (velocity history,
    // skip records), so a stop on a long run rewinds to its start and a resume retries them.
    let mut streak: Option<Streak> = None;
    for i in next..end {
        if hooks.should_stop() {
            log.warn(hooks, &format!("stop requested: stopping before frame {i}"))?;
            stopped_at = Some(i);
            break;
        }
        let t_frame = Instant::now();
        let t = Instant::now();
        let read = read_frame(dataset, i, &p.cam);
        p.timings.io_s += t.elapsed().as_secs_f64();
        let frame = match read {
            Ok(frame) => frame,
            Err(FrameError::Fatal(e)) => return Err(e),
            Err(FrameError::Skip(reason)) => {
                log.warn(hooks, &format!("frame {i}: skipped: {reason}"))?;
                let run =
                    *streak.get_or_insert(Streak { first: i, prev: p.prev, prev2: p.prev2, skipped: p.skipped.len() });
                p.skip(i, reason);
                if i + 1 - run.first >= MAX_CONSECUTIVE_SKIPS {
                    log.warn(
                        hooks,
                        &format!(
                            "frames {}..={i} could not be read: stopping before frame {}; resume this run \
                             folder once they are readable",
                            run.first, run.first
                        ),
                    )?;
                    (p.prev, p.prev2) = (run.prev, run.prev2);
                    p.skipped.truncate(run.skipped);
                    stopped_at = Some(run.first);
                    break;
                }
                continue;
            }
        };
        streak = None;
        let (tracking0_s, mapping0_s) = (p.timings.tracking_s, p.timings.mapping_s);
        let outcome = p.process(&frame, min_valid(&frame))?;
        p.frame_times.push(FrameTiming {
            frame: i,
            time_s: t_frame.elapsed().as_secs_f64(),
            tracking_s: p.timings.tracking_s - tracking0_s,
            mapping_s: p.timings.mapping_s - mapping0_s,
            keyframe: outcome.is_keyframe,
        });
        processed += 1;
        for flag in &outcome.flags {
            log.warn(hooks, &format!("frame {i}: {}", describe_flag(flag)))?;
        }
        if outcome.is_keyframe {
            let why = if outcome.turn_back { " (turn-back)" } else { "" };
            log.info(hooks, &format!("frame {i}: keyframe {}{why}", p.store.len() - 1))?;
        }
        hooks.on_frame(&FrameProgress {
            frame_index: i,
            processed,
            total: end - start,
            keyframes: p.store.len(),
            tracking_loss: outcome.tracking_loss,
            frame_time_s: p.frame_times.last().map_or(0.0, |t| t.time_s),
            is_keyframe: outcome.is_keyframe,
            flags: outcome.flags,
        });
        let is_keyframe = outcome.is_keyframe;
        hooks.on_frame_data(&FrameData { frame: &frame, camera: &p.cam, world_from_cam: p.prev, is_keyframe });
        live_s += p.send_live(hooks, &mut log, live.as_ref(), processed, i, &scene_box)?;
        if processed.is_multiple_of(MEMORY_SAMPLE_EVERY) {
            p.sample_memory(i);
        }
    }
    if live.is_some() {
        log.info(hooks, &format!("live viewer extras (mesh, renders): {live_s:.2} s, inside the loop time"))?;
    }
    let loop_s = prior_loop_s + t_loop.elapsed().as_secs_f64();
    p.finish(dataset, out_dir, &mut log, hooks, &scene_box, processed, loop_s, t_start, stopped_at)
}

/// A fresh start: finds the first usable frame (valid depth; a ground-truth pose in `gt_poses`
/// mode), sets up the scene box and the model, and maps that frame. Returns the pipeline, the
/// scene box and the first frame's index.
#[allow(clippy::too_many_arguments)]
fn start_map<'a>(
    dataset: &dyn Dataset,
    cfg: &'a SlamConfig,
    cam: PinholeCamera,
    log: &mut RunLog,
    hooks: &mut dyn RunObserver,
    factory: &mut ModelFactory<'_>,
    start: usize,
    end: usize,
) -> Result<(Pipeline<'a>, Aabb, usize), SlamError> {
    let depth_max_m = cfg.render.depth_max_m as f32;
    let min_valid = |f: &Frame| {
        let n = f.depth_m.len().max(1);
        f.num_valid_depth(depth_max_m) as f64 / n as f64
    };
    let mut timings = PhaseTimings::default();
    let mut skipped = Vec::new();
    let mut no_depth = Vec::new();
    let mut first: Option<Frame> = None;
    for i in start..end {
        let t = Instant::now();
        let read = read_frame(dataset, i, &cam);
        timings.io_s += t.elapsed().as_secs_f64();
        let frame = match read {
            Ok(frame) => frame,
            Err(FrameError::Fatal(e)) => return Err(e),
            Err(FrameError::Skip(reason)) => {
                log.warn(hooks, &format!("frame {i}: skipped before the map starts: {reason}"))?;
                skipped.push(SkipRecord { frame: i, reason });
                continue;
            }
        };
        let usable_depth = min_valid(&frame) >= cfg.tracking.min_valid_depth_fraction && min_valid(&frame) > 0.0;
        let usable_pose = !cfg.run.gt_poses || frame.world_from_cam_gt.is_some();
        if usable_depth && usable_pose {
            first = Some(frame);
            break;
        }
        let why = if usable_depth { "no ground-truth pose (gt_poses mode)" } else { "no valid depth" };
        log.warn(hooks, &format!("frame {i}: skipped before the map starts: {why}"))?;
        skipped.push(SkipRecord { frame: i, reason: format!("{why} before the map started") });
        no_depth.push(i);
    }
    let Some(first) = first else {
        return Err(SlamError::BadSequence {
            dataset: dataset.name(),
            msg: format!(
                "none of frames {start}..{end} is readable with valid depth{}",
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

    let mut p = Pipeline::new(cfg, cam, model, pose0);
    p.timings = timings;
    p.skipped = skipped;
    p.flagged =
        no_depth.iter().map(|&frame| FlagRecord { frame, flags: vec![FrameFlag::SkippedBeforeStart] }).collect();
    let t = Instant::now();
    p.initialise(&first, pose0)?;
    let dt = t.elapsed().as_secs_f64();
    p.timings.first_frame_mapping_s = dt;
    p.frame_times.push(FrameTiming { frame: first.index, time_s: dt, tracking_s: 0.0, mapping_s: dt, keyframe: true });
    log.info(
        hooks,
        &format!("frame {}: map initialised ({} iterations, {dt:.2} s)", first.index, cfg.mapping.first_frame_iters),
    )?;
    hooks.on_frame(&FrameProgress {
        frame_index: first.index,
        processed: 1,
        total: end - start,
        keyframes: p.store.len(),
        tracking_loss: None,
        frame_time_s: dt,
        is_keyframe: true,
        flags: Vec::new(),
    });
    hooks.on_frame_data(&FrameData { frame: &first, camera: &p.cam, world_from_cam: pose0, is_keyframe: true });
    Ok((p, scene_box, first.index))
}

/// The start of a run of unreadable frames, with the state just before it.
#[derive(Clone, Copy)]
struct Streak {
    first: usize,
    prev: Se3,
    prev2: Option<Se3>,
    skipped: usize,
}

/// Why a frame could not be used.
enum FrameError {
    /// This frame only (a corrupt or missing file, another size): skip it, log it, go on.
    Skip(String),
    /// The source itself is broken: the run cannot go on.
    Fatal(SlamError),
}

/// Reads frame `index` and checks it against the camera.
fn read_frame(dataset: &dyn Dataset, index: usize, cam: &PinholeCamera) -> Result<Frame, FrameError> {
    match dataset.frame(index) {
        Ok(frame) => match frame.check_size(cam) {
            Ok(()) => Ok(frame),
            Err(why) => Err(FrameError::Skip(why)),
        },
        Err(e) if e.is_frame_local() => Err(FrameError::Skip(e.to_string())),
        Err(e) => Err(FrameError::Fatal(e.into())),
    }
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
    /// The keyframe came from the turn-back rule, not the overlap rule.
    turn_back: bool,
    flags: Vec<FrameFlag>,
}

impl Outcome {
    /// A frame that was not mapped, hence no keyframe.
    fn unmapped(tracking_loss: Option<f64>, flags: Vec<FrameFlag>) -> Self {
        Self { tracking_loss, is_keyframe: false, turn_back: false, flags }
    }
}

impl<'a> Pipeline<'a> {
    /// A pipeline before its first frame, whose pose will be `pose0`.
    fn new(cfg: &'a SlamConfig, cam: PinholeCamera, model: Box<dyn SceneModel>, pose0: Se3) -> Self {
        Self {
            cfg,
            cam,
            model,
            store: KeyframeStore::new(),
            tracker: Tracker::new(cam),
            mapper: Mapper::new(cam),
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
            timings: PhaseTimings::default(),
            tracking: Vec::new(),
            flagged: Vec::new(),
            skipped: Vec::new(),
            memory_samples: Vec::new(),
            frame_times: Vec::new(),
            resumed: 0,
            last_frame: 0,
            depth_max_m: cfg.render.depth_max_m as f32,
            turn_back: TurnBack::default(),
            turn_back_keyframes: 0,
        }
    }

    /// The pipeline of an interrupted run, from its saved state (the model already restored).
    fn from_state(
        cfg: &'a SlamConfig,
        cam: PinholeCamera,
        model: Box<dyn SceneModel>,
        store: KeyframeStore,
        state: ResumeState,
        state_path: &Path,
    ) -> Result<Self, SlamError> {
        let bad = |what: String| SlamError::Resume { path: state_path.to_path_buf(), msg: what };
        let pose = |r: &PoseRecord, what: &str| r.to_pose().map_err(|e| bad(format!("{what}: {e}")));
        let mut p = Self::new(cfg, cam, model, pose(&state.prev, "prev")?);
        p.store = store;
        p.prev2 = state.prev2.as_ref().map(|r| pose(r, "prev2")).transpose()?;
        p.detector.restore(&state.detector);
        p.poses = state
            .frames
            .iter()
            .enumerate()
            .map(|(i, f)| {
                Ok(FramePose {
                    timestamp: f.timestamp,
                    anchor_keyframe: f.anchor_keyframe,
                    kf_from_cam: pose(&f.kf_from_cam, &format!("frame record {i}"))?,
                    gt: f.gt.as_ref().map(|g| pose(g, &format!("frame record {i} ground truth"))).transpose()?,
                })
            })
            .collect::<Result<_, SlamError>>()?;
        p.timings = state.timings;
        p.tracking = state.tracking;
        p.flagged = state.flagged;
        p.skipped = state.skipped;
        p.memory_samples = state.memory_samples;
        p.frame_times = state.frame_times;
        p.resumed = state.resumed + 1;
        p.turn_back = TurnBack { peak: state.turn_back_peak };
        p.turn_back_keyframes = state.turn_back_keyframes;
        p.last_frame = state.next_frame.saturating_sub(1);
        Ok(p)
    }

    /// The state to resume from before frame `next_frame`.
    fn to_state(
        &self,
        dataset: &dyn Dataset,
        scene_box: &Aabb,
        next_frame: usize,
        processed: usize,
        loop_s: f64,
    ) -> ResumeState {
        let (scene_box_min, scene_box_max) = corners(scene_box);
        ResumeState {
            format: ResumeState::format_tag(),
            dataset: dataset.name(),
            dataset_frames: dataset.len(),
            next_frame,
            processed,
            resumed: self.resumed,
            scene_box_min,
            scene_box_max,
            model_counter: self.model.resume_counter(),
            prev: PoseRecord::from_pose(&self.prev),
            prev2: self.prev2.as_ref().map(PoseRecord::from_pose),
            detector: self.detector.state(),
            timings: self.timings,
            loop_s,
            frames: self
                .poses
                .iter()
                .map(|f| FrameRecord {
                    timestamp: f.timestamp,
                    anchor_keyframe: f.anchor_keyframe,
                    kf_from_cam: PoseRecord::from_pose(&f.kf_from_cam),
                    gt: f.gt.as_ref().map(PoseRecord::from_pose),
                })
                .collect(),
            keyframes: self.store.keyframes().iter().map(crate::resume::keyframe_record).collect(),
            tracking: self.tracking.clone(),
            flagged: self.flagged.clone(),
            skipped: self.skipped.clone(),
            memory_samples: self.memory_samples.clone(),
            frame_times: self.frame_times.clone(),
            turn_back_peak: self.turn_back.peak,
            turn_back_keyframes: self.turn_back_keyframes,
        }
    }

    /// The constant-velocity guess for the next frame (or the last pose when switched off).
    fn predict(&self) -> Se3 {
        match (self.cfg.tracking.constant_velocity, self.prev2) {
            (true, Some(prev2)) => constant_velocity(&prev2, &self.prev),
            _ => self.prev,
        }
    }

    /// A frame that could not be read: listed with its reason, no trajectory row. The camera kept
    /// moving meanwhile, so the velocity history advances by the predicted step, and the next
    /// frame's guess spans both intervals.
    fn skip(&mut self, frame: usize, reason: String) {
        self.skipped.push(SkipRecord { frame, reason });
        let predicted = self.predict();
        self.prev2 = Some(self.prev);
        self.prev = predicted;
    }

    /// Appends a resident-memory sample after `frame`.
    fn sample_memory(&mut self, frame: usize) {
        self.memory_samples.push(MemorySample {
            frame,
            keyframes: self.store.len(),
            keyframe_store: self.store.memory_bytes(),
            rss: rss_bytes(),
        });
    }

    /// Memory by owner at this point.
    fn memory_account(&self) -> MemoryAccount {
        let model: std::collections::BTreeMap<&str, usize> = self.model.memory_bytes().into_iter().collect();
        let get = |k: &str| model.get(k).copied().unwrap_or(0);
        let per_frame_records = self.poses.capacity() * size_of::<FramePose>()
            + self.tracking.capacity() * size_of::<TrackingRecord>()
            + self
                .flagged
                .iter()
                .map(|f| size_of::<FlagRecord>() + f.flags.capacity() * size_of::<FrameFlag>())
                .sum::<usize>()
            + self.skipped.iter().map(|r| size_of::<SkipRecord>() + r.reason.capacity()).sum::<usize>()
            + self.memory_samples.capacity() * size_of::<MemorySample>();
        let buffers = self.tracker.memory_bytes() + self.mapper.memory_bytes() + get("kernel_batch");
        let mut m = MemoryAccount {
            parameters: self.model.param_bytes(),
            optimizer_state: get("optimizer_state"),
            gradient_buffers: get("gradient_buffers"),
            keyframe_store: self.store.memory_bytes(),
            keyframe_depth_for_meshing: self.store.depth_limit_bytes(),
            per_frame_records,
            buffers,
            accounted: 0,
            peak_rss: peak_rss_bytes(),
            rss_at_end: rss_bytes(),
            samples: self.memory_samples.clone(),
        };
        m.accounted =
            m.parameters + m.optimizer_state + m.gradient_buffers + m.keyframe_store + m.per_frame_records + m.buffers;
        m
    }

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
        self.last_frame = frame.index;
    }

    fn flag(&mut self, frame: usize, flags: &[FrameFlag]) {
        if !flags.is_empty() {
            self.flagged.push(FlagRecord { frame, flags: flags.to_vec() });
        }
    }

    /// One frame after the first.
    fn process(&mut self, frame: &Frame, valid_fraction: f64) -> Result<Outcome, SlamError> {
        let cfg = self.cfg;
        let predicted = self.predict();
        let mut flags = Vec::new();
        if valid_fraction < cfg.tracking.min_valid_depth_fraction || valid_fraction == 0.0 {
            flags.push(FrameFlag::NoDepth { valid_fraction });
            self.flag(frame.index, &flags);
            self.record(frame, predicted);
            return Ok(Outcome::unmapped(None, flags));
        }

        // Pose: ground truth, or tracking from the prediction.
        let (mut pose, loss) = if cfg.run.gt_poses {
            match frame.world_from_cam_gt {
                Some(gt) => (gt, f64::NAN),
                None => {
                    flags.push(FrameFlag::NoGroundTruth);
                    self.flag(frame.index, &flags);
                    self.record(frame, predicted);
                    return Ok(Outcome::unmapped(None, flags));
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
        // No finite loss at all: the model cannot judge this frame, so it is not mapped either
        // (its loss would poison the window shares); the guess is kept.
        let unjudged = flags.contains(&FrameFlag::NonFiniteLoss);
        if !flags.is_empty() && (cfg.tracking.skip_mapping_on_failure || unjudged) {
            self.flag(frame.index, &flags);
            self.record(frame, pose);
            return Ok(Outcome::unmapped(tracking_loss, flags));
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
        // A flagged frame (loss or pose jump: outlier depth, a failure) is mapped but never stored
        // as a keyframe, so what it saw does not stay in the map's replay for good; nor does it feed
        // the turn-back rule, whose unseen share a wrong pose would inflate.
        let by_overlap = flags.is_empty() && overlap.is_some_and(|o| o < cfg.keyframes.overlap_threshold);
        let by_turn_back = !by_overlap && flags.is_empty() && cfg.keyframes.turn_back && overlap.is_some() && {
            let unseen = unseen_fraction(
                &self.cam,
                &frame.depth_m,
                &pose,
                self.store.keyframes().iter().rev().map(|k| &k.world_from_cam),
                cfg.keyframes.overlap_stride_px,
                self.depth_max_m,
            );
            unseen.is_some_and(|u| {
                self.turn_back.observe(u, cfg.keyframes.turn_back_min_unseen, cfg.keyframes.overlap_threshold)
            })
        };
        let is_keyframe = by_overlap || by_turn_back;
        if is_keyframe {
            self.turn_back.reset();
            self.turn_back_keyframes += usize::from(by_turn_back);
        }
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
        Ok(Outcome { tracking_loss, is_keyframe, turn_back: by_turn_back, flags })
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

    fn extract_mesh(&self, bounds: Option<&Aabb>) -> Result<SceneMesh, SlamError> {
        self.extract_mesh_with_voxel(bounds, self.cfg.mesh.voxel_m)
    }

    fn extract_mesh_with_voxel(&self, bounds: Option<&Aabb>, voxel_m: f64) -> Result<SceneMesh, SlamError> {
        let Some(bounds) = bounds else {
            return Ok(SceneMesh { mesh: TriMesh::default(), carved_faces: 0 });
        };
        let kfs = self.store.keyframes();
        let poses: Vec<Se3> = kfs.iter().map(|k| k.world_from_cam).collect();
        let limits: Vec<&s3slam_mesh::DepthLimit> = kfs.iter().map(|k| &k.depth_limit).collect();
        let views = crate::saved::observed_views(&self.cam, &poses, Some(&limits), self.cfg.mesh.depth_margin_m);
        let carving = crate::saved::carving(self.cfg, &self.cam, &poses, Some(&limits));
        crate::saved::mesh_scene(
            self.model.as_ref(),
            bounds,
            &views,
            voxel_m,
            self.cfg.render.depth_max_m,
            carving.as_ref(),
        )
    }

    /// Sends a [`LiveView`] when `live` asks for one after `processed` frames, with the live mesh
    /// and the view rendered at frame `frame_index`'s pose if asked; returns the seconds spent.
    /// A failed live mesh or render is logged, not fatal: the viewer must not end the run.
    fn send_live(
        &self,
        hooks: &mut dyn RunObserver,
        log: &mut RunLog,
        live: Option<&LiveRequest>,
        processed: usize,
        frame_index: usize,
        scene_box: &Aabb,
    ) -> Result<f64, SlamError> {
        let Some(req) = live.filter(|r| processed.is_multiple_of(r.every_frames)) else {
            return Ok(0.0);
        };
        let t = Instant::now();
        let mut mesh = None;
        if let Some(voxel_m) = req.mesh_voxel_m {
            match self.extract_mesh_with_voxel(self.mesh_bounds(scene_box).as_ref(), voxel_m) {
                Ok(m) => mesh = Some(m.mesh),
                Err(e) => log.warn(hooks, &format!("frame {frame_index}: live mesh failed: {e}"))?,
            }
        }
        let world_from_cam = self.prev;
        let camera = req.render_downscale.map(|s| {
            let s = s.max(1);
            self.cam.scaled((self.cam.width / s).max(1), (self.cam.height / s).max(1))
        });
        let mut view = None;
        if let Some(camera) = &camera {
            match self.model.render_view(camera, &world_from_cam) {
                Ok(v) => view = Some(v),
                Err(e) => log.warn(hooks, &format!("frame {frame_index}: live render failed: {e}"))?,
            }
        }
        let rendered =
            view.as_ref().zip(camera.as_ref()).map(|(view, camera)| RenderedFrame { camera, world_from_cam, view });
        self.send_view(hooks, frame_index, mesh.as_ref(), rendered, false);
        Ok(t.elapsed().as_secs_f64())
    }

    /// Hands the refined trajectory, the keyframes and `mesh` to the observer.
    fn send_view(
        &self,
        hooks: &mut dyn RunObserver,
        frame_index: usize,
        mesh: Option<&TriMesh>,
        rendered: Option<RenderedFrame<'_>>,
        is_final: bool,
    ) {
        let trajectory = self.trajectory();
        let keyframes: Vec<KeyframePose> = self
            .store
            .keyframes()
            .iter()
            .map(|k| KeyframePose { frame_index: k.frame_index, world_from_cam: k.world_from_cam })
            .collect();
        hooks.on_live(&LiveView {
            frame_index,
            trajectory: &trajectory,
            keyframes: &keyframes,
            mesh,
            rendered,
            is_final,
        });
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
        stopped_at: Option<usize>,
    ) -> Result<RunSummary, SlamError> {
        let trajectory = self.trajectory();
        let t = Instant::now();
        let mesh_bounds = self.mesh_bounds(scene_box);
        let SceneMesh { mesh, carved_faces } = self.extract_mesh(mesh_bounds.as_ref())?;
        self.timings.mesh_s = t.elapsed().as_secs_f64();
        self.send_view(hooks, self.last_frame, Some(&mesh), None, true);
        log.info(
            hooks,
            &format!(
                "mesh: {} vertices, {} faces, {} faces carved as seen-through free space ({:.2} s)",
                mesh.num_vertices(),
                mesh.num_faces(),
                carved_faces,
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
        // A prior session's time is in `timings` already (resumed runs).
        self.timings.total_s += t_start.elapsed().as_secs_f64();
        match stopped_at {
            Some(next) => {
                let state = self.to_state(dataset, scene_box, next, processed, loop_s);
                crate::resume::save(out_dir, &state, &self.store)?;
                log.warn(
                    hooks,
                    &format!(
                        "interrupted before frame {next}: run folder written; continue with `s3slam run DATASET --resume {}`",
                        out_dir.display()
                    ),
                )?;
            }
            None => crate::resume::remove(out_dir)?,
        }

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
        let frames = trajectory.len();
        let per_frame = |s: f64| if processed > 0 { s / processed as f64 } else { 0.0 };
        let (scene_box_min, scene_box_max) = corners(scene_box);
        let mut skipped_frames = self.skipped.clone();
        skipped_frames.sort_by_key(|r| r.frame);
        let memory = self.memory_account();
        let metrics = RunMetrics {
            dataset: dataset.name(),
            frames,
            keyframes: self.store.len(),
            turn_back_keyframes: self.turn_back_keyframes,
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
            mesh_carved_faces: carved_faces,
            skipped_frames,
            n_flagged: self.flagged.len(),
            tracking: self.tracking,
            flagged: self.flagged,
            interrupted: stopped_at.is_some(),
            resumed: self.resumed,
            memory,
            frame_times: self.frame_times,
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
            interrupted: stopped_at.is_some(),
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
