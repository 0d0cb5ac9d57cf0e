//! What a run tells the outside (docs/formats.md §Run folder): the `log.txt` writer (also forwarded to
//! `tracing`), the progress observer the CLI draws its bar from (and a live viewer its frames, poses and
//! meshes), the `metrics.json` record, the run summary, and the peak resident memory read from
//! `/proc/self/status` (VmHWM).

use crate::SlamError;
use crate::tracker::FrameFlag;
use s3slam_io::Frame;
use s3slam_math::{PinholeCamera, Se3, Trajectory, TriMesh};
use s3slam_render::RenderedView;
use serde::{Deserialize, Serialize};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// Per-frame progress handed to the observer (the CLI's progress bar).
#[derive(Clone, Debug, PartialEq)]
pub struct FrameProgress {
    /// Index of the frame in the stream.
    pub frame_index: usize,
    /// Frames processed so far, this one included.
    pub processed: usize,
    /// Frames the run will process.
    pub total: usize,
    /// Keyframes so far.
    pub keyframes: usize,
    /// Best tracking loss of this frame (`None` when not tracked).
    pub tracking_loss: Option<f64>,
    /// Wall time spent on this frame, seconds.
    pub frame_time_s: f64,
    /// Whether the frame became a keyframe.
    pub is_keyframe: bool,
    /// Flags raised for this frame.
    pub flags: Vec<FrameFlag>,
}

/// Receives progress during [`crate::run`]; every method has an empty default.
pub trait RunObserver {
    /// Called once the run knows how many frames it will process.
    fn on_start(&mut self, _total_frames: usize) {}
    /// Called after each processed frame.
    fn on_frame(&mut self, _progress: &FrameProgress) {}
    /// Called for each line written to `log.txt`.
    fn on_log(&mut self, _line: &str) {}
    /// Called after each processed frame with its images and estimated pose (borrowed, free).
    fn on_frame_data(&mut self, _data: &FrameData<'_>) {}
    /// The costly extras this observer wants (live mesh, rendered views); asked once at the start.
    /// `None` (the default): the pipeline computes none of them.
    fn live_request(&self) -> Option<LiveRequest> {
        None
    }
    /// Called every [`LiveRequest::every_frames`] frames when asked for, and once at the end
    /// (with the final mesh).
    fn on_live(&mut self, _view: &LiveView<'_>) {}
    /// Asked before each frame: true stops the run there, as Ctrl-C does. The run then writes
    /// its folder with everything needed to resume (`metrics.json` says `interrupted`).
    fn should_stop(&mut self) -> bool {
        false
    }
}

/// One processed frame as a live viewer sees it, borrowed from the pipeline.
#[derive(Clone, Copy, Debug)]
pub struct FrameData<'a> {
    /// The input frame: index, timestamp, colour, metric depth, ground-truth pose if any.
    pub frame: &'a Frame,
    /// The intrinsics of the input frames.
    pub camera: &'a PinholeCamera,
    /// The pose estimated for this frame (later HBA refinements come with [`LiveView::trajectory`]).
    pub world_from_cam: Se3,
    /// Whether the frame became a keyframe.
    pub is_keyframe: bool,
}

/// The costly extras an observer asks for; a run without such an observer computes none.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LiveRequest {
    /// Send a [`LiveView`] every this many processed frames (at least 1).
    pub every_frames: usize,
    /// Marching-cubes voxel of the live mesh in metres (coarser than the final one keeps it
    /// cheap); `None`: no live mesh.
    pub mesh_voxel_m: Option<f64>,
    /// Render colour and depth at the current pose at 1/`render_downscale` of the input
    /// resolution; `None`: no rendering.
    pub render_downscale: Option<u32>,
}

/// A keyframe's current (HBA-refined) pose.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct KeyframePose {
    /// Index of the keyframe's frame in the stream.
    pub frame_index: usize,
    /// Its pose.
    pub world_from_cam: Se3,
}

/// Colour and depth rendered from the map at a frame's estimated pose.
#[derive(Clone, Copy, Debug)]
pub struct RenderedFrame<'a> {
    /// The (downscaled) camera the view was rendered with.
    pub camera: &'a PinholeCamera,
    /// The pose it was rendered at.
    pub world_from_cam: Se3,
    /// The rendered colour and depth.
    pub view: &'a RenderedView,
}

