//! The records a run keeps and `metrics.json` reports: wall time per phase, per-frame tracking
//! losses, flags and skips, the step counters, resident memory, and the metrics record itself
//! (schema in docs/formats.md §metrics.json). The run folder's owner ([`crate::run_folder`]) writes
//! and reads them.

use crate::tracker::FrameFlag;
use serde::{Deserialize, Serialize};
use std::path::PathBuf;

/// Wall time per phase, seconds.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct PhaseTimings {
    /// Reading and decoding frames.
    pub io_s: f64,
    /// The first frame's mapping iterations.
    pub first_frame_mapping_s: f64,
    /// Tracking.
    pub tracking_s: f64,
    /// Keyframe selection and storage.
    pub keyframes_s: f64,
    /// HBA mapping after the first frame.
    pub mapping_s: f64,
    /// The final refinement of every submap's field (docs/model.md §Final refinement).
    pub refine_s: f64,
    /// Marching cubes.
    pub mesh_s: f64,
    /// Checkpoint and the other output files.
    pub write_s: f64,
    /// The whole run.
    pub total_s: f64,
}

/// One tracked frame's losses.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct TrackingRecord {
    /// Frame index.
    pub frame: usize,
    /// Loss at the initial (constant-velocity) guess.
    #[serde(deserialize_with = "null_as_nan")]
    pub initial_loss: f64,
    /// Best loss, whose pose was kept.
    #[serde(deserialize_with = "null_as_nan")]
    pub best_loss: f64,
}

/// JSON writes NaN and ±∞ as `null`; they read back as NaN.
fn null_as_nan<'de, D: serde::Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
    Ok(Option::<f64>::deserialize(d)?.unwrap_or(f64::NAN))
}

/// The flags of one frame.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct FlagRecord {
    /// Frame index.
    pub frame: usize,
    /// What was flagged.
    pub flags: Vec<FrameFlag>,
}

/// A frame the run skipped (no pose, no trajectory row), and why.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SkipRecord {
    /// Frame index.
    pub frame: usize,
    /// Why: the reader's error (corrupt or missing image), a size mismatch, or no valid depth
    /// before the map could start.
    pub reason: String,
}

/// Memory held at the end of the run, by owner (bytes), and resident memory along the run.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct MemoryAccount {
    /// Trainable field parameters (f32).
    pub parameters: usize,
    /// Optimiser state of the field (Adam moments, per-entry step counts).
    pub optimizer_state: usize,
    /// Field gradient accumulators (allocated and zeroed in full).
    pub gradient_buffers: usize,
    /// Keyframe store: stored rays and per-keyframe records.
    pub keyframe_store: usize,
    /// Of which: the keyframes' depth limits kept for meshing.
    pub keyframe_depth_for_meshing: usize,
    /// Rays of the mapped frames kept for the final refinement (docs/model.md §Final refinement):
    /// what they held when it ran and freed them, or hold now.
    #[serde(default)]
    pub refinement_rays: usize,
    /// Per-frame records that grow with the sequence: poses, tracking and flag records.
    pub per_frame_records: usize,
    /// Every submap's surface voxels (docs/model.md §Meshing), as hash-set capacity.
    pub surface_voxels: usize,
    /// Reusable ray and gradient buffers of the tracker, the mapper and the kernel.
    pub buffers: usize,
    /// Sum of the above (the depth limits counted once).
    pub accounted: usize,
    /// Peak resident memory of the process (VmHWM).
    pub peak_rss: Option<u64>,
    /// Resident memory at the end (VmRSS).
    pub rss_at_end: Option<u64>,
    /// Resident memory sampled along the run.
    pub samples: Vec<MemorySample>,
}

/// Resident memory after one frame.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct MemorySample {
    /// Frame index.
    pub frame: usize,
    /// Keyframes at that point.
    pub keyframes: usize,
    /// Bytes of the keyframe store.
    pub keyframe_store: usize,
    /// Resident memory (VmRSS), bytes.
    pub rss: Option<u64>,
}

/// Serde default of a submap count: runs written before submaps had one.
pub(crate) fn one_submap() -> usize {
    1
}

/// A submap count of one is left out of `run_info.json`.
pub(crate) fn is_one_submap(n: &usize) -> bool {
    *n == 1
}

