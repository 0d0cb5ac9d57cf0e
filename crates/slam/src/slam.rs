//! The SLAM step core (paper §5; docs/model.md §Per-frame flow): [`Slam::step`] takes one RGB-D
//! frame and returns its pose. The first frame with valid depth starts the map (ground-truth pose
//! if any, else identity; `mapping.first_frame_iters` mapping iterations, paper §5.3); every later
//! frame goes constant-velocity guess → tracking (§5.1) → failure checks → keyframe decision
//! (§5.2) → hierarchical BA (§5.3).
//!
//! The core composes parts that own their state: the [`MotionModel`], the [`Tracker`] and its
//! [`FailureDetector`], the [`KeyframeSelector`], the [`Mapper`] with the [`KeyframeStore`], and the
//! scene model. Each part's state serialises as one piece into the resume state
//! ([`crate::resume`]); the [`RunRecords`] feed both the resume state and `metrics.json`.
//!
//! Frame poses are stored relative to the newest keyframe at the time they were estimated, so
//! later HBA refinements of that keyframe carry over to the frames it anchors (as Co-SLAM does).

use crate::SlamError;
use crate::config::TrackingMethod;
use crate::config::{AutoCenter, SceneBounds, SlamConfig};
use crate::keyframe::{Candidate, Keyframe, KeyframeReason, KeyframeSelector, KeyframeStore};
use crate::mapper::{CurrentFrame, MapParams, Mapper};
use crate::meshing::SceneMesh;
use crate::model::{SceneModel, SceneQuery};
use crate::pose_adam::PoseAdamParams;
use crate::pose_gn::GnParams;
use crate::records::RefinementRecord;
use crate::records::{
    FlagRecord, FrameTiming, MemoryAccount, MemorySample, RunMetrics, RunRecords, SkipRecord, TrackingRecord,
};
use crate::refinement::RefinementStore;
use crate::resume::{KeyframeRecord, exact_pose, exact_pose_opt};
use crate::rolling_shutter;
use crate::run_folder::{KeyframeRow, RunFolder, RunInfo, SubmapField, files};
use crate::sampler::MappingPlan;
use crate::scene::{
    MIN_INSIDE_FRACTION, SUBMAP_MIN_INSIDE_FRACTION, SUBMAP_MIN_TRAVEL_SIDES, auto_scene_box, inside_fraction,
    observed_bounds,
};
use crate::submaps::{LoopEdge, Submap};
use crate::surface_voxels::SurfaceVoxels;
use crate::tracker::{FailureDetector, FrameFlag, TrackMethod, TrackParams, Tracker, constant_velocity};
use s3slam_io::Frame;
use s3slam_math::{Aabb, PinholeCamera, Rng, Se3, Tangent6, Trajectory, TriMesh, Vec3};
use serde::{Deserialize, Serialize};
use std::time::Instant;

/// The `dataset` name of a run folder written by [`Slam::save`].
pub const LIBRARY_DATASET: &str = "frames fed to Slam::step";

/// Builds the scene model once the scene box (from the first frame) and the camera are known.
pub type ModelFactory = dyn FnMut(&Aabb, &PinholeCamera) -> Result<Box<dyn SceneModel>, SlamError> + Send;

/// Pixel stride of the inside-the-box check: 1/16 of a frame's pixels judge the share well enough
/// (about 0.1 ms on a 640×480 frame).
const INSIDE_STRIDE_PX: usize = 4;

/// RNG sub-streams, one per purpose and frame, so that a skipped step does not shift the others.
#[derive(Clone, Copy)]
enum Stream {
    Tracking = 0,
    Mapping = 1,
    KeyframePixels = 2,
    Submap = 3,
}

fn stream(root: &Rng, frame: usize, s: Stream) -> Rng {
    root.fork(frame as u64 * 4 + s as u64)
}

/// Sub-stream of a frame's mapping stream (plus the submap index) that picks its refinement pixels.
const REFINE_PIXELS_TAG: u64 = 0x5245_4649_0000_0000;

/// The root stream of the final refinement's ray draws, forked per submap.
const REFINE_DRAWS_TAG: u64 = u64::MAX;

/// The constant-velocity motion model's memory: the newest two poses.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct MotionModel {
    /// Newest pose.
    #[serde(with = "exact_pose")]
    pub prev: Se3,
    /// The one before, if any.
    #[serde(with = "exact_pose_opt", default, skip_serializing_if = "Option::is_none")]
    pub prev2: Option<Se3>,
}

impl MotionModel {
    /// The guess for the next frame: `prev · (prev2⁻¹ · prev)` when `constant_velocity` is on and
    /// two poses are known, else the newest pose.
    pub fn predict(&self, constant_velocity_on: bool) -> Se3 {
        match (constant_velocity_on, self.prev2) {
            (true, Some(prev2)) => constant_velocity(&prev2, &self.prev),
            _ => self.prev,
        }
    }

    /// The newest frame-to-frame motion ξ = log(prev2⁻¹·prev) (right-multiplied, per frame), if
    /// two poses are known: what the constant-velocity model expects the next frame to move.
    pub fn motion_per_frame(&self) -> Option<Tangent6> {
        self.prev2.map(|prev2| (prev2.inverse() * self.prev).log())
    }

    /// Shifts the history by one pose.
    pub fn advance(&mut self, pose: Se3) {
        self.prev2 = Some(self.prev);
        self.prev = pose;
    }
}

/// Where a processed frame's pose lives: relative to the keyframe that was newest when it was estimated.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct FramePose {
    /// Timestamp, seconds.
    pub timestamp: f64,
    /// Index of the anchor keyframe in the store.
    pub anchor_keyframe: usize,
    /// Pose relative to the anchor.
    #[serde(with = "exact_pose")]
    pub kf_from_cam: Se3,
    /// Ground-truth pose, when the input has one.
    #[serde(with = "exact_pose_opt", default, skip_serializing_if = "Option::is_none")]
    pub gt: Option<Se3>,
}

/// What happened to one frame.
#[derive(Clone, Debug, PartialEq)]
pub struct StepOutcome {
    /// Index of the frame in the stream.
    pub frame_index: usize,
    /// Its estimated pose; `None` when the frame was skipped before the map could start.
    pub world_from_cam: Option<Se3>,
    /// Whether, and by which rule, the frame became a keyframe.
    pub keyframe: Option<KeyframeReason>,
    /// Flags raised (tracking failure, missing depth, jumps).
    pub flags: Vec<FrameFlag>,
    /// Tracking losses (`None` when not tracked: first frame, no depth, ground-truth poses).
    pub tracking: Option<TrackingRecord>,
    /// Why the frame was skipped before the map started, if it was.
    pub skipped: Option<String>,
    /// Wall time of this step's parts, seconds.
    pub timing: FrameTiming,
}

impl StepOutcome {
    /// The best tracking loss, when finite.
    pub fn tracking_loss(&self) -> Option<f64> {
        self.tracking.map(|t| t.best_loss).filter(|l| l.is_finite())
    }
}

/// What a run folder's outputs hold besides the files themselves.
pub struct Outputs {
    /// The mesh written to `mesh.ply`.
    pub mesh: SceneMesh,
    /// The box it was extracted in (`None` when nothing was observed).
    pub mesh_bounds: Option<Aabb>,
}

/// What `metrics.json` needs from whoever drove the core.
pub(crate) struct RunContext {
    pub dataset: String,
    pub processed: usize,
    pub loop_s: f64,
    pub resumed: u32,
    pub interrupted: bool,
    pub memory_samples: Vec<MemorySample>,
}

/// A keyframe's current (HBA-refined) pose.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct KeyframePose {
    /// Index of the keyframe's frame in the stream.
    pub frame_index: usize,
    /// Its pose.
    pub world_from_cam: Se3,
}

/// The map once started: the active submap's box and scene model, the submaps before it, the
/// keyframes of all of them and every part with state.
struct Map {
    scene_box: Aabb,
    model: Box<dyn SceneModel>,
    /// The active submap's first keyframe, the gauge of its mapping (0 in the first submap).
    first_keyframe: usize,
    retired: Vec<Submap>,
    /// The active submap's `world_from_mapped`, once a loop moved it: its field answers in the frame
    /// it was mapped in, so tracking, mapping and rendering hand it poses through this.
    active_correction: Option<Se3>,
    /// The loops closed so far, for every later pose-graph solve.
    loops: Vec<LoopEdge>,
    store: KeyframeStore,
    tracker: Tracker,
    mapper: Mapper,
    selector: KeyframeSelector,
    detector: FailureDetector,
    motion: MotionModel,
    poses: Vec<FramePose>,
    /// The active submap's surface voxels, in its mapped frame (`None` with `mesh.surface_voxel_m = 0`).
    surface: Option<SurfaceVoxels>,
    /// Rays of every mapped frame for the final refinement (empty with `mapping.final_iters = 0`).
    refinement: RefinementStore,
}

