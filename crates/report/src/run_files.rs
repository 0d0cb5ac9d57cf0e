//! A run folder's files read back for the report, through the run folder's owner
//! ([`s3slam_slam::RunFolder`]): the typed `metrics.json` with its per-frame records,
//! `trajectory.txt`, `gt_trajectory.txt`, `keyframes.txt`, and the per-frame ATE errors of the
//! estimate after the benchmark's Horn alignment (the errors whose RMSE is the ATE).

use crate::ReportError;
use s3slam_eval::associate::{DEFAULT_MAX_DIFF_S, associate};
use s3slam_math::{Se3, Trajectory};
use s3slam_slam::run_folder::files;
use s3slam_slam::{RunFolder, RunMetrics};
use serde_json::Value;
use std::path::{Path, PathBuf};

/// The estimate against the ground truth, pose by pose.
#[derive(Clone, Debug, PartialEq)]
pub struct AteSeries {
    /// Row of `trajectory.txt` of each matched pose.
    pub est_rows: Vec<usize>,
    /// Row of `gt_trajectory.txt` of each matched pose.
    pub gt_rows: Vec<usize>,
    /// Position error after alignment, metres (same order).
    pub errors_m: Vec<f64>,
    /// The rigid alignment applied to the estimate (`gt_from_est`).
    pub gt_from_est: Se3,
    /// RMSE of `errors_m`.
    pub rmse_m: f64,
}

/// The files of one run folder.
#[derive(Clone, Debug)]
pub struct RunFiles {
    /// The folder.
    pub dir: PathBuf,
    /// `metrics.json`, typed (keys an older run did not write take their defaults).
    pub metrics: RunMetrics,
    /// The same metrics as a JSON object, for the report's metrics table.
    pub metrics_json: Value,
    /// `trajectory.txt`.
    pub trajectory: Trajectory,
    /// `gt_trajectory.txt`, when the run had ground truth.
    pub gt: Option<Trajectory>,
    /// Frame index of each `trajectory.txt` row (from `frame_times`; `None` for runs that predate it).
    pub row_frames: Option<Vec<usize>>,
    /// Frames with flags.
    pub flagged: Vec<usize>,
    /// Frame index of each keyframe (`keyframes.txt`).
    pub keyframe_frames: Vec<usize>,
}

fn read_text(path: &Path) -> Result<String, ReportError> {
    if !path.exists() {
        return Err(ReportError::Missing { path: path.to_path_buf() });
    }
    std::fs::read_to_string(path).map_err(|e| ReportError::os(path, e))
}

/// Reads a JSON file that must hold an object.
pub fn read_json_object(path: &Path) -> Result<Value, ReportError> {
    let text = read_text(path)?;
    let v: Value = serde_json::from_str(&text).map_err(|e| ReportError::bad(path, format!("not JSON: {e}")))?;
    if !v.is_object() {
        return Err(ReportError::bad(path, "expected a JSON object"));
    }
    Ok(v)
}

/// The typed `metrics.json` of `folder` (missing: [`ReportError::Missing`]).
pub fn read_metrics(folder: &RunFolder) -> Result<RunMetrics, ReportError> {
    let path = folder.path(files::METRICS);
    if !path.exists() {
        return Err(ReportError::Missing { path });
    }
    folder.read_metrics().map_err(|e| ReportError::bad(&path, e.to_string()))
}

impl RunFiles {
    /// Reads the folder; `metrics.json` and `trajectory.txt` are required, the rest optional.
    pub fn load(dir: &Path) -> Result<Self, ReportError> {
        let folder = RunFolder::open(dir);
        let metrics = read_metrics(&folder)?;
        let metrics_json =
            serde_json::to_value(&metrics).map_err(|e| ReportError::bad(folder.path(files::METRICS), e.to_string()))?;
        let traj_path = folder.path(files::TRAJECTORY);
        if !traj_path.exists() {
            return Err(ReportError::Missing { path: traj_path });
        }
        let trajectory = folder.read_trajectory().map_err(|e| ReportError::bad(&traj_path, e.to_string()))?;
        let gt = folder
            .read_gt_trajectory()
            .map_err(|e| ReportError::bad(folder.path(files::GT_TRAJECTORY), e.to_string()))?;
        let flagged = metrics.records.flagged.iter().map(|f| f.frame).collect();
        // Every processed frame has one trajectory row and one frame_times record, in order.
        let frames = &metrics.records.frame_times;
        let row_frames = (frames.len() == trajectory.len()).then(|| frames.iter().map(|f| f.frame).collect());
        let keyframe_frames = if folder.path(files::KEYFRAMES).exists() {
            let rows =
                folder.read_keyframes().map_err(|e| ReportError::bad(folder.path(files::KEYFRAMES), e.to_string()))?;
            rows.iter().map(|r| r.frame_index).collect()
        } else {
            Vec::new()
        };
        Ok(Self { dir: dir.to_path_buf(), metrics, metrics_json, trajectory, gt, row_frames, flagged, keyframe_frames })
    }

    /// Frame index of trajectory row `row` (the row itself for runs without `frame_times`).
    pub fn frame_of_row(&self, row: usize) -> usize {
        self.row_frames.as_ref().and_then(|f| f.get(row).copied()).unwrap_or(row)
    }