/// What the step core records as it goes; one piece in both the resume state and `metrics.json`.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct RunRecords {
    /// Wall time per phase.
    pub timings: PhaseTimings,
    /// Tracking losses per tracked frame.
    pub tracking: Vec<TrackingRecord>,
    /// Frames with flags (tracking failures, missing depth, jumps).
    pub flagged: Vec<FlagRecord>,
    /// Frames without a pose: leading frames without valid depth, frames the reader could not
    /// decode (corrupt or missing files), frames of another size than the camera.
    pub skipped_frames: Vec<SkipRecord>,
    /// Wall time of every processed frame, in trajectory order (the run report plots it).
    pub frame_times: Vec<FrameTiming>,
    /// Steps the optimisers refused or skipped.
    pub counters: StepCounters,
    /// The submaps started after the first, in order (docs/model.md §Submaps).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub submap_starts: Vec<SubmapStart>,
    /// Every revisit candidate judged, accepted or not, in order (docs/model.md §Loop closure).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub loops: Vec<LoopRecord>,
    /// The final refinement of each submap, oldest first (docs/model.md §Final refinement; empty when
    /// it did not run).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub refinement: Vec<RefinementRecord>,
}

/// One submap's final refinement (docs/model.md §Final refinement).
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct RefinementRecord {
    /// The submap (0 = the first).
    pub submap: usize,
    /// Mapped frames whose kept rays it drew from.
    pub frames: usize,
    /// Rays those frames kept.
    pub rays: usize,
    /// Iterations run.
    pub iters: u32,
    /// Loss of the first iteration (the weighted terms of paper eq. (5), as mapping reports them).
    #[serde(deserialize_with = "null_as_nan")]
    pub first_loss: f64,
    /// Loss of the last iteration.
    #[serde(deserialize_with = "null_as_nan")]
    pub last_loss: f64,
    /// Iterations without a field step: a non-finite loss, or a step the optimiser refused.
    pub skipped_iterations: u32,
    /// Wall time, seconds.
    pub time_s: f64,
}

/// A judged revisit: a new keyframe registered onto an older submap's keyframe.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct LoopRecord {
    /// The frame of the new keyframe.
    pub frame: usize,
    /// The new keyframe.
    pub keyframe: usize,
    /// The older keyframe it was registered onto.
    pub target_keyframe: usize,
    /// That keyframe's submap.
    pub target_submap: usize,
    /// Whether the loop was closed.
    pub accepted: bool,
    /// `accepted`, `too_little_overlap`, `too_few_inliers`, `poor_fit`, `degenerate`,
    /// `correction_too_large`, `registration_failed` or `graph_failed`.
    pub decision: String,
    /// Camera centres' distance under the tracked poses, metres.
    pub distance_m: f64,
    /// Tracked path between the two keyframes, metres.
    pub path_length_m: f64,
    /// The registration's inlier fraction, of all the new keyframe's points (0 when it failed).
    pub inlier_fraction: f64,
    /// The fraction of those points the older keyframe could have seen (0 when it failed, and in
    /// records written before it existed).
    #[serde(default)]
    pub overlap_fraction: f64,
    /// Its point-to-plane RMSE, metres (0 when it failed).
    pub rmse_m: f64,
    /// How well the pairs pin all six directions of the pose (docs/model.md §Loop closure; 0 when
    /// it failed, and in records written before it existed).
    #[serde(default)]
    pub conditioning: f64,
    /// The correction it makes to the tracked relative pose, metres and radians (0 when it failed).
    pub correction_m: f64,
    /// See `correction_m`.
    pub correction_rad: f64,
}

/// Where a submap started: the frame that left the previous box, and the new box.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct SubmapStart {
    /// The frame (it becomes the submap's first keyframe).
    pub frame: usize,
    /// Its keyframe index.
    pub keyframe: usize,
    /// The share of that frame's view inside the previous submap's box.
    pub inside_fraction: f64,
    /// The new box, metres.
    pub scene_box_min: [f64; 3],
    /// See `scene_box_min`.
    pub scene_box_max: [f64; 3],
}

impl RunRecords {
    /// Records `flags` for `frame`, if any.
    pub fn flag(&mut self, frame: usize, flags: &[FrameFlag]) {
        if !flags.is_empty() {
            self.flagged.push(FlagRecord { frame, flags: flags.to_vec() });
        }
    }
}