/// One submap as meshing and the records see it.
struct SubmapView<'a> {
    scene_box: &'a Aabb,
    model: &'a dyn SceneModel,
    keyframes: std::ops::Range<usize>,
    /// `world_from_mapped`, once a loop moved it.
    correction: Option<Se3>,
    surface: Option<&'a SurfaceVoxels>,
}

impl SubmapView<'_> {
    /// `mapped_from_world`: its keyframes' current poses back in the frame its field was mapped in.
    fn mapped_from_world(&self) -> Option<Se3> {
        self.correction.map(|c| c.inverse())
    }
}

impl Map {
    /// Each submap's first keyframe, oldest first and the active one last.
    fn firsts(&self) -> Vec<usize> {
        self.retired.iter().map(|s| s.first_keyframe).chain([self.first_keyframe]).collect()
    }

    /// Every submap, oldest first and the active one last.
    fn submaps(&self) -> Vec<SubmapView<'_>> {
        let firsts = self.firsts();
        let ends = firsts.iter().skip(1).copied().chain([self.store.len()]);
        let parts = self
            .retired
            .iter()
            .map(|s| (&s.scene_box, s.model.as_ref(), s.correction, s.surface.as_ref()))
            .chain([(&self.scene_box, self.model.as_ref(), self.active_correction, self.surface.as_ref())]);
        parts
            .zip(firsts.iter().zip(ends))
            .map(|((scene_box, model, correction, surface), (&first, end))| SubmapView {
                scene_box,
                model,
                keyframes: first..end,
                correction,
                surface,
            })
            .collect()
    }

    /// Marks `frame`'s depth, seen from `world_from_cam`, in the active submap's surface voxels, and
    /// on a `mapped` frame the free space its rays crossed more than `trunc_m` in front of that depth.
    fn mark_surface(&mut self, frame: &Frame, cam: &PinholeCamera, world_from_cam: &Se3, limits: MarkLimits) {
        let mapped_from_cam = self.to_mapped(world_from_cam);
        if let Some(surface) = &mut self.surface {
            surface.mark_frame(&frame.depth_m, frame.width, cam, &mapped_from_cam, limits.depth_max_m);
            if limits.mapped {
                let (depth_max_m, trunc_m) = (limits.depth_max_m, limits.trunc_m);
                surface.mark_free_space(&frame.depth_m, frame.width, cam, &mapped_from_cam, depth_max_m, trunc_m);
            }
        }
    }

    /// A world pose in the frame the active submap's field was mapped in.
    fn to_mapped(&self, world_from_cam: &Se3) -> Se3 {
        self.active_correction.map_or(*world_from_cam, |c| c.inverse() * *world_from_cam)
    }

    /// Runs `f` with every keyframe pose and `pose` in the active submap's mapped frame, then moves
    /// them back to the world (nothing moves while no loop has moved the active submap).
    fn in_mapped_frame<T>(&mut self, pose: &mut Se3, f: impl FnOnce(&mut Map, &mut Se3) -> T) -> T {
        let Some(c) = self.active_correction else { return f(self, pose) };
        let inverse = c.inverse();
        for kf in self.store.keyframes_mut() {
            kf.world_from_cam = inverse * kf.world_from_cam;
        }
        *pose = inverse * *pose;
        let out = f(self, pose);
        for kf in self.store.keyframes_mut() {
            kf.world_from_cam = c * kf.world_from_cam;
        }
        *pose = c * *pose;
        out
    }

    /// Keeps `mapping.final_rays_per_frame` pixels of the mapped `frame`, at `world_from_cam`, for the
    /// active submap's final refinement. Its pixels come from their own stream of the frame, so keeping
    /// them changes nothing else.
    fn keep_for_refinement(
        &mut self,
        cfg: &SlamConfig,
        root: &Rng,
        frame: &Frame,
        world_from_cam: &Se3,
    ) -> Result<(), SlamError> {
        if cfg.mapping.final_iters == 0 {
            return Ok(());
        }
        // Tagged with the submap, so the hand-off frame draws other pixels for the new one.
        let submap = self.retired.len();
        let mut rng = stream(root, frame.index, Stream::Mapping).fork(REFINE_PIXELS_TAG + submap as u64);
        let n = cfg.mapping.final_rays_per_frame as usize;
        self.refinement.add(frame, submap, self.to_mapped(world_from_cam), n, &mut rng)
    }

    /// The submap keyframe `k` belongs to.
    fn submap_of(&self, k: usize) -> usize {
        self.firsts().iter().filter(|&&first| first <= k).count().saturating_sub(1)
    }

    /// The tracked path between the frames at timestamps `from_s` and `to_s`, metres.
    fn path_length_m(&self, from_s: f64, to_s: f64) -> f64 {
        let kfs = self.store.keyframes();
        let centres = self
            .poses
            .iter()
            .filter(|p| p.timestamp >= from_s && p.timestamp <= to_s)
            .map(|p| (kfs[p.anchor_keyframe].world_from_cam * p.kf_from_cam).translation);
        let (mut length, mut previous): (f64, Option<Vec3>) = (0.0, None);
        for c in centres {
            if let Some(p) = previous {
                length += (c - p).norm();
            }
            previous = Some(c);
        }
        length
    }

    /// Loop closure for the new keyframe `k` of frame `frame`, whose pose is `pose` (docs/model.md
    /// §Loop closure): the nearest keyframe of a submap older than the previous one is registered
    /// onto; an accepted revisit adds a loop edge, the pose graph over the submaps' anchors is
    /// solved with the first submap fixed (the world frame stays the first frame's), and every
    /// other submap moves rigidly, its keyframes with it; so do `pose` and the motion history,
    /// which lie in the active one. The judged candidate's record, or `None` when there was none.
    fn close_loop(
        &mut self,
        cam: &PinholeCamera,
        frame: usize,
        k: usize,
        pose: &mut Se3,
    ) -> Option<crate::records::LoopRecord> {
        use crate::loop_closure::{LoopDecision, LoopGate};
        use crate::submaps::{loop_edge, register_revisit, revisit_candidate, solve_corrections};
        let firsts = self.firsts();
        let active = firsts.len() - 1;
        let kfs = self.store.keyframes();
        let t = revisit_candidate(kfs, k, firsts[active - 1])?;
        let target_submap = self.submap_of(t);
        let (source, target) = (&kfs[k], &kfs[t]);
        let path_length_m = self.path_length_m(target.timestamp, source.timestamp);
        let mut judged = crate::records::LoopRecord {
            frame,
            keyframe: k,
            target_keyframe: t,
            target_submap,
            accepted: false,
            decision: "registration_failed".into(),
            distance_m: (source.world_from_cam.translation - target.world_from_cam.translation).norm(),
            path_length_m,
            inlier_fraction: 0.0,
            overlap_fraction: 0.0,
            rmse_m: 0.0,
            conditioning: 0.0,
            correction_m: 0.0,
            correction_rad: 0.0,
        };
        let Ok((registration, verdict)) = register_revisit(source, target, cam, path_length_m, &LoopGate::default())
        else {
            return Some(judged);
        };
        judged.inlier_fraction = registration.inlier_fraction;
        judged.overlap_fraction = registration.overlap_fraction;
        judged.rmse_m = registration.rmse_m;
        judged.conditioning = registration.conditioning;
        judged.correction_m = verdict.correction_m;
        judged.correction_rad = verdict.correction_rad;
        judged.decision = verdict.decision.name().into();
        if verdict.decision != LoopDecision::Accepted {
            return Some(judged);
        }
        let anchors: Vec<Se3> = firsts.iter().map(|&f| kfs[f].world_from_cam).collect();
        let edge = loop_edge(
            target_submap,
            active,
            &anchors[target_submap],
            &target.world_from_cam,
            &anchors[active],
            &source.world_from_cam,
            &registration.target_from_source,
        );
        let corrections: Vec<Se3> = self
            .retired
            .iter()
            .map(|s| s.correction)
            .chain([self.active_correction])
            .map(|c| c.unwrap_or_else(Se3::identity))
            .collect();
        let mut loops = self.loops.clone();
        loops.push(edge);
        let Ok(solved) = solve_corrections(&anchors, &corrections, &loops) else {
            judged.decision = "graph_failed".into();
            return Some(judged);
        };
        if !solved.iter().all(Se3::is_finite) {
            judged.decision = "graph_failed".into();
            return Some(judged);
        }
        // Move each submap's keyframes by the change of its correction (frames follow their anchor
        // keyframes).
        let ends: Vec<usize> = firsts.iter().skip(1).copied().chain([self.store.len()]).collect();
        let kfs = self.store.keyframes_mut();
        for (i, (&first, &end)) in firsts.iter().zip(&ends).enumerate() {
            let delta = solved[i] * corrections[i].inverse();
            for kf in &mut kfs[first..end] {
                kf.world_from_cam = delta * kf.world_from_cam;
            }
        }
        for (submap, c) in self.retired.iter_mut().zip(&solved) {
            submap.correction = Some(*c);
        }
        let delta = solved[active] * corrections[active].inverse();
        *pose = delta * *pose;
        self.motion.prev = delta * self.motion.prev;
        self.motion.prev2 = self.motion.prev2.map(|p| delta * p);
        self.active_correction = Some(solved[active]);
        self.loops = loops;
        judged.accepted = true;
        Some(judged)
    }
}