/// The map as it stands after a frame.
#[derive(Clone, Copy, Debug)]
pub struct LiveView<'a> {
    /// The newest processed frame.
    pub frame_index: usize,
    /// All processed frames' poses, through their anchor keyframes' refined poses.
    pub trajectory: &'a Trajectory,
    /// The keyframes' refined poses.
    pub keyframes: &'a [KeyframePose],
    /// The mesh (live voxel), or the final mesh at the end; `None` when not asked for.
    pub mesh: Option<&'a TriMesh>,
    /// The map rendered at the newest frame's pose, when asked for.
    pub rendered: Option<RenderedFrame<'a>>,
    /// True for the last view, sent after the final mesh.
    pub is_final: bool,
}

/// Two observers as one (the CLI's progress bar and a viewer); the first one's live request wins.
pub struct TeeObserver<'a>(pub &'a mut dyn RunObserver, pub &'a mut dyn RunObserver);

impl RunObserver for TeeObserver<'_> {
    fn on_start(&mut self, total_frames: usize) {
        self.0.on_start(total_frames);
        self.1.on_start(total_frames);
    }
    fn on_frame(&mut self, progress: &FrameProgress) {
        self.0.on_frame(progress);
        self.1.on_frame(progress);
    }
    fn on_log(&mut self, line: &str) {
        self.0.on_log(line);
        self.1.on_log(line);
    }
    fn on_frame_data(&mut self, data: &FrameData<'_>) {
        self.0.on_frame_data(data);
        self.1.on_frame_data(data);
    }
    fn live_request(&self) -> Option<LiveRequest> {
        self.0.live_request().or_else(|| self.1.live_request())
    }
    fn on_live(&mut self, view: &LiveView<'_>) {
        self.0.on_live(view);
        self.1.on_live(view);
    }
    fn should_stop(&mut self) -> bool {
        // Both are asked (no short cut), so each sees every poll.
        let a = self.0.should_stop();
        let b = self.1.should_stop();
        a || b
    }
}

/// An observer that ignores everything.
#[derive(Clone, Copy, Debug, Default)]
pub struct NullObserver;

impl RunObserver for NullObserver {}

/// `log.txt`: one line per event, with seconds since the start of the run.
pub struct RunLog {
    path: PathBuf,
    file: std::io::BufWriter<std::fs::File>,
    start: Instant,
}

impl RunLog {
    /// Creates (truncates) `path`.
    pub fn create(path: &Path) -> Result<Self, SlamError> {
        let file = std::fs::File::create(path).map_err(|e| SlamError::os(path, e))?;
        Ok(Self { path: path.to_path_buf(), file: std::io::BufWriter::new(file), start: Instant::now() })
    }

    /// Opens `path` for appending (a resumed run continues its log).
    pub fn append(path: &Path) -> Result<Self, SlamError> {
        let file =
            std::fs::OpenOptions::new().create(true).append(true).open(path).map_err(|e| SlamError::os(path, e))?;
        Ok(Self { path: path.to_path_buf(), file: std::io::BufWriter::new(file), start: Instant::now() })
    }

    /// Writes an INFO line (also a `tracing` debug event: the CLI's bar carries the progress).
    pub fn info(&mut self, hooks: &mut dyn RunObserver, msg: &str) -> Result<(), SlamError> {
        tracing::debug!("{msg}");
        self.line(hooks, "INFO", msg)
    }

    /// Writes a WARN line (also a `tracing` warning).
    pub fn warn(&mut self, hooks: &mut dyn RunObserver, msg: &str) -> Result<(), SlamError> {
        tracing::warn!("{msg}");
        self.line(hooks, "WARN", msg)
    }

    fn line(&mut self, hooks: &mut dyn RunObserver, level: &str, msg: &str) -> Result<(), SlamError> {
        let line = format!("[{:10.3}s] {level} {msg}", self.start.elapsed().as_secs_f64());
        hooks.on_log(&line);
        // Flushed per line: a long run's log must be readable while it runs (and after a crash).
        writeln!(self.file, "{line}").and_then(|()| self.file.flush()).map_err(|e| SlamError::os(&self.path, e))
    }

    /// Flushes the file.
    pub fn flush(&mut self) -> Result<(), SlamError> {
        self.file.flush().map_err(|e| SlamError::os(&self.path, e))
    }
}