/// Optimiser steps that did not happen because a loss or gradient was not finite: a sign of
/// divergence that would otherwise pass silently.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(default)]
pub struct StepCounters {
    /// Tracking iterations whose pass gave a non-finite loss (no pose step was tried).
    pub skipped_tracking_iterations: u64,
    /// Tracking pose steps refused because the pose gradient was not finite.
    pub refused_tracking_pose_steps: u64,
    /// Mapping iterations (first frame and HBA) rejected whole: a non-finite loss, or a refused
    /// field step.
    pub skipped_mapping_iterations: u64,
    /// Of those, the iterations whose field step was refused (a non-finite field gradient).
    pub refused_field_steps: u64,
    /// Mapping pose steps refused because that pose's gradient was not finite.
    pub refused_mapping_pose_steps: u64,
}

impl StepCounters {
    /// Adds one frame's tracking counts.
    pub fn add_tracking(&mut self, r: &crate::tracker::TrackResult) {
        self.skipped_tracking_iterations += u64::from(r.skipped_iterations);
        self.refused_tracking_pose_steps += u64::from(r.refused_pose_steps);
    }

    /// Adds one frame's mapping counts.
    pub fn add_mapping(&mut self, s: &crate::mapper::MapStats) {
        self.skipped_mapping_iterations += u64::from(s.skipped_iterations);
        self.refused_field_steps += u64::from(s.refused_field_steps);
        self.refused_mapping_pose_steps += u64::from(s.refused_pose_steps);
    }

    /// Steps lost in all (0 for a run without divergence); refused field steps are counted once, as
    /// the skipped mapping iterations they are part of.
    pub fn total(&self) -> u64 {
        self.skipped_tracking_iterations
            + self.refused_tracking_pose_steps
            + self.skipped_mapping_iterations
            + self.refused_mapping_pose_steps
    }
}

/// Contents of `metrics.json`. Every key has a default, so the metrics of older runs still load.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct RunMetrics {
    /// Dataset name.
    pub dataset: String,
    /// Frames processed (with a pose in `trajectory.txt`).
    pub frames: usize,
    /// Keyframes at the end.
    pub keyframes: usize,
    /// Of which the turn-back rule made (docs/model.md §Turn-back keyframes).
    pub turn_back_keyframes: usize,
    /// The keyframe rules' state at the end (their counters; [`crate::KeyframeSelector`]).
    pub keyframe_selector: crate::keyframe::KeyframeSelector,
    /// Mapping with ground-truth poses (no tracking).
    pub gt_poses: bool,
    /// Trainable parameters of the field, over all submaps: the tables' full size plus the decoders.
    pub param_count: usize,
    /// Their bytes (f32).
    pub param_bytes: usize,
    /// Of those, the ones `field.safetensors` stores, over all submaps: the decoders and the table blocks
    /// that hold a non-zero value (docs/model.md §Encoding, "Stored parameters").
    #[serde(default)]
    pub stored_param_count: usize,
    /// Submaps at the end (1 unless the camera left the first box; docs/model.md §Submaps).
    #[serde(default = "crate::records::one_submap")]
    pub submaps: usize,
    /// Loops closed and revisit candidates refused (docs/model.md §Loop closure; each is in `loops`).
    #[serde(default)]
    pub loops_accepted: usize,
    /// See `loops_accepted`.
    #[serde(default)]
    pub loops_rejected: usize,
    /// Bytes held by the keyframe store.
    pub keyframe_store_bytes: usize,
    /// Peak resident memory of the process (VmHWM), when the OS reports it.
    pub peak_rss_bytes: Option<u64>,
    /// Per-frame wall time of the frame loop (first-frame mapping included), seconds.
    pub time_per_frame_s: f64,
    /// Per-frame tracking time, seconds.
    pub tracking_time_per_frame_s: f64,
    /// Per-frame mapping time, seconds.
    pub mapping_time_per_frame_s: f64,
    /// The scene model's own phase split (kernel sampling, field, rendering, optimiser), seconds.
    pub model_timings: std::collections::BTreeMap<String, f64>,
    /// ATE RMSE in metres against the dataset's ground truth (Horn alignment, no scale).
    pub ate_rmse_m: Option<f64>,
    /// Frames that entered the ATE.
    pub ate_frames: usize,
    /// The scene box, metres.
    pub scene_box_min: [f64; 3],
    /// The scene box, metres.
    pub scene_box_max: [f64; 3],
    /// Mesh size.
    pub mesh_vertices: usize,
    /// Mesh size.
    pub mesh_faces: usize,
    /// Faces free-space carving removed from the mesh (`mesh.free_space_carving`).
    pub mesh_carved_faces: usize,
    /// Faces back-face carving removed from the mesh (`mesh.back_face_carving`; 0 in files written
    /// before it existed).
    #[serde(default)]
    pub mesh_back_faces: usize,
    /// Faces with a vertex in seen-through free space away from every surface mark, removed from the
    /// mesh (`mesh.free_voxel_m`; 0 in files written before it existed).
    #[serde(default)]
    pub mesh_seen_free_faces: usize,
    /// Faces in connected components under `mesh.min_component_area_m2`, removed from the mesh (0 in
    /// files written before it existed).
    #[serde(default)]
    pub mesh_small_component_faces: usize,
    /// Number of flagged frames.
    pub n_flagged: usize,
    /// The run was stopped before its last frame (Ctrl-C); the folder holds what resumes it.
    pub interrupted: bool,
    /// How many times this run was resumed.
    pub resumed: u32,
    /// Memory by owner, and resident memory along the run.
    pub memory: MemoryAccount,
    /// Timings, per-frame records and step counters.
    #[serde(flatten)]
    pub records: RunRecords,
}