/// The core's state between frames, for the resume state (the model's parameters and the keyframes'
/// arrays go to their own files).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SlamState {
    /// Scene box, metres.
    pub scene_box_min: [f64; 3],
    /// Scene box, metres.
    pub scene_box_max: [f64; 3],
    /// The scene model's resume counter ([`SceneModel::resume_counter`]).
    pub model_counter: u64,
    /// The motion model.
    pub motion: MotionModel,
    /// The failure detector.
    pub detector: crate::tracker::DetectorState,
    /// The keyframe rules.
    pub selector: KeyframeSelector,
    /// Processed frames' poses.
    pub frames: Vec<FramePose>,
    /// Keyframes without their arrays, oldest first.
    pub keyframes: Vec<KeyframeRecord>,
    /// The records so far.
    pub records: RunRecords,
    /// The active submap's first keyframe (0 while there is one submap).
    #[serde(default)]
    pub first_keyframe: usize,
    /// The submaps before the active one, oldest first (their fields go to their own files).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub retired_submaps: Vec<SubmapState>,
    /// The loops closed so far.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub loops: Vec<LoopEdge>,
    /// The active submap's loop-closure correction, `world_from_mapped`, once a loop moved it.
    #[serde(with = "exact_pose_opt", default, skip_serializing_if = "Option::is_none")]
    pub active_correction: Option<Se3>,
    /// The mapped frames kept for the final refinement, oldest first (their rays are in the arrays).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub refinement_frames: Vec<crate::resume::RefinementFrameRecord>,
}

/// A retired submap in the resume state.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SubmapState {
    /// Its box, metres.
    pub scene_box_min: [f64; 3],
    /// See `scene_box_min`.
    pub scene_box_max: [f64; 3],
    /// Its model's resume counter.
    pub model_counter: u64,
    /// Its first keyframe.
    pub first_keyframe: usize,
    /// Its loop-closure correction, `world_from_mapped`, once a loop moved it.
    #[serde(with = "exact_pose_opt", default, skip_serializing_if = "Option::is_none")]
    pub correction: Option<Se3>,
}

/// Where the core stands before a run of unreadable frames, to rewind to it.
#[derive(Clone, Copy, Debug)]
pub(crate) struct SkipMark {
    motion: Option<MotionModel>,
    skipped: usize,
}

/// The SLAM system, driven one frame at a time.
pub struct Slam {
    cfg: SlamConfig,
    cam: PinholeCamera,
    rng: Rng,
    depth_max_m: f32,
    factory: Box<ModelFactory>,
    map: Option<Map>,
    records: RunRecords,
    /// What the active model's training held (optimiser state, gradient buffers) when a finished
    /// run froze it before its final meshing; `metrics.json` still reports it.
    released_training: Vec<(&'static str, usize)>,
    /// Bytes the final refinement's kept rays held before it freed them, for the memory record.
    released_refinement: usize,
}

impl Slam {
    /// A system for frames of `cam` with the S3-SLAM neural field.
    pub fn new(cfg: SlamConfig, cam: PinholeCamera) -> Result<Self, SlamError> {
        let field_cfg = cfg.clone();
        Self::with_model(
            cfg,
            cam,
            Box::new(move |scene_box, _cam| crate::neural::NeuralModel::boxed(&field_cfg, scene_box)),
        )
    }

    /// A system whose scene model `factory` makes (tests and benchmarks plug in other models).
    pub fn with_model(cfg: SlamConfig, cam: PinholeCamera, factory: Box<ModelFactory>) -> Result<Self, SlamError> {
        cfg.validate()?;
        cam.validate()?;
        Ok(Self {
            rng: Rng::new(cfg.seed),
            depth_max_m: cfg.render.depth_max_m as f32,
            cfg,
            cam,
            factory,
            map: None,
            records: RunRecords::default(),
            released_training: Vec::new(),
            released_refinement: 0,
        })
    }

    /// The configuration.
    pub fn config(&self) -> &SlamConfig {
        &self.cfg
    }

    /// The camera.
    pub fn camera(&self) -> &PinholeCamera {
        &self.cam
    }

    /// True once a frame has started the map.
    pub fn is_started(&self) -> bool {
        self.map.is_some()
    }

    /// Processes one frame (of the camera's size; an error otherwise).
    pub fn step(&mut self, frame: &Frame) -> Result<StepOutcome, SlamError> {
        self.step_timed(frame, 0.0)
    }

    /// [`Self::step`] for a frame that took `io_s` seconds to read (counted in the timings).
    pub(crate) fn step_timed(&mut self, frame: &Frame, io_s: f64) -> Result<StepOutcome, SlamError> {
        let t = Instant::now();
        frame
            .check_size(&self.cam)
            .map_err(|msg| SlamError::BadSequence { dataset: format!("frame {}", frame.index), msg })?;
        self.records.timings.io_s += io_s;
        let n = frame.depth_m.len().max(1);
        let valid_fraction = frame.num_valid_depth(self.depth_max_m) as f64 / n as f64;
        let mut outcome = match self.map {
            None => self.start(frame, valid_fraction)?,
            Some(_) => self.track_and_map(frame, valid_fraction)?,
        };
        outcome.timing.time_s = io_s + t.elapsed().as_secs_f64();
        if outcome.world_from_cam.is_some() {
            self.records.frame_times.push(outcome.timing);
        }
        Ok(outcome)
    }

    /// A frame that could not be read (`reason`): listed, no trajectory row. Once the map runs, the
    /// camera is taken to keep moving meanwhile, so the velocity history advances by the predicted
    /// step and the next frame's guess spans both intervals.
    pub fn skip_frame(&mut self, frame_index: usize, reason: String) {
        self.records.skipped_frames.push(SkipRecord { frame: frame_index, reason });
        let constant_velocity_on = self.cfg.tracking.constant_velocity;
        if let Some(map) = &mut self.map {
            let predicted = map.motion.predict(constant_velocity_on);
            map.motion.advance(predicted);
        }
    }

    /// Adds `io_s` seconds of reading (a frame that was then skipped) to the timings.
    pub(crate) fn add_io_time(&mut self, io_s: f64) {
        self.records.timings.io_s += io_s;
    }

    pub(crate) fn skip_mark(&self) -> SkipMark {
        SkipMark { motion: self.map.as_ref().map(|m| m.motion), skipped: self.records.skipped_frames.len() }
    }

    /// Undoes the skips since `mark` (the session stops before them, so a resume retries them).
    pub(crate) fn rewind_skips(&mut self, mark: SkipMark) {
        if let (Some(map), Some(motion)) = (&mut self.map, mark.motion) {
            map.motion = motion;
        }
        self.records.skipped_frames.truncate(mark.skipped);
    }

