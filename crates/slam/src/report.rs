//! What a run tells the outside (DESIGN §5): the `log.txt` writer (also forwarded to `tracing`),
//! the progress observer the CLI draws its bar from, the `metrics.json` record, the run summary,
//! and the peak resident memory read from `/proc/self/status` (VmHWM).

use crate::SlamError;
use crate::tracker::FrameFlag;
use serde::Serialize;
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
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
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
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct TrackingRecord {
    /// Frame index.
    pub frame: usize,
    /// Loss at the initial (constant-velocity) guess.
    pub initial_loss: f64,
    /// Best loss, whose pose was kept.
    pub best_loss: f64,
}

/// The flags of one frame.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct FlagRecord {
    /// Frame index.
    pub frame: usize,
    /// What was flagged.
    pub flags: Vec<FrameFlag>,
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
    /// Leading frames skipped for lack of valid depth.
    pub skipped_frames: Vec<usize>,
    /// Tracking losses per tracked frame.
    pub tracking: Vec<TrackingRecord>,
    /// Frames with flags (tracking failures, missing depth, jumps).
    pub flagged: Vec<FlagRecord>,
    /// Number of flagged frames.
    pub n_flagged: usize,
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
}

/// Peak resident set size of this process (`VmHWM` in `/proc/self/status`), if available.
pub fn peak_rss_bytes() -> Option<u64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    parse_vm_hwm(&status)
}

fn parse_vm_hwm(status: &str) -> Option<u64> {
    let line = status.lines().find(|l| l.starts_with("VmHWM:"))?;
    let mut parts = line["VmHWM:".len()..].split_whitespace();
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
        if cfg!(target_os = "linux") {
            assert!(peak_rss_bytes().unwrap() > 1024 * 1024);
        }
    }
}
