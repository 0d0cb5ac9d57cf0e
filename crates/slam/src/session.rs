//! A run over a dataset (docs/formats.md §Run folder): the loop around the step core that reads
//! frames, skips unreadable ones, polls stop requests, reports progress, writes periodic resume
//! checkpoints, and at the end writes the run folder.
//!
//! Defined behaviour on bad input: leading frames without valid depth are skipped (logged, listed
//! in `metrics.json`, no trajectory row); a later frame without depth keeps the constant-velocity
//! pose and is not mapped (flagged); a loss or pose jump is flagged and, by default, that frame is
//! not mapped, so a failure does not corrupt the map; a run of unreadable frames longer than
//! [`MAX_CONSECUTIVE_SKIPS`] stops the run as if interrupted, before the first of them.

use crate::SlamError;
use crate::config::SlamConfig;
use crate::keyframe::KeyframeReason;
use crate::observer::{FrameData, FrameProgress, LiveView, RunLog, RunObserver};
use crate::records::RunSummary;
use crate::resume::SessionState;
use crate::run_folder::RunFolder;
use crate::slam::{ModelFactory, RunContext, SkipMark, Slam, StepOutcome};
use crate::tracker::FrameFlag;
use s3slam_io::{Dataset, Frame};
use s3slam_math::PinholeCamera;
use std::path::Path;
use std::time::Instant;

/// Runs SLAM with the neural field on `dataset` and writes the run folder `out_dir`.
pub fn run(
    dataset: &dyn Dataset,
    cfg: &SlamConfig,
    out_dir: &Path,
    hooks: &mut dyn RunObserver,
) -> Result<RunSummary, SlamError> {
    let slam = Slam::new(cfg.clone(), dataset.camera())?;
    session(dataset, slam, RunFolder::create(out_dir)?, hooks, None)
}

/// [`run`] with the scene model made by `factory` (tests and benchmarks plug in other models).
pub fn run_with_model(
    dataset: &dyn Dataset,
    cfg: &SlamConfig,
    out_dir: &Path,
    hooks: &mut dyn RunObserver,
    factory: Box<ModelFactory>,
) -> Result<RunSummary, SlamError> {
    let slam = Slam::with_model(cfg.clone(), dataset.camera(), factory)?;
    session(dataset, slam, RunFolder::create(out_dir)?, hooks, None)
}

/// Continues the run in `out_dir` from its resume state — written when it was stopped
/// ([`RunObserver::should_stop`], Ctrl-C) or by a periodic checkpoint before a crash — on the same
/// `dataset`, with the run's own `config.toml` plus `overrides` (`--set KEY=VALUE`; for example a
/// larger `run.max_frames`). For a deterministic run the result equals an uninterrupted run's, bit
/// for bit. The run folder is updated in place.
pub fn resume(
    dataset: &dyn Dataset,
    out_dir: &Path,
    overrides: &[String],
    hooks: &mut dyn RunObserver,
) -> Result<RunSummary, SlamError> {
    let folder = RunFolder::open(out_dir);
    let cfg = SlamConfig::load(Some(&folder.path(crate::run_folder::files::CONFIG)), overrides)?;
    let loaded = crate::resume::load(&folder)?;
    let session_state = &loaded.state.session;
    if session_state.dataset != dataset.name() || session_state.dataset_frames != dataset.len() {
        return Err(SlamError::Resume {
            path: folder.path(crate::run_folder::files::RESUME_STATE),
            msg: format!(
                "the run was on `{}` ({} frames), not on `{}` ({} frames)",
                session_state.dataset,
                session_state.dataset_frames,
                dataset.name(),
                dataset.len()
            ),
        });
    }
    let slam = Slam::new(cfg, dataset.camera())?;
    session(dataset, slam, folder, hooks, Some(loaded))
}

/// Consecutive unreadable frames after which the source is taken as gone: the run then stops as
/// if interrupted, before the first of them, so a resume retries them once the files are back.
pub const MAX_CONSECUTIVE_SKIPS: usize = 50;

/// Resident memory is sampled into `metrics.json` every this many processed frames.
const MEMORY_SAMPLE_EVERY: usize = 25;