    /// The first usable frame starts the map; frames before it are skipped with a reason.
    fn start(&mut self, frame: &Frame, valid_fraction: f64) -> Result<StepOutcome, SlamError> {
        let cfg = &self.cfg;
        let usable_depth = valid_fraction >= cfg.tracking.min_valid_depth_fraction && valid_fraction > 0.0;
        let usable_pose = !cfg.run.gt_poses || frame.world_from_cam_gt.is_some();
        if !(usable_depth && usable_pose) {
            let why = if usable_depth { "no ground-truth pose (gt_poses mode)" } else { "no valid depth" };
            let reason = format!("{why} before the map started");
            self.records.skipped_frames.push(SkipRecord { frame: frame.index, reason });
            self.records.flagged.push(FlagRecord { frame: frame.index, flags: vec![FrameFlag::SkippedBeforeStart] });
            return Ok(StepOutcome {
                frame_index: frame.index,
                world_from_cam: None,
                keyframe: None,
                flags: vec![FrameFlag::SkippedBeforeStart],
                tracking: None,
                skipped: Some(why.to_string()),
                timing: FrameTiming::of(frame.index),
            });
        }
        // Ground-truth files can be off SO(3) by 1e-4 (7-Scenes): project before anything builds on it.
        let pose0 = crate::pose_adam::reorthonormalize(&frame.world_from_cam_gt.unwrap_or_else(Se3::identity));
        let scene_box = match &cfg.scene.bounds {
            SceneBounds::Fixed { min, max } => Aabb::new(Vec3::from(*min), Vec3::from(*max)),
            SceneBounds::Auto => {
                auto_scene_box(frame, &self.cam, &pose0, cfg.scene.auto_center, &cfg.scene, self.depth_max_m)
                    .ok_or_else(|| SlamError::BadSequence {
                        dataset: format!("frame {}", frame.index),
                        msg: "no valid depth for the auto box".into(),
                    })?
            }
        };
        let model = (self.factory)(&scene_box, &self.cam)?;
        let map = self.map.insert(Map {
            scene_box,
            model,
            first_keyframe: 0,
            retired: Vec::new(),
            active_correction: None,
            loops: Vec::new(),
            store: KeyframeStore::new(),
            tracker: Tracker::new(self.cam).with_frame_to_frame(frame_to_frame_passes(&self.cfg)),
            mapper: Mapper::new(self.cam),
            selector: KeyframeSelector::default(),
            detector: failure_detector(&self.cfg),
            motion: MotionModel { prev: pose0, prev2: None },
            poses: Vec::new(),
            surface: cfg.mesh.new_surface_voxels(),
            refinement: RefinementStore::default(),
        });

        // Keyframe 0 (the gauge) and the first frame's mapping iterations.
        let t = Instant::now();
        let mut rng = stream(&self.rng, frame.index, Stream::KeyframePixels);
        let smoothed = smoothed_for_mapping(&self.cfg, frame);
        let fitted = smoothed.as_ref().unwrap_or(frame);
        let k = map.store.add(fitted, pose0, f64::NAN, self.cfg.keyframes.ray_budget(), &mut rng)?;
        let mut pose = pose0;
        let params = map_params(&self.cfg, self.cfg.mapping.first_frame_iters, true);
        let mut rng = stream(&self.rng, frame.index, Stream::Mapping);
        let current = CurrentFrame { frame: fitted, world_from_cam: &mut pose, loss: f64::NAN, keyframe: Some(k) };
        let stats = map.mapper.map_frame(map.model.as_mut(), &mut map.store, current, &params, &mut rng)?;
        self.records.counters.add_mapping(&stats);
        let kf = &mut map.store.keyframes_mut()[k];
        kf.best_loss = kf.loss_ema;
        let limits = MarkLimits { depth_max_m: self.depth_max_m, trunc_m: self.cfg.render.trunc_m, mapped: true };
        map.mark_surface(frame, &self.cam, &pose0, limits);
        map.keep_for_refinement(&self.cfg, &self.rng, fitted, &pose0)?;
        record(map, frame, pose0);
        let mapping_s = t.elapsed().as_secs_f64();
        self.records.timings.first_frame_mapping_s = mapping_s;
        Ok(StepOutcome {
            frame_index: frame.index,
            world_from_cam: Some(pose0),
            keyframe: Some(KeyframeReason::First),
            flags: Vec::new(),
            tracking: None,
            skipped: None,
            timing: FrameTiming { mapping_s, keyframe: true, ..FrameTiming::of(frame.index) },
        })
    }

    /// One frame after the first: track, check, decide on a keyframe, map.
    fn track_and_map(&mut self, frame: &Frame, valid_fraction: f64) -> Result<StepOutcome, SlamError> {
        // A rolling-shutter sensor's frame, re-imaged at its middle row's time (docs/model.md §Tracking),
        // is what tracking, keyframes and mapping see.
        let readout = self.cfg.tracking.rolling_shutter_readout;
        let rectified = match self.map.as_ref().and_then(|m| m.motion.motion_per_frame()) {
            Some(xi) if readout > 0.0 => Some(rolling_shutter::rectify(frame, &self.cam, &(xi * readout))),
            _ => None,
        };
        let frame = rectified.as_ref().unwrap_or(frame);
        let cfg = &self.cfg;
        // `step` calls this only once the map has started.
        let map = self.map.as_mut().ok_or_else(|| SlamError::model("step", "tracking before the map started"))?;
        let records = &mut self.records;
        let predicted = map.motion.predict(cfg.tracking.constant_velocity);
        let mut outcome = StepOutcome {
            frame_index: frame.index,
            world_from_cam: Some(predicted),
            keyframe: None,
            flags: Vec::new(),
            tracking: None,
            skipped: None,
            timing: FrameTiming::of(frame.index),
        };
        // Frames that cannot be judged keep the prediction and are not mapped.
        let unmapped = |map: &mut Map, records: &mut RunRecords, mut outcome: StepOutcome, pose: Se3, flags| {
            outcome.flags = flags;
            outcome.world_from_cam = Some(pose);
            records.flag(frame.index, &outcome.flags);
            record(map, frame, pose);
            outcome
        };
        if valid_fraction < cfg.tracking.min_valid_depth_fraction || valid_fraction == 0.0 {
            return Ok(unmapped(map, records, outcome, predicted, vec![FrameFlag::NoDepth { valid_fraction }]));
        }

        // Pose: ground truth, or tracking from the prediction.
        let mut flags = Vec::new();
        let (mut pose, loss) = if cfg.run.gt_poses {
            match frame.world_from_cam_gt {
                Some(gt) => (gt, f64::NAN),
                None => return Ok(unmapped(map, records, outcome, predicted, vec![FrameFlag::NoGroundTruth])),
            }
        } else {
            let t = Instant::now();
            let params = track_params(cfg);
            let mut rng = stream(&self.rng, frame.index, Stream::Tracking);
            let guess = map.to_mapped(&predicted);
            let reference_pose = map.to_mapped(&map.motion.prev);
            let mut r = map.tracker.track(map.model.as_mut(), frame, guess, Some(reference_pose), &params, &mut rng)?;
            if let Some(c) = map.active_correction {
                r.world_from_cam = c * r.world_from_cam;
            }
            records.counters.add_tracking(&r);
            outcome.timing.tracking_s = t.elapsed().as_secs_f64();
            records.timings.tracking_s += outcome.timing.tracking_s;
            let tracking = TrackingRecord { frame: frame.index, initial_loss: r.initial_loss, best_loss: r.best_loss };
            records.tracking.push(tracking);
            outcome.tracking = Some(tracking);
            map.detector.check(r.best_loss, &map.motion.prev, &r.world_from_cam, &mut flags);
            (r.world_from_cam, r.best_loss)
        };
        // No finite loss at all: the model cannot judge this frame, so it is not mapped either
        // (its loss would poison the window shares); the guess is kept.
        let unjudged = flags.contains(&FrameFlag::NonFiniteLoss);
        if !flags.is_empty() && (cfg.tracking.skip_mapping_on_failure || unjudged) {
            return Ok(unmapped(map, records, outcome, pose, flags));
        }

        // What keyframes and mapping fit: the frame with its depth smoothed when the filter is on,
        // filtered only once a keyframe, a mapping pass or a submap needs it.
        let smoothed = std::cell::OnceCell::new();
        let t = Instant::now();
        let candidate = Candidate {
            cam: &self.cam,
            depth_m: &frame.depth_m,
            world_from_cam: &pose,
            depth_max_m: self.depth_max_m,
            flagged: !flags.is_empty(),
        };
        let reason = map.selector.decide(&cfg.keyframes, &candidate, &map.store);
        let keyframe = match reason {
            Some(_) => {
                let mut rng = stream(&self.rng, frame.index, Stream::KeyframePixels);
                Some(map.store.add(fitted(&smoothed, cfg, frame), pose, loss, cfg.keyframes.ray_budget(), &mut rng)?)
            }
            None => None,
        };
        records.timings.keyframes_s += t.elapsed().as_secs_f64();

        // HBA, on keyframes and every `mapping.every_frames`-th frame (counted from the first, so
        // the schedule needs no state of its own).
        let every = cfg.mapping.every_frames.max(1) as usize;
        let mapped = keyframe.is_some() || map.poses.len() % every == 0;
        if mapped {
            let t = Instant::now();
            let mut params = map_params(cfg, cfg.mapping.iters, false);
            params.gauge_keyframe = map.first_keyframe;
            let mut rng = stream(&self.rng, frame.index, Stream::Mapping);
            let stats = map.in_mapped_frame(&mut pose, |map, pose| {
                let current =
                    CurrentFrame { frame: fitted(&smoothed, cfg, frame), world_from_cam: pose, loss, keyframe };
                map.mapper.map_frame(map.model.as_mut(), &mut map.store, current, &params, &mut rng)
            })?;
            records.counters.add_mapping(&stats);
            map.keep_for_refinement(cfg, &self.rng, fitted(&smoothed, cfg, frame), &pose)?;
            outcome.timing.mapping_s = t.elapsed().as_secs_f64();
            records.timings.mapping_s += outcome.timing.mapping_s;
        }
        if !pose.is_finite() {
            return Err(SlamError::NonFinite { frame: frame.index, what: "pose after mapping" });
        }
        // After every decision above, so that it informs without changing the run: a frame leaving
        // the box starts a new submap there (from the next frame on), or is flagged.
        let inside = inside_fraction(
            frame,
            &self.cam,
            &map.to_mapped(&pose),
            &map.scene_box,
            self.depth_max_m,
            INSIDE_STRIDE_PX,
        );
        let mut reason = reason;
        let anchor = map.store.keyframes()[map.first_keyframe].world_from_cam.translation;
        let travelled = (pose.translation - anchor).norm() >= SUBMAP_MIN_TRAVEL_SIDES * map.scene_box.largest_side();
        let switch =
            cfg.scene.submaps && matches!(cfg.scene.bounds, SceneBounds::Auto) && flags.is_empty() && travelled;
        let threshold = if switch { SUBMAP_MIN_INSIDE_FRACTION } else { MIN_INSIDE_FRACTION };
        if let Some(inside_fraction) = inside.filter(|&f| f < threshold) {
            let new_box = switch
                .then(|| auto_scene_box(frame, &self.cam, &pose, AutoCenter::View, &cfg.scene, self.depth_max_m))
                .flatten();
            match new_box {
                Some(scene_box) => {
                    let t = Instant::now();
                    let model = (self.factory)(&scene_box, &self.cam)?;
                    let k = match keyframe {
                        Some(k) => k,
                        None => {
                            let mut rng = stream(&self.rng, frame.index, Stream::KeyframePixels);
                            map.store.add(
                                fitted(&smoothed, cfg, frame),
                                pose,
                                loss,
                                cfg.keyframes.ray_budget(),
                                &mut rng,
                            )?
                        }
                    };
                    map.selector.keyframe_made();
                    reason = Some(KeyframeReason::Submap);
                    // The submap left behind is never trained again: its optimiser state goes.
                    let mut old_model = std::mem::replace(&mut map.model, model);
                    old_model.freeze();
                    let old = Submap {
                        scene_box: std::mem::replace(&mut map.scene_box, scene_box),
                        model: old_model,
                        first_keyframe: std::mem::replace(&mut map.first_keyframe, k),
                        // The new submap's box is fitted in the world frame: it needs no correction.
                        correction: map.active_correction.take(),
                        surface: std::mem::replace(&mut map.surface, cfg.mesh.new_surface_voxels()),
                    };
                    map.retired.push(old);
                    // The new field starts as the map did: its first frame's iterations, on this frame
                    // and the window's keyframes (the overlap with the submap just left), no pose moving.
                    let mut params = map_params(cfg, cfg.mapping.first_frame_iters, true);
                    params.gauge_keyframe = k;
                    let mut rng = stream(&self.rng, frame.index, Stream::Submap);
                    let mut start_pose = pose;
                    let current = CurrentFrame {
                        frame: fitted(&smoothed, cfg, frame),
                        world_from_cam: &mut start_pose,
                        loss,
                        keyframe: Some(k),
                    };
                    let stats = map.mapper.map_frame(map.model.as_mut(), &mut map.store, current, &params, &mut rng)?;
                    records.counters.add_mapping(&stats);
                    // The hand-off frame is refined into both submaps, as it was mapped into both.
                    map.keep_for_refinement(cfg, &self.rng, fitted(&smoothed, cfg, frame), &pose)?;
                    let (scene_box_min, scene_box_max) = crate::scene::corners(&scene_box);
                    records.submap_starts.push(crate::records::SubmapStart {
                        frame: frame.index,
                        keyframe: k,
                        inside_fraction,
                        scene_box_min,
                        scene_box_max,
                    });
                    let dt = t.elapsed().as_secs_f64();
                    outcome.timing.mapping_s += dt;
                    records.timings.mapping_s += dt;
                }
                None if inside_fraction < MIN_INSIDE_FRACTION => {
                    flags.push(FrameFlag::OutsideSceneBox { inside_fraction })
                }
                None => {}
            }
        }
        // A new keyframe in the third submap or later may revisit an older one. With the poses
        // given (gt_poses) there is no drift to close, and a loop would move them off the truth.
        if let Some(k) = keyframe
            && reason != Some(KeyframeReason::Submap)
            && cfg.scene.loop_closure
            && !cfg.run.gt_poses
            && map.retired.len() >= 2
        {
            let t = Instant::now();
            if let Some(judged) = map.close_loop(&self.cam, frame.index, k, &mut pose) {
                records.loops.push(judged);
            }
            let dt = t.elapsed().as_secs_f64();
            outcome.timing.mapping_s += dt;
            records.timings.mapping_s += dt;
        }
        records.flag(frame.index, &flags);
        map.mark_surface(
            frame,
            &self.cam,
            &pose,
            MarkLimits { depth_max_m: self.depth_max_m, trunc_m: cfg.render.trunc_m, mapped },
        );
        record(map, frame, pose);
        outcome.world_from_cam = Some(pose);
        outcome.keyframe = reason;
        outcome.timing.keyframe = reason.is_some();
        outcome.flags = flags;
        Ok(outcome)
    }