    /// Per-pose ATE errors, when there is ground truth with at least 3 matched poses.
    pub fn ate_series(&self) -> Result<Option<AteSeries>, ReportError> {
        let Some(gt) = &self.gt else { return Ok(None) };
        let pairs = associate(gt, &self.trajectory, DEFAULT_MAX_DIFF_S, 0.0)
            .map_err(|e| ReportError::stage("associating trajectory.txt with gt_trajectory.txt", e))?;
        if pairs.len() < 3 {
            return Ok(None);
        }
        let g: Vec<Se3> = pairs.iter().map(|&(i, _)| gt.poses[i].world_from_cam).collect();
        let e: Vec<Se3> = pairs.iter().map(|&(_, j)| self.trajectory.poses[j].world_from_cam).collect();
        let (report, errors_m) =
            s3slam_eval::compute_ate(&g, &e, false).map_err(|e| ReportError::stage("ATE of trajectory.txt", e))?;
        let m: [f64; 16] = std::array::from_fn(|k| report.gt_from_est[k / 4][k % 4]);
        let gt_from_est = Se3::from_row_major(&m).map_err(|e| ReportError::stage("ATE alignment", e))?;
        Ok(Some(AteSeries {
            est_rows: pairs.iter().map(|&(_, j)| j).collect(),
            gt_rows: pairs.iter().map(|&(i, _)| i).collect(),
            errors_m,
            gt_from_est,
            rmse_m: report.rmse_m,
        }))
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use crate::test_support::{tmp_dir, write_tum};
    use s3slam_math::{So3, Vec3};

    fn at(x: f64, y: f64) -> Se3 {
        Se3::new(So3::identity(), Vec3::new(x, y, 0.0))
    }

    /// The estimate is the ground truth with row 2 moved by 0.5 m along y: after alignment
    /// (a shift of 0.1 m), the errors are 0.1, 0.1, 0.4, 0.1, 0.1 m (RMSE 0.2 m).
    #[test]
    fn ate_series_by_hand_and_frame_mapping() {
        let dir = tmp_dir("run_files");
        let gt: Vec<Se3> = (0..5).map(|i| at(i as f64, 0.0)).collect();
        let est: Vec<Se3> = (0..5).map(|i| at(i as f64, if i == 2 { 0.5 } else { 0.0 })).collect();
        write_tum(&dir.join("gt_trajectory.txt"), &gt);
        write_tum(&dir.join("trajectory.txt"), &est);
        let frame_times: Vec<Value> = (0..5)
            .map(|i| {
                serde_json::json!({"frame": i + 3, "time_s": 0.5, "tracking_s": 0.1, "mapping_s": 0.3, "keyframe": i == 0})
            })
            .collect();
        let metrics = serde_json::json!({
            "frames": 5,
            "frame_times": frame_times,
            "tracking": [{"frame": 4, "initial_loss": 2.0, "best_loss": null}],
            "flagged": [{"frame": 6, "flags": []}],
        });
        std::fs::write(dir.join("metrics.json"), metrics.to_string()).unwrap();
        std::fs::write(dir.join("keyframes.txt"), "# header\n3 0.1 0 0 0 0 0 0 1\n5 0.2 0 0 0 0 0 0 1\n").unwrap();
        let run = RunFiles::load(&dir).unwrap();
        assert_eq!(run.frame_of_row(2), 5);
        assert_eq!(run.keyframe_frames, vec![3, 5]);
        assert_eq!(run.flagged, vec![6]);
        assert!(run.metrics.records.tracking[0].best_loss.is_nan());
        let s = run.ate_series().unwrap().unwrap();
        assert_eq!(s.est_rows, vec![0, 1, 2, 3, 4]);
        let want = [0.1, 0.1, 0.4, 0.1, 0.1];
        for (e, w) in s.errors_m.iter().zip(want) {
            assert!((e - w).abs() < 1e-9, "{:?}", s.errors_m);
        }
        assert!((s.rmse_m - 0.2).abs() < 1e-9);
        // The alignment the plots apply is the one behind the errors. (The ground truth is
        // collinear, so a 180° turn about it fits as well as the 0.1 m shift: only distances are checked.)
        for ((g, e), err) in gt.iter().zip(&est).zip(&s.errors_m) {
            let d = (s.gt_from_est.transform_point(&e.translation) - g.translation).norm();
            assert!((d - err).abs() < 1e-9);
        }
    }

    #[test]
    fn bad_files_are_named() {
        let dir = tmp_dir("run_files_bad");
        let err = RunFiles::load(&dir).unwrap_err().to_string();
        assert!(err.contains("metrics.json") && err.contains("missing"), "{err}");
        std::fs::write(dir.join("metrics.json"), "{\"frame_times\": [{\"frame\": -1}]}").unwrap();
        write_tum(&dir.join("trajectory.txt"), &[at(0.0, 0.0)]);
        let err = RunFiles::load(&dir).unwrap_err().to_string();
        assert!(err.contains("metrics.json") && err.contains("invalid value: integer `-1`"), "{err}");
        std::fs::write(dir.join("metrics.json"), "[1]").unwrap();
        let err = RunFiles::load(&dir).unwrap_err().to_string();
        assert!(err.contains("metrics.json") && err.contains("invalid type"), "{err}");
    }
}