/// The start of a run of unreadable frames, with the core's state just before it.
struct Streak {
    first: usize,
    mark: SkipMark,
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

/// One run session: fresh, or continuing `resumed`.
fn session(
    dataset: &dyn Dataset,
    mut slam: Slam,
    folder: RunFolder,
    hooks: &mut dyn RunObserver,
    resumed: Option<crate::resume::Loaded>,
) -> Result<RunSummary, SlamError> {
    let t_start = Instant::now();
    let cfg = slam.config().clone();
    let cam = *slam.camera();
    folder.write_config(&cfg)?;
    let log_path = folder.path(crate::run_folder::files::LOG);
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
    // Live views only when an observer asks: a plain run pays nothing.
    let live_every = hooks.live_every_frames().filter(|&n| n >= 1);
    let mut live_s = 0.0;

    let mut state = match resumed {
        Some(loaded) => {
            let state = slam.restore(loaded)?;
            log.info(
                hooks,
                &format!(
                    "resumed at frame {}: {} frames processed, {} keyframes",
                    state.next_frame,
                    state.processed,
                    slam.keyframe_list().len()
                ),
            )?;
            SessionState { resumed: state.resumed + 1, ..state }
        }
        None => SessionState {
            dataset: dataset.name(),
            dataset_frames: dataset.len(),
            next_frame: start,
            ..SessionState::default()
        },
    };
    let prior_loop_s = state.loop_s;
    let t_loop = Instant::now();
    let every_keyframes = cfg.run.checkpoint_every_keyframes as usize;
    let mut checkpoint_s = 0.0;
    let mut stopped_at = None;
    // A run of unreadable frames: where it began and the state before it, so a stop on a long
    // run rewinds to its start and a resume retries them.
    let mut streak: Option<Streak> = None;
    for i in state.next_frame..end {
        if slam.is_started() && hooks.should_stop() {
            log.warn(hooks, &format!("stop requested: stopping before frame {i}"))?;
            stopped_at = Some(i);
            break;
        }
        let t = Instant::now();
        let read = read_frame(dataset, i, &cam);
        let io_s = t.elapsed().as_secs_f64();
        let frame = match read {
            Ok(frame) => frame,
            Err(FrameError::Fatal(e)) => return Err(e),
            Err(FrameError::Skip(reason)) => {
                slam.add_io_time(io_s);
                if !slam.is_started() {
                    log.warn(hooks, &format!("frame {i}: skipped before the map starts: {reason}"))?;
                    slam.skip_frame(i, reason);
                    continue;
                }
                log.warn(hooks, &format!("frame {i}: skipped: {reason}"))?;
                let run = streak.get_or_insert(Streak { first: i, mark: slam.skip_mark() });
                let (first, mark) = (run.first, run.mark);
                slam.skip_frame(i, reason);
                if i + 1 - first >= MAX_CONSECUTIVE_SKIPS {
                    log.warn(
                        hooks,
                        &format!(
                            "frames {first}..={i} could not be read: stopping before frame {first}; resume this run \
                             folder once they are readable"
                        ),
                    )?;
                    slam.rewind_skips(mark);
                    stopped_at = Some(first);
                    break;
                }
                continue;
            }
        };
        streak = None;
        let outcome = slam.step_timed(&frame, io_s)?;
        if let Some(why) = &outcome.skipped {
            log.warn(hooks, &format!("frame {i}: skipped before the map starts: {why}"))?;
            continue;
        }
        state.processed += 1;
        log_outcome(&mut log, hooks, &slam, &outcome)?;
        hooks.on_frame(&FrameProgress {
            frame_index: i,
            processed: state.processed,
            total: end - start,
            keyframes: slam.keyframe_list().len(),
            tracking_loss: outcome.tracking_loss(),
            frame_time_s: outcome.timing.time_s,
            is_keyframe: outcome.keyframe.is_some(),
            flags: outcome.flags.clone(),
        });
        let world_from_cam = outcome.world_from_cam.unwrap_or_default();
        let is_keyframe = outcome.keyframe.is_some();
        hooks.on_frame_data(&FrameData { frame: &frame, camera: &cam, world_from_cam, is_keyframe });
        if live_every.is_some_and(|n| state.processed.is_multiple_of(n)) {
            let t = Instant::now();
            hooks.on_live(&LiveView { frame_index: i, slam: &slam, final_mesh: None, is_final: false });
            live_s += t.elapsed().as_secs_f64();
        }
        if state.processed.is_multiple_of(MEMORY_SAMPLE_EVERY) {
            state.memory_samples.push(slam.sample_memory(i));
        }
        let keyframes = slam.keyframe_list().len();
        if is_keyframe && every_keyframes > 0 && keyframes.is_multiple_of(every_keyframes) {
            let t = Instant::now();
            state.next_frame = i + 1;
            state.loop_s = prior_loop_s + t_loop.elapsed().as_secs_f64();
            let bytes = crate::resume::save(&folder, state.clone(), &slam)?;
            let dt = t.elapsed().as_secs_f64();
            checkpoint_s += dt;
            log.info(hooks, &format!("checkpoint after frame {i}: {keyframes} keyframes, {bytes} bytes, {dt:.2} s"))?;
        }
    }
    if !slam.is_started() {
        return Err(SlamError::BadSequence {
            dataset: dataset.name(),
            msg: format!(
                "none of frames {start}..{end} is readable with valid depth{}",
                if cfg.run.gt_poses { " and a ground-truth pose" } else { "" }
            ),
        });
    }
    if live_every.is_some() {
        log.info(hooks, &format!("live viewer: {live_s:.2} s, inside the loop time"))?;
    }
    if checkpoint_s > 0.0 {
        log.info(hooks, &format!("periodic checkpoints: {checkpoint_s:.2} s, inside the loop time"))?;
    }
    state.loop_s = prior_loop_s + t_loop.elapsed().as_secs_f64();
    finish(dataset, slam, &folder, &mut log, hooks, state, t_start, stopped_at)
}

/// The log lines of one processed frame.
fn log_outcome(
    log: &mut RunLog,
    hooks: &mut dyn RunObserver,
    slam: &Slam,
    outcome: &StepOutcome,
) -> Result<(), SlamError> {
    let i = outcome.frame_index;
    if outcome.keyframe == Some(KeyframeReason::First) {
        if let (Some(b), Some(model)) = (slam.scene_box(), slam.model()) {
            let (bmin, bmax) = crate::scene::corners(&b);
            log.info(hooks, &format!("scene box {bmin:?} .. {bmax:?} (side {:.2} m)", b.largest_side()))?;
            log.info(hooks, &format!("field: {} parameters, {} bytes", model.param_count(), model.param_bytes()))?;
        }
        let iters = slam.config().mapping.first_frame_iters;
        let dt = outcome.timing.mapping_s;
        return log.info(hooks, &format!("frame {i}: map initialised ({iters} iterations, {dt:.2} s)"));
    }
    for flag in &outcome.flags {
        if matches!(flag, FrameFlag::OutsideSceneBox { .. }) && outside_before(slam, i) {
            continue;
        }
        log.warn(hooks, &format!("frame {i}: {}", describe_flag(flag)))?;
    }
    if let Some(reason) = outcome.keyframe {
        log.info(hooks, &format!("frame {i}: keyframe {}{}", slam.keyframe_list().len() - 1, reason.log_note()))?;
    }
    if let Some(l) = slam.records().loops.last().filter(|l| l.frame == i && outcome.keyframe.is_some()) {
        let verdict = if l.accepted { "closed: the submaps after the first moved" } else { "rejected" };
        log.info(
            hooks,
            &format!(
                "frame {i}: loop candidate keyframe {} -> keyframe {} (submap {}, {:.2} m apart, {:.1} m of path): {} \
                 ({verdict}; {:.0} % overlap, {:.0} % inliers, RMSE {:.1} mm, conditioning {:.3}, correction {:.1} cm / \
                 {:.2} deg)",
                l.keyframe,
                l.target_keyframe,
                l.target_submap + 1,
                l.distance_m,
                l.path_length_m,
                l.decision,
                100.0 * l.overlap_fraction,
                100.0 * l.inlier_fraction,
                1000.0 * l.rmse_m,
                l.conditioning,
                100.0 * l.correction_m,
                l.correction_rad.to_degrees()
            ),
        )?;
    }
    if outcome.keyframe == Some(KeyframeReason::Submap)
        && let Some(start) = slam.records().submap_starts.last()
    {
        let n = slam.records().submap_starts.len() + 1;
        let (bmin, bmax) = (start.scene_box_min, start.scene_box_max);
        let params = slam.model().map_or(0, |m| m.param_count());
        log.info(
            hooks,
            &format!(
                "frame {i}: only {:.1} % of the view lies inside the submap's box, so submap {n} starts here: \
                 box {bmin:?} .. {bmax:?}, {params} parameters ({:.2} s to initialise)",
                100.0 * start.inside_fraction,
                outcome.timing.mapping_s
            ),
        )?;
    }
    Ok(())
}

/// Whether the frame before `i` was flagged outside the scene box too: the log warns once per
/// stretch of such frames (metrics.json lists every one).
fn outside_before(slam: &Slam, i: usize) -> bool {
    let mut earlier = slam.records().flagged.iter().rev().filter(|r| r.frame < i);
    earlier
        .next()
        .is_some_and(|r| r.frame + 1 == i && r.flags.iter().any(|f| matches!(f, FrameFlag::OutsideSceneBox { .. })))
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
        FrameFlag::OutsideSceneBox { inside_fraction } => format!(
            "only {:.0} % of the view lies inside the scene box: the camera is leaving the region the map \
             holds, so tracking and mapping use the rest (set a larger box with scene.min_side_m or \
             scene.bounds)",
            100.0 * inside_fraction
        ),
    }
}