    /// The newest frame's pose (`None` before the map started).
    pub fn pose(&self) -> Option<Se3> {
        self.map.as_ref().map(|m| m.motion.prev)
    }

    /// Every processed frame's pose, through its anchor keyframe's refined pose.
    pub fn trajectory(&self) -> Trajectory {
        let mut t = Trajectory::default();
        if let Some(map) = &self.map {
            for fp in &map.poses {
                t.push(fp.timestamp, map.store.keyframes()[fp.anchor_keyframe].world_from_cam * fp.kf_from_cam);
            }
        }
        t
    }

    /// The ground-truth poses of the processed frames that had one.
    pub fn gt_trajectory(&self) -> Trajectory {
        let mut t = Trajectory::default();
        for fp in self.map.iter().flat_map(|m| &m.poses) {
            if let Some(gt) = fp.gt {
                t.push(fp.timestamp, gt);
            }
        }
        t
    }

    /// Pairs (ground truth, estimate) of the processed frames that have ground truth.
    pub fn gt_and_estimates(&self) -> (Vec<Se3>, Vec<Se3>) {
        let trajectory = self.trajectory();
        self.map
            .iter()
            .flat_map(|m| &m.poses)
            .zip(&trajectory.poses)
            .filter_map(|(fp, sp)| fp.gt.map(|g| (g, sp.world_from_cam)))
            .unzip()
    }

    /// The keyframes' current poses.
    pub fn keyframes(&self) -> Vec<KeyframePose> {
        self.keyframe_list()
            .iter()
            .map(|k| KeyframePose { frame_index: k.frame_index, world_from_cam: k.world_from_cam })
            .collect()
    }

    /// The keyframes with their stored rays.
    pub fn keyframe_list(&self) -> &[Keyframe] {
        self.map.as_ref().map_or(&[], |m| m.store.keyframes())
    }

    pub(crate) fn store(&self) -> Option<&KeyframeStore> {
        self.map.as_ref().map(|m| &m.store)
    }

    /// The active submap's scene model, query side (`None` before the map started). It answers in
    /// the frame it was mapped in: the world frame, until a loop closure moves the active submap
    /// ([`Slam::render`] takes world poses either way).
    pub fn model(&self) -> Option<&dyn SceneQuery> {
        self.map.as_ref().map(|m| m.model.as_ref() as &dyn SceneQuery)
    }

    /// The active submap's scene box, in the frame its field was mapped in (see [`Slam::model`];
    /// `None` before the map started).
    pub fn scene_box(&self) -> Option<Aabb> {
        self.map.as_ref().map(|m| m.scene_box)
    }

    /// The keyframe rules' state.
    pub fn keyframe_selector(&self) -> KeyframeSelector {
        self.map.as_ref().map(|m| m.selector).unwrap_or_default()
    }

    /// What has been recorded so far.
    pub fn records(&self) -> &RunRecords {
        &self.records
    }

    pub(crate) fn records_mut(&mut self) -> &mut RunRecords {
        &mut self.records
    }

    /// The box around what the keyframes observed (padded by 2·tr and a voxel), clipped to the
    /// scene box; `None` when nothing was observed.
    pub fn mesh_bounds(&self) -> Option<Aabb> {
        let map = self.map.as_ref()?;
        bounds_of(&self.mesh_parts(map))
    }

    /// Submap `s`'s mesh bounds, in the frame it was mapped in.
    fn submap_bounds(&self, map: &Map, s: &SubmapView) -> Option<Aabb> {
        let pad = 2.0 * self.cfg.render.trunc_m + self.cfg.mesh.voxel_m;
        let kfs = &map.store.keyframes()[s.keyframes.clone()];
        observed_bounds(kfs, s.mapped_from_world().as_ref(), &self.cam, s.scene_box, pad, self.depth_max_m)
    }

    /// The mesh of the map at `voxel_m` (docs/model.md §Meshing): coloured, over the observed
    /// space, free-space carved; empty before the map started or when nothing was observed.
    pub fn mesh(&self, voxel_m: f64) -> Result<TriMesh, SlamError> {
        Ok(self.scene_mesh(voxel_m)?.mesh)
    }

    /// [`Self::mesh`] with how it was made (faces carved). Each submap is meshed in the frame it was
    /// mapped in and moved by its loop-closure correction (docs/model.md §Submaps).
    pub fn scene_mesh(&self, voxel_m: f64) -> Result<SceneMesh, SlamError> {
        let Some(map) = &self.map else { return Ok(SceneMesh::default()) };
        self.mesh_of(map, &self.mesh_parts(map), voxel_m)
    }