/// Wall time per phase, seconds.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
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
    pub initial_loss: f64,
    /// Best loss, whose pose was kept.
    pub best_loss: f64,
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
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct MemoryAccount {
    /// Trainable field parameters (f32).
    pub parameters: usize,
    /// Optimiser state of the field (Adam moments, per-entry step counts).
    pub optimizer_state: usize,
    /// Field gradient accumulators (allocated; the OS maps only the touched pages).
    pub gradient_buffers: usize,
    /// Keyframe store: stored rays and per-keyframe records.
    pub keyframe_store: usize,
    /// Of which: the keyframes' depth limits kept for meshing.
    pub keyframe_depth_for_meshing: usize,
    /// Per-frame records that grow with the sequence: poses, tracking and flag records.
    pub per_frame_records: usize,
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

/// Contents of `metrics.json`.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct RunMetrics {
    /// Dataset name.
    pub dataset: String,
    /// Frames processed (with a pose in `trajectory.txt`).
    pub frames: usize,
    /// Keyframes at the end.
    pub keyframes: usize,
    /// Of which the turn-back rule made (docs/model.md §Turn-back keyframes).
    pub turn_back_keyframes: usize,
    /// Mapping with ground-truth poses (no tracking).
    pub gt_poses: bool,
    /// Trainable parameters of the field.
    pub param_count: usize,
    /// Their bytes (f32).
    pub param_bytes: usize,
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
    /// Wall time per phase.
    pub timings: PhaseTimings,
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
    #[serde(default)]
    pub mesh_carved_faces: usize,
    /// Frames without a pose: leading frames without valid depth, frames the reader could not
    /// decode (corrupt or missing files), frames of another size than the camera.
    pub skipped_frames: Vec<SkipRecord>,
    /// Tracking losses per tracked frame.
    pub tracking: Vec<TrackingRecord>,
    /// Frames with flags (tracking failures, missing depth, jumps).
    pub flagged: Vec<FlagRecord>,
    /// Number of flagged frames.
    pub n_flagged: usize,
    /// The run was stopped before its last frame (Ctrl-C); the folder holds what resumes it.
    pub interrupted: bool,
    /// How many times this run was resumed.
    pub resumed: u32,
    /// Memory by owner, and resident memory along the run.
    pub memory: MemoryAccount,
    /// Wall time of every processed frame, in trajectory order (the run report plots it).
    pub frame_times: Vec<FrameTiming>,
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

    #[derive(Default)]
    struct Count {
        starts: usize,
        frames: usize,
        logs: usize,
        lives: usize,
        request: Option<LiveRequest>,
    }

    impl RunObserver for Count {
        fn on_start(&mut self, _: usize) {
            self.starts += 1;
        }
        fn on_frame(&mut self, _: &FrameProgress) {
            self.frames += 1;
        }
        fn on_log(&mut self, _: &str) {
            self.logs += 1;
        }
        fn live_request(&self) -> Option<LiveRequest> {
            self.request
        }
        fn on_live(&mut self, _: &LiveView<'_>) {
            self.lives += 1;
        }
    }

    #[test]
    fn tee_forwards_every_call_to_both_and_takes_the_first_live_request() {
        let ask = |n| Some(LiveRequest { every_frames: n, mesh_voxel_m: None, render_downscale: None });
        let (mut a, mut b) = (Count::default(), Count { request: ask(3), ..Count::default() });
        let mut tee = TeeObserver(&mut a, &mut b);
        assert_eq!(tee.live_request(), ask(3));
        tee.on_start(2);
        let progress = FrameProgress {
            frame_index: 0,
            processed: 1,
            total: 2,
            keyframes: 1,
            tracking_loss: None,
            frame_time_s: 0.1,
            is_keyframe: true,
            flags: Vec::new(),
        };
        tee.on_frame(&progress);
        tee.on_log("x");
        let trajectory = Trajectory::default();
        tee.on_live(&LiveView {
            frame_index: 0,
            trajectory: &trajectory,
            keyframes: &[],
            mesh: None,
            rendered: None,
            is_final: true,
        });
        for c in [&a, &b] {
            assert_eq!((c.starts, c.frames, c.logs, c.lives), (1, 1, 1, 1));
        }
        a.request = ask(5);
        assert_eq!(TeeObserver(&mut a, &mut b).live_request(), ask(5));
        assert_eq!(TeeObserver(&mut NullObserver, &mut NullObserver).live_request(), None);
    }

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