/// One processed frame's wall time and its tracking / mapping parts, seconds.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct FrameTiming {
    /// Frame index.
    pub frame: usize,
    /// The whole frame (reading included), seconds.
    pub time_s: f64,
    /// Of which tracking, seconds.
    pub tracking_s: f64,
    /// Of which mapping (HBA; the first frame's initial mapping), seconds.
    pub mapping_s: f64,
    /// Whether the frame became a keyframe.
    pub keyframe: bool,
}

impl FrameTiming {
    /// Frame `frame` with no time spent yet.
    pub fn of(frame: usize) -> Self {
        Self { frame, time_s: 0.0, tracking_s: 0.0, mapping_s: 0.0, keyframe: false }
    }
}

/// What [`crate::run`] returns.
#[derive(Clone, Debug, PartialEq)]
pub struct RunSummary {
    /// The run folder.
    pub out_dir: PathBuf,
    /// Frames processed.
    pub frames: usize,
    /// Keyframes at the end.
    pub keyframes: usize,
    /// ATE RMSE in metres when the dataset has ground truth.
    pub ate_rmse_m: Option<f64>,
    /// Per-frame wall time of the frame loop, seconds.
    pub time_per_frame_s: f64,
    /// Frames flagged (tracking failure, missing depth, jump).
    pub flagged_frames: usize,
    /// Trainable parameter bytes.
    pub param_bytes: usize,
    /// Trainable parameters (the tables' full size and the decoders), over all submaps.
    pub param_count: usize,
    /// Of those, the ones the checkpoints store ([`RunMetrics::stored_param_count`]).
    pub stored_param_count: usize,
    /// Peak resident memory, bytes.
    pub peak_rss_bytes: Option<u64>,
    /// Stopped before the last frame (resume with the run folder).
    pub interrupted: bool,
}

/// Peak resident set size of this process (`VmHWM` in `/proc/self/status`), if available.
pub fn peak_rss_bytes() -> Option<u64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    parse_vm_hwm(&status)
}

/// Current resident set size of this process (`VmRSS`), if available.
pub fn rss_bytes() -> Option<u64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    parse_status_kb(&status, "VmRSS:")
}

fn parse_vm_hwm(status: &str) -> Option<u64> {
    parse_status_kb(status, "VmHWM:")
}

fn parse_status_kb(status: &str, key: &str) -> Option<u64> {
    let line = status.lines().find(|l| l.starts_with(key))?;
    let mut parts = line[key.len()..].split_whitespace();
    let value: u64 = parts.next()?.parse().ok()?;
    match parts.next() {
        Some("kB") | None => Some(value * 1024),
        Some(_) => None,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn vm_hwm_is_parsed_in_bytes() {
        let status = "Name:\tx\nVmPeak:\t  2000 kB\nVmHWM:\t    1536 kB\nVmRSS:\t 1000 kB\n";
        assert_eq!(parse_vm_hwm(status), Some(1536 * 1024));
        assert_eq!(parse_vm_hwm("VmRSS: 3 kB"), None);
        assert_eq!(parse_status_kb(status, "VmRSS:"), Some(1000 * 1024));
        if cfg!(target_os = "linux") {
            assert!(peak_rss_bytes().unwrap() > 1024 * 1024);
        }
    }
}