    /// The mesh of `map`'s submaps `parts` at `voxel_m`.
    fn mesh_of(&self, map: &Map, parts: &[crate::meshing::MeshPart<'_>], voxel_m: f64) -> Result<SceneMesh, SlamError> {
        let poses: Vec<Se3> = map.store.keyframes().iter().map(|k| k.world_from_cam).collect();
        let limits: Vec<&s3slam_mesh::DepthLimit> = map.store.keyframes().iter().map(|k| &k.depth_limit).collect();
        crate::meshing::mesh_submaps(parts, &self.cfg, &self.cam, &poses, Some(&limits), voxel_m)
    }

    /// Every submap as meshing sees it, oldest first.
    fn mesh_parts<'a>(&self, map: &'a Map) -> Vec<crate::meshing::MeshPart<'a>> {
        let bounds: Vec<Option<Aabb>> = map.submaps().iter().map(|s| self.submap_bounds(map, s)).collect();
        self.mesh_parts_in(map, &bounds)
    }

    /// [`Self::mesh_parts`] with each submap's bounds already known.
    fn mesh_parts_in<'a>(&self, map: &'a Map, bounds: &[Option<Aabb>]) -> Vec<crate::meshing::MeshPart<'a>> {
        map.submaps()
            .into_iter()
            .zip(bounds)
            .map(|(s, bounds)| crate::meshing::MeshPart {
                bounds: *bounds,
                model: s.model,
                keyframes: s.keyframes,
                correction: s.correction,
                surface: s.surface,
            })
            .collect()
    }

    /// Colour and depth rendered through `camera` at `world_from_cam`; `None` before the map started.
    pub fn render(
        &self,
        world_from_cam: &Se3,
        camera: &PinholeCamera,
    ) -> Result<Option<s3slam_render::RenderedView>, SlamError> {
        match &self.map {
            Some(map) => map.model.render_view(camera, &map.to_mapped(world_from_cam)).map(Some),
            None => Ok(None),
        }
    }

    /// Meshes the map at `mesh.voxel_m` and writes the run folder's outputs: `trajectory.txt`,
    /// `gt_trajectory.txt`, `keyframes.txt`, `run_info.json`, `keyframe_depth.safetensors`,
    /// `mesh.ply` and `field.safetensors` (the mesh and write times go into the records).
    /// With `release_training` (a run that will not be stepped again) the active model is frozen
    /// ([`SceneModel::freeze`]) once the fields are saved, so the final meshing does not hold its
    /// optimiser state and gradient buffers; the files are the same either way.
    pub(crate) fn write_outputs(&mut self, folder: &RunFolder, release_training: bool) -> Result<Outputs, SlamError> {
        let not_started = || SlamError::model("run folder", "no frame has started the map yet");
        let t = Instant::now();
        // Each submap's bounds walk its keyframes' rays: once, for the mesh, run_info.json and the records.
        let (bounds, mesh_bounds, info) = {
            let map = self.map.as_ref().ok_or_else(not_started)?;
            let parts = self.mesh_parts(map);
            let mesh_bounds = bounds_of(&parts);
            let submaps = map.submaps();
            // With several submaps every field is saved, so the folder re-meshes and renders them all.
            let mut submap_fields = Vec::new();
            if submaps.len() > 1 {
                let last = submaps.len() - 1;
                for (i, (s, part)) in submaps.iter().zip(&parts).enumerate() {
                    let name = if i == last { files::FIELD.to_string() } else { files::submap_field(i) };
                    if i < last {
                        s.model.save_checkpoint(&folder.path(&name))?;
                    }
                    let bounds = part.bounds.as_ref();
                    submap_fields.push(SubmapField::new(name, s.scene_box, bounds, s.keyframes.start, s.correction));
                }
            }
            map.model.save_checkpoint(&folder.path(files::FIELD))?;
            let info = RunInfo::new(&self.cam, mesh_bounds.as_ref(), &map.scene_box, submaps.len(), submap_fields);
            (parts.iter().map(|p| p.bounds).collect::<Vec<_>>(), mesh_bounds, info)
        };
        let fields_s = t.elapsed().as_secs_f64();
        if release_training {
            self.release_training();
        }
        let map = self.map.as_ref().ok_or_else(not_started)?;
        let t = Instant::now();
        let mesh = self.mesh_of(map, &self.mesh_parts_in(map, &bounds), self.cfg.mesh.voxel_m)?;
        let mesh_s = t.elapsed().as_secs_f64();
        let t = Instant::now();
        folder.write_trajectory(&self.trajectory())?;
        // The ground truth of the processed frames, so `s3slam eval ate` needs nothing but the run folder.
        folder.write_gt_trajectory(&self.gt_trajectory())?;
        folder.write_keyframes(&KeyframeRow::of_store(&map.store))?;
        folder.write_run_info(&info)?;
        folder.write_keyframe_depth(&map.store)?;
        folder.write_surface_voxels(&self.surfaces())?;
        folder.write_mesh(&mesh.mesh)?;
        self.records.timings.mesh_s = mesh_s;
        self.records.timings.write_s = fields_s + t.elapsed().as_secs_f64();
        Ok(Outputs { mesh, mesh_bounds })
    }

    /// What the final refinement would fit now: the mapped frames kept and the submaps they belong to.
    pub fn refinement_pending(&self) -> (usize, usize) {
        let Some(map) = &self.map else { return (0, 0) };
        let frames = map.refinement.frames();
        let submaps = (0..=map.retired.len()).filter(|&s| frames.iter().any(|f| f.submap == s)).count();
        (frames.len(), submaps)
    }

    /// The final refinement (docs/model.md §Final refinement): every submap's field, oldest first, takes
    /// `mapping.final_iters` field-only iterations of `mapping.rays` rays drawn from the frames mapped
    /// into it, at the poses they were mapped with, which stay fixed. A retired submap's field is thawed for it (a
    /// fresh optimiser state) and frozen again. The kept rays are freed, so a second call refines
    /// nothing. Returns each refined submap's record, also kept for `metrics.json`.
    pub fn refine_map(&mut self) -> Result<Vec<RefinementRecord>, SlamError> {
        self.refine_map_with(&mut |_| Ok(()))
    }

    /// [`Slam::refine_map`], handing each submap's record to `on_submap` as soon as it is refined
    /// (progress output).
    pub(crate) fn refine_map_with(
        &mut self,
        on_submap: &mut dyn FnMut(&RefinementRecord) -> Result<(), SlamError>,
    ) -> Result<Vec<RefinementRecord>, SlamError> {
        let (iters, rays) = (self.cfg.mapping.final_iters, self.cfg.mapping.rays as usize);
        let Some(map) = self.map.as_mut() else { return Ok(Vec::new()) };
        if map.refinement.frames().is_empty() {
            return Ok(Vec::new());
        }
        let t_all = Instant::now();
        let root = self.rng.fork(REFINE_DRAWS_TAG);
        let mut done = Vec::new();
        for submap in 0..=map.retired.len() {
            let frames = map.refinement.of_submap(submap);
            if frames.is_empty() {
                continue;
            }
            let t = Instant::now();
            let mut rng = root.fork(submap as u64);
            let retired = submap < map.retired.len();
            let model = if retired { map.retired[submap].model.as_mut() } else { map.model.as_mut() };
            // A no-op on the active model, which keeps its optimiser state.
            model.thaw();
            let record = crate::refinement::refine(model, &self.cam, &frames, iters, rays, &mut rng);
            if retired {
                model.freeze();
            }
            let record = RefinementRecord { submap, time_s: t.elapsed().as_secs_f64(), ..record? };
            on_submap(&record)?;
            done.push(record);
        }
        self.released_refinement = map.refinement.memory_bytes();
        map.refinement.clear();
        self.records.timings.refine_s += t_all.elapsed().as_secs_f64();
        self.records.refinement.extend(done.iter().copied());
        Ok(done)
    }

    /// Frees the active model's training state (optimiser state, gradient buffers) for good, keeping
    /// what it held for the memory record; a mapping pass after it is an error.
    fn release_training(&mut self) {
        let Some(map) = self.map.as_mut() else { return };
        self.released_training = map.model.memory_bytes();
        map.model.freeze();
    }

    /// The run's `metrics.json` record, and the reason when ATE could not be computed.
    pub(crate) fn metrics(&self, run: RunContext, outputs: &Outputs) -> (RunMetrics, Option<String>) {
        let (gt, est) = self.gt_and_estimates();
        let (ate_rmse_m, ate_error) = if gt.len() >= 3 {
            match s3slam_eval::ate::compute_ate(&gt, &est, false) {
                Ok((report, _)) => (Some(report.rmse_m), None),
                Err(e) => (None, Some(e.to_string())),
            }
        } else {
            (None, None)
        };
        let per_frame = |s: f64| if run.processed > 0 { s / run.processed as f64 } else { 0.0 };
        let scene_box = self.scene_box().unwrap_or_else(|| Aabb::new(Vec3::zeros(), Vec3::zeros()));
        let (scene_box_min, scene_box_max) = crate::scene::corners(&scene_box);
        let mut records = self.records.clone();
        records.skipped_frames.sort_by_key(|r| r.frame);
        let t = records.timings;
        let selector = self.keyframe_selector();
        let mesh = &outputs.mesh;
        let metrics = RunMetrics {
            dataset: run.dataset,
            frames: self.map.as_ref().map_or(0, |m| m.poses.len()),
            keyframes: self.keyframe_list().len(),
            turn_back_keyframes: selector.turn_back_keyframes,
            keyframe_selector: selector,
            gt_poses: self.cfg.run.gt_poses,
            param_count: self.map.as_ref().map_or(0, |m| m.submaps().iter().map(|s| s.model.param_count()).sum()),
            param_bytes: self.map.as_ref().map_or(0, |m| m.submaps().iter().map(|s| s.model.param_bytes()).sum()),
            stored_param_count: self
                .map
                .as_ref()
                .map_or(0, |m| m.submaps().iter().map(|s| s.model.stored_param_count()).sum()),
            submaps: self.map.as_ref().map_or(1, |m| m.retired.len() + 1),
            loops_accepted: self.records.loops.iter().filter(|l| l.accepted).count(),
            loops_rejected: self.records.loops.iter().filter(|l| !l.accepted).count(),
            keyframe_store_bytes: self.store().map_or(0, KeyframeStore::memory_bytes),
            peak_rss_bytes: crate::records::peak_rss_bytes(),
            time_per_frame_s: per_frame(run.loop_s),
            tracking_time_per_frame_s: per_frame(t.tracking_s),
            mapping_time_per_frame_s: per_frame(t.mapping_s + t.first_frame_mapping_s),
            model_timings: self
                .model()
                .map(|m| m.phase_times_s().into_iter().map(|(k, v)| (k.to_string(), v)).collect())
                .unwrap_or_default(),
            ate_rmse_m,
            ate_frames: gt.len(),
            scene_box_min,
            scene_box_max,
            mesh_vertices: mesh.mesh.num_vertices(),
            mesh_faces: mesh.mesh.num_faces(),
            mesh_carved_faces: mesh.carved_faces,
            mesh_back_faces: mesh.back_faces,
            mesh_seen_free_faces: mesh.seen_free_faces,
            mesh_small_component_faces: mesh.small_component_faces,
            n_flagged: records.flagged.len(),
            interrupted: run.interrupted,
            resumed: run.resumed,
            memory: self.memory_account(run.memory_samples),
            records,
        };
        (metrics, ate_error)
    }

    /// Writes a complete run folder at `dir` that every `s3slam` command reads (`mesh`, `render`,
    /// `report`, `eval`, `compare`), with the resume state, so that [`Slam::resume`] continues from
    /// it. The frames fed so far count as one session (`metrics.json` `dataset`: `frames fed to
    /// Slam::step`).
    pub fn save(&mut self, dir: &std::path::Path) -> Result<(), SlamError> {
        let folder = RunFolder::create(dir)?;
        folder.write_config(&self.cfg)?;
        let outputs = self.write_outputs(&folder, false)?;
        let processed = self.records.frame_times.len();
        let session = crate::resume::SessionState {
            dataset: LIBRARY_DATASET.into(),
            next_frame: self.next_frame_index(),
            processed,
            loop_s: self.records.frame_times.iter().map(|f| f.time_s).sum(),
            ..crate::resume::SessionState::default()
        };
        let run = RunContext {
            dataset: LIBRARY_DATASET.into(),
            processed,
            loop_s: session.loop_s,
            resumed: 0,
            interrupted: false,
            memory_samples: Vec::new(),
        };
        crate::resume::save(&folder, session, self)?;
        folder.write_metrics(&self.metrics(run, &outputs).0)
    }

    /// The index after the newest frame stepped (processed or skipped): where a resumed stream
    /// goes on.
    pub fn next_frame_index(&self) -> usize {
        let after = |frame: Option<usize>| frame.map_or(0, |f| f + 1);
        let r = &self.records;
        after(r.frame_times.last().map(|f| f.frame)).max(after(r.skipped_frames.iter().map(|s| s.frame).max()))
    }

    /// The system saved in `dir` by [`Slam::save`] (or a run stopped or checkpointed by `s3slam
    /// run`), ready for the next [`Slam::step`]: its config, camera, map and state.
    pub fn resume(dir: &std::path::Path) -> Result<Self, SlamError> {
        let folder = RunFolder::open(dir);
        let cfg = folder.read_config()?;
        let cam = folder.read_run_info()?.camera;
        let loaded = crate::resume::load(&folder)?;
        let mut slam = Self::new(cfg, cam)?;
        slam.restore(loaded)?;
        Ok(slam)
    }

    /// A resident-memory sample after `frame`.
    pub(crate) fn sample_memory(&self, frame: usize) -> MemorySample {
        let store = self.store();
        MemorySample {
            frame,
            keyframes: store.map_or(0, KeyframeStore::len),
            keyframe_store: store.map_or(0, KeyframeStore::memory_bytes),
            rss: crate::records::rss_bytes(),
        }
    }

    /// Memory by owner at this point; `samples` are the session's resident-memory samples.
    pub fn memory_account(&self, samples: Vec<MemorySample>) -> MemoryAccount {
        let Some(map) = &self.map else {
            return MemoryAccount { samples, ..MemoryAccount::default() };
        };
        let mut model: std::collections::BTreeMap<&str, usize> = std::collections::BTreeMap::new();
        // A finished run's training state, freed before its final meshing, counts as held.
        let held = map.submaps().into_iter().flat_map(|s| s.model.memory_bytes());
        for (k, v) in held.chain(self.released_training.iter().copied()) {
            *model.entry(k).or_default() += v;
        }
        let get = |k: &str| model.get(k).copied().unwrap_or(0);
        let r = &self.records;
        let per_frame_records = map.poses.capacity() * size_of::<FramePose>()
            + r.tracking.capacity() * size_of::<TrackingRecord>()
            + r.flagged
                .iter()
                .map(|f| size_of::<FlagRecord>() + f.flags.capacity() * size_of::<FrameFlag>())
                .sum::<usize>()
            + r.skipped_frames.iter().map(|s| size_of::<SkipRecord>() + s.reason.capacity()).sum::<usize>()
            + samples.capacity() * size_of::<MemorySample>();
        let buffers = map.tracker.memory_bytes() + map.mapper.memory_bytes() + get("kernel_batch");
        let mut m = MemoryAccount {
            parameters: map.submaps().iter().map(|s| s.model.param_bytes()).sum(),
            optimizer_state: get("optimizer_state"),
            gradient_buffers: get("gradient_buffers"),
            keyframe_store: map.store.memory_bytes(),
            keyframe_depth_for_meshing: map.store.depth_limit_bytes(),
            refinement_rays: map.refinement.memory_bytes().max(self.released_refinement),
            per_frame_records,
            surface_voxels: self.surfaces().iter().flatten().map(|s| s.memory_bytes()).sum(),
            buffers,
            accounted: 0,
            peak_rss: crate::records::peak_rss_bytes(),
            rss_at_end: crate::records::rss_bytes(),
            samples,
        };
        m.accounted = m.parameters
            + m.optimizer_state
            + m.gradient_buffers
            + m.keyframe_store
            + m.refinement_rays
            + m.per_frame_records
            + m.surface_voxels
            + m.buffers;
        m
    }

    /// The tracker's reference image for the frame-to-frame term, if it keeps one (the resume arrays
    /// save it).
    pub(crate) fn tracking_reference(&self) -> Option<&[f32]> {
        self.map.as_ref()?.tracker.reference_intensity()
    }

    /// Every submap's surface voxels, oldest first and the active one last (the resume arrays save them).
    pub(crate) fn surfaces(&self) -> Vec<Option<&SurfaceVoxels>> {
        self.map.iter().flat_map(Map::submaps).map(|s| s.surface).collect()
    }

    /// The core's state (`None` before the map started), with the keyframe store for its arrays.
    pub(crate) fn state(&self) -> Option<(SlamState, &KeyframeStore, &RefinementStore, &dyn SceneModel)> {
        let map = self.map.as_ref()?;
        let (scene_box_min, scene_box_max) = crate::scene::corners(&map.scene_box);
        let state = SlamState {
            scene_box_min,
            scene_box_max,
            model_counter: map.model.resume_counter(),
            motion: map.motion,
            detector: map.detector.state(),
            selector: map.selector,
            frames: map.poses.clone(),
            keyframes: map.store.keyframes().iter().map(crate::resume::keyframe_record).collect(),
            records: self.records.clone(),
            first_keyframe: map.first_keyframe,
            retired_submaps: map
                .retired
                .iter()
                .map(|s| {
                    let (scene_box_min, scene_box_max) = crate::scene::corners(&s.scene_box);
                    SubmapState {
                        scene_box_min,
                        scene_box_max,
                        model_counter: s.model.resume_counter(),
                        first_keyframe: s.first_keyframe,
                        correction: s.correction,
                    }
                })
                .collect(),
            loops: map.loops.clone(),
            active_correction: map.active_correction,
            refinement_frames: map.refinement.frames().iter().map(crate::resume::refinement_frame_record).collect(),
        };
        Some((state, &map.store, &map.refinement, map.model.as_ref()))
    }

    /// The retired submaps' models, oldest first (the resume state saves each).
    pub(crate) fn retired_models(&self) -> Vec<&dyn SceneModel> {
        self.map.iter().flat_map(|m| m.retired.iter().map(|s| s.model.as_ref())).collect()
    }

    /// Continues from a loaded resume state: its core state, keyframe store, every submap's surface
    /// voxels and field checkpoints. Returns the session part of the state.
    pub(crate) fn restore(&mut self, loaded: crate::resume::Loaded) -> Result<crate::resume::SessionState, SlamError> {
        let crate::resume::Loaded {
            state,
            store,
            field_checkpoint,
            submap_checkpoints,
            surfaces,
            tracking_reference,
            refinement,
        } = loaded;
        let (session, state) = (state.session, state.slam);
        let (checkpoint, submap_checkpoints) = (field_checkpoint.as_path(), submap_checkpoints.as_slice());
        if surfaces.len() != state.retired_submaps.len() + 1 {
            return Err(SlamError::model(
                "resume",
                format!("{} surface-voxel sets for {} submaps", surfaces.len(), state.retired_submaps.len() + 1),
            ));
        }
        let mut surfaces = surfaces.into_iter();
        let scene_box = Aabb::new(Vec3::from(state.scene_box_min), Vec3::from(state.scene_box_max));
        let mut model = (self.factory)(&scene_box, &self.cam)?;
        model.restore(checkpoint, state.model_counter)?;
        if submap_checkpoints.len() != state.retired_submaps.len() {
            return Err(SlamError::model(
                "resume",
                format!(
                    "the state lists {} retired submaps but {} submap checkpoints were found",
                    state.retired_submaps.len(),
                    submap_checkpoints.len()
                ),
            ));
        }
        let mut retired = Vec::with_capacity(state.retired_submaps.len());
        for (s, path) in state.retired_submaps.iter().zip(submap_checkpoints) {
            let scene_box = Aabb::new(Vec3::from(s.scene_box_min), Vec3::from(s.scene_box_max));
            let mut model = (self.factory)(&scene_box, &self.cam)?;
            model.freeze();
            model.restore(path, s.model_counter)?;
            let surface = surfaces.next().flatten();
            retired.push(Submap {
                scene_box,
                model,
                first_keyframe: s.first_keyframe,
                correction: s.correction,
                surface,
            });
        }
        let mut detector = failure_detector(&self.cfg);
        detector.restore(&state.detector);
        let mut tracker = Tracker::new(self.cam).with_frame_to_frame(frame_to_frame_passes(&self.cfg));
        if let Some(reference) = tracking_reference {
            tracker.restore_reference(reference)?;
        }
        self.map = Some(Map {
            scene_box,
            model,
            first_keyframe: state.first_keyframe,
            retired,
            active_correction: state.active_correction,
            loops: state.loops,
            store,
            tracker,
            mapper: Mapper::new(self.cam),
            selector: state.selector,
            detector,
            motion: state.motion,
            poses: state.frames,
            surface: surfaces.next().flatten(),
            refinement,
        });
        self.records = state.records;
        Ok(session)
    }
}