/// The final refinement (docs/model.md §Final refinement), logged as it goes.
fn refine(slam: &mut Slam, log: &mut RunLog, hooks: &mut dyn RunObserver) -> Result<(), SlamError> {
    let (frames, submaps) = slam.refinement_pending();
    if frames == 0 {
        return Ok(());
    }
    let iters = slam.config().mapping.final_iters;
    log.info(
        hooks,
        &format!("final refinement: {submaps} submap(s), {frames} mapped frames, {iters} iterations each"),
    )?;
    slam.refine_map_with(&mut |r| {
        log.info(
            hooks,
            &format!(
                "refined submap {}: {} frames, {} rays, loss {:.4} -> {:.4} ({:.1} s)",
                r.submap, r.frames, r.rays, r.first_loss, r.last_loss, r.time_s
            ),
        )
    })?;
    Ok(())
}

/// The end of a session: outputs, resume state or its removal, ATE, metrics.
#[allow(clippy::too_many_arguments)]
fn finish(
    dataset: &dyn Dataset,
    mut slam: Slam,
    folder: &RunFolder,
    log: &mut RunLog,
    hooks: &mut dyn RunObserver,
    state: SessionState,
    t_start: Instant,
    stopped_at: Option<usize>,
) -> Result<RunSummary, SlamError> {
    // A finished run refines its map; one stopped for a resume keeps the rays for when it finishes.
    if stopped_at.is_none() {
        refine(&mut slam, log, hooks)?;
    }
    // A finished run is not stepped again: its training state goes before the final meshing.
    let outputs = slam.write_outputs(folder, stopped_at.is_none())?;
    let last_frame = slam.records().frame_times.last().map_or(0, |f| f.frame);
    let mesh = &outputs.mesh.mesh;
    hooks.on_live(&LiveView { frame_index: last_frame, slam: &slam, final_mesh: Some(mesh), is_final: true });
    log.info(
        hooks,
        &format!(
            "mesh: {} vertices, {} faces, {} faces carved as seen-through free space, {} as seen from behind, {} in \
             space the frames saw through away from measured surfaces, {} in small pieces ({:.2} s)",
            mesh.num_vertices(),
            mesh.num_faces(),
            outputs.mesh.carved_faces,
            outputs.mesh.back_faces,
            outputs.mesh.seen_free_faces,
            outputs.mesh.small_component_faces,
            slam.records().timings.mesh_s
        ),
    )?;
    // A prior session's time is in the timings already (resumed runs).
    slam.records_mut().timings.total_s += t_start.elapsed().as_secs_f64();
    let run = RunContext {
        dataset: dataset.name(),
        processed: state.processed,
        loop_s: state.loop_s,
        resumed: state.resumed,
        interrupted: stopped_at.is_some(),
        memory_samples: state.memory_samples.clone(),
    };
    match stopped_at {
        Some(next) => {
            crate::resume::save(folder, SessionState { next_frame: next, ..state }, &slam)?;
            log.warn(
                hooks,
                &format!(
                    "interrupted before frame {next}: run folder written; continue with `s3slam run DATASET --resume {}`",
                    folder.dir().display()
                ),
            )?;
        }
        None => crate::resume::remove(folder)?,
    }
    let (metrics, ate_error) = slam.metrics(run, &outputs);
    if let Some(e) = ate_error {
        log.warn(hooks, &format!("ATE not computed: {e}"))?;
    }
    if let Some(ate) = metrics.ate_rmse_m {
        log.info(hooks, &format!("ATE RMSE {:.2} cm over {} frames", 100.0 * ate, metrics.ate_frames))?;
    }
    let c = metrics.records.counters;
    if c.total() > 0 {
        log.warn(
            hooks,
            &format!(
                "optimiser steps lost to non-finite losses or gradients: tracking {} skipped iterations and {} \
                 refused pose steps; mapping {} skipped iterations ({} refused field steps) and {} refused pose \
                 steps (metrics.json `counters`)",
                c.skipped_tracking_iterations,
                c.refused_tracking_pose_steps,
                c.skipped_mapping_iterations,
                c.refused_field_steps,
                c.refused_mapping_pose_steps
            ),
        )?;
    }
    folder.write_metrics(&metrics)?;
    log.info(
        hooks,
        &format!(
            "done: {} frames, {} keyframes, {:.3} s per frame",
            metrics.frames, metrics.keyframes, metrics.time_per_frame_s
        ),
    )?;
    log.flush()?;
    Ok(RunSummary {
        out_dir: folder.dir().to_path_buf(),
        frames: metrics.frames,
        keyframes: metrics.keyframes,
        ate_rmse_m: metrics.ate_rmse_m,
        time_per_frame_s: metrics.time_per_frame_s,
        flagged_frames: metrics.n_flagged,
        param_bytes: metrics.param_bytes,
        param_count: metrics.param_count,
        stored_param_count: metrics.stored_param_count,
        peak_rss_bytes: metrics.peak_rss_bytes,
        interrupted: stopped_at.is_some(),
    })
}