/// The box around every part's world bounds; `None` when no part observed anything.
fn bounds_of(parts: &[crate::meshing::MeshPart<'_>]) -> Option<Aabb> {
    let mut all = Aabb::empty();
    for b in parts.iter().filter_map(|p| p.world_bounds()) {
        all.grow(&b.min);
        all.grow(&b.max);
    }
    all.is_valid().then_some(all)
}

/// The frame that keyframes and mapping fit when the depth filter is on (docs/model.md §Depth filter):
/// `frame` with its depth smoothed; `None` when it is off. Tracking keeps the measured depth.
fn smoothed_for_mapping(cfg: &SlamConfig, frame: &Frame) -> Option<Frame> {
    let filter = cfg.mapping.depth_filter(cfg.tracking.depth_noise);
    (!filter.is_off()).then(|| Frame {
        depth_m: filter.smooth(&frame.depth_m, frame.width as usize),
        rgb: frame.rgb.clone(),
        ..*frame
    })
}

/// [`smoothed_for_mapping`] of `frame`, made on the first call and kept in `cell`, or `frame` itself
/// when the filter is off.
fn fitted<'a>(cell: &'a std::cell::OnceCell<Option<Frame>>, cfg: &SlamConfig, frame: &'a Frame) -> &'a Frame {
    cell.get_or_init(|| smoothed_for_mapping(cfg, frame)).as_ref().unwrap_or(frame)
}

/// Records `pose` for `frame` relative to the newest keyframe, and shifts the velocity history.
fn record(map: &mut Map, frame: &Frame, pose: Se3) {
    let anchor = map.store.len() - 1; // never empty once started
    let kf_from_cam = map.store.keyframes()[anchor].world_from_cam.inverse() * pose;
    map.poses.push(FramePose {
        timestamp: frame.timestamp,
        anchor_keyframe: anchor,
        kf_from_cam,
        gt: frame.world_from_cam_gt,
    });
    map.motion.advance(pose);
    map.tracker.remember_frame(frame);
}

fn failure_detector(cfg: &SlamConfig) -> FailureDetector {
    let t = &cfg.tracking;
    FailureDetector::new(t.loss_jump_factor, t.loss_ema_alpha, t.max_step_m, t.max_step_deg)
}

/// The frame-to-frame photometric term's smoothing passes, `None` when `cfg` turns the term off.
fn frame_to_frame_passes(cfg: &SlamConfig) -> Option<u32> {
    let t = &cfg.tracking;
    (t.frame_to_frame_weight > 0.0 && t.method == TrackingMethod::GaussNewton)
        .then_some(t.frame_to_frame_smoothing_passes)
}

/// The tracker's settings under `cfg`.
pub fn track_params(cfg: &SlamConfig) -> TrackParams {
    let t = &cfg.tracking;
    let method = match t.method {
        TrackingMethod::Adam => TrackMethod::Adam(PoseAdamParams::new(t.lr_trans, t.lr_rot)),
        TrackingMethod::GaussNewton => TrackMethod::GaussNewton {
            points: t.points as usize,
            noise: t.depth_noise,
            solver: GnParams {
                max_steps: t.iters,
                huber_k: t.huber_k,
                max_residual_m: t.max_residual_tr * cfg.render.trunc_m,
                stop_step: t.stop_step,
                photometric: t.photometric,
                photometric_weight: t.photometric_weight,
                prior_sigma_m: t.motion_prior_m,
                prior_sigma_rad: t.motion_prior_rad,
                frame_to_frame_weight: t.frame_to_frame_weight,
            },
        },
    };
    let rays = match t.method {
        TrackingMethod::Adam => t.rays,
        TrackingMethod::GaussNewton => t.loss_rays,
    };
    TrackParams {
        iters: t.iters,
        rays: rays as usize,
        border_px: t.border_px,
        depth_max_m: cfg.render.depth_max_m,
        method,
    }
}

/// The mapper's settings for `iters` iterations of a frame under `cfg` (the first frame maps its
/// own rays only and moves no pose).
pub fn map_params(cfg: &SlamConfig, iters: u32, first_frame: bool) -> MapParams {
    let m = &cfg.mapping;
    let gt = cfg.run.gt_poses;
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
        gauge_keyframe: 0,
        adam: PoseAdamParams::new(m.lr_trans, m.lr_rot),
        loss_ema_alpha: m.loss_ema_alpha,
    }
}

/// What a frame's surface and free-space marks need ([`SurfaceVoxels`]).
#[derive(Clone, Copy)]
struct MarkLimits {
    depth_max_m: f32,
    trunc_m: f64,
    /// The frame was mapped: only mapped frames mark free space.
    mapped: bool,
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A capture thread and SLAM on another (the Python binding releases the GIL in `step`).
    #[test]
    fn slam_can_move_to_another_thread() {
        fn assert_send<T: Send>() {}
        assert_send::<Slam>();
    }

    /// Gauss-Newton's loss passes render `tracking.loss_rays` pixels; Adam's steps render `tracking.rays`.
    #[test]
    fn each_tracker_renders_its_own_ray_count() {
        let mut cfg = SlamConfig::default();
        (cfg.tracking.rays, cfg.tracking.loss_rays) = (700, 300);
        assert_eq!(track_params(&cfg).rays, 300);
        cfg.tracking.method = TrackingMethod::Adam;
        assert_eq!(track_params(&cfg).rays, 700);
    }
}
