//! Trajectory evaluation end to end (docs/model.md §Evaluation): read two trajectory files,
//! associate them by timestamp, compute ATE (Horn alignment without scale) and RPE, and present
//! the result as a report, a flat JSON object with stable keys, or a text table.

use crate::associate::{DEFAULT_MAX_DIFF_S, associate};
use crate::{AteReport, EvalError, RpeDelta, RpeReport, compute_ate, compute_rpe};
use s3slam_io::ReaderOptions;
use s3slam_io::trajectory::{MissingPoses, TrajectoryReadOptions, read_trajectory};
use s3slam_math::{Se3, Trajectory};
use serde::{Deserialize, Serialize};
use std::path::Path;

/// Options of a trajectory evaluation. The defaults are the TUM benchmark's.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TrajectoryEvalOptions {
    /// Association window in seconds (strict: |Δt| < max_diff_s). Default 0.02.
    pub max_diff_s: f64,
    /// Added to the estimate's timestamps before association. Default 0.
    pub offset_s: f64,
    /// RPE step. Default 1 frame.
    pub rpe_delta: RpeDelta,
    /// Align with scale (Umeyama similarity) instead of rigidly; for monocular estimates only.
    pub with_scale: bool,
    /// Frame rate for matrix-line files (Replica `traj.txt`), which carry no clock: line k gets
    /// the timestamp k / fps, or k when `None`. Default: the dataset readers' frame rate (30), so
    /// the `trajectory.txt` of a run on a Replica folder associates with the folder's `traj.txt`.
    pub matrix_fps: Option<f64>,
}

impl Default for TrajectoryEvalOptions {
    fn default() -> Self {
        Self {
            max_diff_s: DEFAULT_MAX_DIFF_S,
            offset_s: 0.0,
            rpe_delta: RpeDelta::Frames(1),
            with_scale: false,
            matrix_fps: Some(ReaderOptions::default().fps),
        }
    }
}

/// The outcome of a trajectory evaluation.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TrajectoryEvalReport {
    /// Poses in the ground truth (after skipping missing ones).
    pub n_gt: usize,
    /// Ground-truth pose lines skipped as missing (`-inf` rows).
    pub n_gt_missing: usize,
    /// Poses in the estimate.
    pub n_est: usize,
    /// Matched pose pairs.
    pub n_matched: usize,
    /// Absolute trajectory error.
    pub ate: AteReport,
    /// Relative pose error.
    pub rpe: RpeReport,
    /// Association window used, seconds.
    pub max_diff_s: f64,
    /// Time offset used, seconds.
    pub offset_s: f64,
}

/// The flat JSON summary. Key names are a contract with scripts: add keys, never rename.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TrajectoryEvalSummary {
    /// ATE RMSE, metres.
    pub ate_rmse_m: f64,
    /// ATE mean, metres.
    pub ate_mean_m: f64,
    /// ATE median, metres.
    pub ate_median_m: f64,
    /// ATE population standard deviation, metres.
    pub ate_std_m: f64,
    /// ATE minimum, metres.
    pub ate_min_m: f64,
    /// ATE maximum, metres.
    pub ate_max_m: f64,
    /// RPE translation RMSE, metres.
    pub rpe_trans_m: f64,
    /// RPE translation mean, metres.
    pub rpe_trans_mean_m: f64,
    /// RPE rotation RMSE, degrees.
    pub rpe_rot_deg: f64,
    /// RPE rotation mean, degrees.
    pub rpe_rot_mean_deg: f64,
    /// RPE step, as text ("1 frame", "0.5 m").
    pub rpe_delta: String,
    /// RPE pose pairs.
    pub rpe_pairs: usize,
    /// Matched pose pairs.
    pub n_matched: usize,
    /// Ground-truth poses.
    pub n_gt: usize,
    /// Estimated poses.
    pub n_est: usize,
    /// Alignment scale (1 for the rigid alignment).
    pub scale: f64,
}

/// Evaluates an estimate against the ground truth (both in memory).
pub fn evaluate_trajectories(
    gt: &Trajectory,
    est: &Trajectory,
    opts: &TrajectoryEvalOptions,
) -> Result<TrajectoryEvalReport, EvalError> {
    let matches = associate(gt, est, opts.max_diff_s, opts.offset_s)?;
    const NEEDED: usize = 3;
    if matches.len() < NEEDED {
        return Err(EvalError::TooFewMatches {
            matched: matches.len(),
            n_est: est.len(),
            max_diff_s: opts.max_diff_s,
            needed: NEEDED,
        });
    }
    let g: Vec<Se3> = matches.iter().map(|&(i, _)| gt.poses[i].world_from_cam).collect();
    let e: Vec<Se3> = matches.iter().map(|&(_, j)| est.poses[j].world_from_cam).collect();
    let (ate, _) = compute_ate(&g, &e, opts.with_scale)?;
    let rpe = compute_rpe(&g, &e, opts.rpe_delta)?;
    Ok(TrajectoryEvalReport {
        n_gt: gt.len(),
        n_gt_missing: 0,
        n_est: est.len(),
        n_matched: matches.len(),
        ate,
        rpe,
        max_diff_s: opts.max_diff_s,
        offset_s: opts.offset_s,
    })
}

/// Reads and evaluates two trajectory files (TUM, or 16/12-float matrix lines; detected). The
/// ground truth may contain `-inf` rows (ScanNet), which are skipped and counted; the estimate
/// must be complete.
pub fn eval_ate_files(
    gt_path: &Path,
    est_path: &Path,
    opts: &TrajectoryEvalOptions,
) -> Result<TrajectoryEvalReport, EvalError> {
    let read = |path: &Path, missing| {
        read_trajectory(path, &TrajectoryReadOptions { format: None, fps: opts.matrix_fps, missing })
    };
    let gt = read(gt_path, MissingPoses::Skip)?;
    let est = read(est_path, MissingPoses::Reject)?;
    let mut report = evaluate_trajectories(&gt.trajectory, &est.trajectory, opts).map_err(|e| match e {
        EvalError::BadTrajectory { what, msg } => {
            let file = if what == "estimate" { est_path } else { gt_path };
            EvalError::BadTrajectory { what: file.display().to_string(), msg }
        }
        other => other,
    })?;
    report.n_gt_missing = gt.missing_lines.len();
    Ok(report)
}

impl TrajectoryEvalReport {
    /// The flat summary with the contract keys.
    pub fn summary(&self) -> TrajectoryEvalSummary {
        TrajectoryEvalSummary {
            ate_rmse_m: self.ate.rmse_m,
            ate_mean_m: self.ate.mean_m,
            ate_median_m: self.ate.median_m,
            ate_std_m: self.ate.std_m,
            ate_min_m: self.ate.min_m,
            ate_max_m: self.ate.max_m,
            rpe_trans_m: self.rpe.trans_m.rmse,
            rpe_trans_mean_m: self.rpe.trans_m.mean,
            rpe_rot_deg: self.rpe.rot_deg.rmse,
            rpe_rot_mean_deg: self.rpe.rot_deg.mean,
            rpe_delta: self.rpe.delta.to_string(),
            rpe_pairs: self.rpe.n_pairs,
            n_matched: self.n_matched,
            n_gt: self.n_gt,
            n_est: self.n_est,
            scale: self.ate.scale,
        }
    }

    /// One JSON object with the contract keys (`ate_rmse_m`, `ate_mean_m`, `ate_median_m`,
    /// `ate_max_m`, `rpe_trans_m`, `rpe_rot_deg`, `n_matched`, and more).
    pub fn to_json(&self) -> serde_json::Value {
        // A struct of plain numbers and strings always serialises.
        serde_json::to_value(self.summary()).unwrap_or(serde_json::Value::Null)
    }

    /// A human-readable table.
    pub fn to_table(&self) -> String {
        let row = |name: &str, s: [f64; 6]| {
            format!("{name:<14}{:>11.6}{:>11.6}{:>11.6}{:>11.6}{:>11.6}{:>11.6}\n", s[0], s[1], s[2], s[3], s[4], s[5])
        };
        let a = &self.ate;
        let (t, r) = (&self.rpe.trans_m, &self.rpe.rot_deg);
        let mut out = format!(
            "{:<14}{:>11}{:>11}{:>11}{:>11}{:>11}{:>11}\n",
            "metric", "rmse", "mean", "median", "std", "min", "max"
        );
        out += &row("ATE (m)", [a.rmse_m, a.mean_m, a.median_m, a.std_m, a.min_m, a.max_m]);
        out += &row("RPE trans (m)", [t.rmse, t.mean, t.median, t.std, t.min, t.max]);
        out += &row("RPE rot (deg)", [r.rmse, r.mean, r.median, r.std, r.min, r.max]);
        let align =
            if a.scale == 1.0 { "rigid (no scale)".to_string() } else { format!("similarity, scale {:.6}", a.scale) };
        out += &format!(
            "matched {} of {} estimated poses to {} ground-truth poses (|dt| < {} s, offset {} s); alignment {}; RPE over {} pairs, delta {}\n",
            self.n_matched,
            self.n_est,
            self.n_gt,
            self.max_diff_s,
            self.offset_s,
            align,
            self.rpe.n_pairs,
            self.rpe.delta
        );
        if self.n_gt_missing > 0 {
            out += &format!("{} ground-truth poses were missing (-inf) and skipped\n", self.n_gt_missing);
        }
        out
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use s3slam_io::trajectory::write_tum;
    use s3slam_math::{So3, Tangent6, Vec3};

    fn gt_traj() -> Trajectory {
        let mut t = Trajectory::default();
        for k in 0..50 {
            let s = k as f64;
            t.push(
                10.0 + s / 30.0,
                Se3::exp(&Tangent6::new((0.1 * s).sin(), 0.02 * s, (0.05 * s).cos(), 0.01 * s, 0.2, -0.005 * s)),
            );
        }
        t
    }

    #[test]
    fn end_to_end_on_files_with_a_known_answer() {
        // Estimate = ground truth moved rigidly, sampled at slightly different times (within the
        // window), with pose 20 displaced by 0.5 m along x: ATE is the single-outlier case.
        let gt = gt_traj();
        let motion = Se3::exp(&Tangent6::new(1.0, 2.0, 3.0, 0.3, -0.2, 0.1));
        let mut est = Trajectory::default();
        for (k, p) in gt.poses.iter().enumerate() {
            let mut pose = motion * p.world_from_cam;
            if k == 20 {
                pose = Se3::new(So3::identity(), Vec3::new(0.5, 0.0, 0.0)) * pose;
            }
            est.push(p.timestamp + 0.004, pose);
        }
        let dir = std::env::temp_dir().join(format!("s3slam-eval-traj-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let (g, e) = (dir.join("gt.txt"), dir.join("est.txt"));
        write_tum(&g, &gt).unwrap();
        write_tum(&e, &est).unwrap();
        let r = eval_ate_files(&g, &e, &TrajectoryEvalOptions::default()).unwrap();
        assert_eq!((r.n_gt, r.n_est, r.n_matched), (50, 50, 50));
        assert_eq!(r.rpe.n_pairs, 49);
        // One outlier among n = 50 points displaced by d = 0.5: the best translation-only fit
        // (shift by d/n) leaves errors d(n−1)/n once and d/n n−1 times, RMSE = d·sqrt(n−1)/n =
        // 0.07. The rigid fit may also rotate, so it can only do better (this trajectory is not
        // symmetric; the exact symmetric case is in the ate module's tests).
        assert!(
            r.ate.rmse_m > 0.05 && r.ate.rmse_m <= 0.5 * (49.0f64 / 50.0).sqrt() / 50f64.sqrt() + 1e-12,
            "{}",
            r.ate.rmse_m
        );
        // RPE: only the two pairs touching pose 20 have error; each has |E_t| = 0.5 (rotated),
        // so RMSE = sqrt(2·0.25/49).
        assert!((r.rpe.trans_m.rmse - (0.5f64 / 49.0).sqrt()).abs() < 1e-9, "{}", r.rpe.trans_m.rmse);
        assert!(r.rpe.rot_deg.max < 1e-6);
        let json = r.to_json();
        for key in ["ate_rmse_m", "ate_mean_m", "ate_median_m", "ate_max_m", "rpe_trans_m", "rpe_rot_deg", "n_matched"]
        {
            assert!(json.get(key).is_some_and(|v| !v.is_null()), "missing {key}");
        }
        assert_eq!(json["n_matched"], 50);
        let table = r.to_table();
        assert!(table.contains("ATE (m)") && table.contains("matched 50 of 50"), "{table}");
        // Too far apart in time: a clear error, not a zero.
        let opts = TrajectoryEvalOptions { offset_s: 100.0, ..Default::default() };
        assert!(matches!(eval_ate_files(&g, &e, &opts), Err(EvalError::TooFewMatches { matched: 0, .. })));
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn replica_matrix_file_against_a_run_trajectory() {
        // traj.txt-style ground truth (16 floats, no clock) and a TUM estimate timed n / 30 s, as
        // a run on a Replica folder writes it: every pose associates with the default options.
        let gt = gt_traj();
        let dir = std::env::temp_dir().join(format!("s3slam-eval-replica-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let mut text = String::new();
        for p in &gt.poses {
            let m = p.world_from_cam.to_matrix4();
            let row: Vec<String> = (0..16).map(|k| m[(k / 4, k % 4)].to_string()).collect();
            text += &(row.join(" ") + "\n");
        }
        let (g, e) = (dir.join("traj.txt"), dir.join("trajectory.txt"));
        std::fs::write(&g, text).unwrap();
        let est = Trajectory::new(
            gt.poses
                .iter()
                .enumerate()
                .map(|(k, p)| s3slam_math::StampedPose { timestamp: k as f64 / 30.0, ..*p })
                .collect(),
        );
        write_tum(&e, &est).unwrap();
        let r = eval_ate_files(&g, &e, &TrajectoryEvalOptions::default()).unwrap();
        assert_eq!(r.n_matched, 50);
        assert!(r.ate.rmse_m < 1e-9 && r.rpe.trans_m.max < 1e-9);
        // Index timestamps for the matrix file associate only where k/30 is near an integer.
        let raw = TrajectoryEvalOptions { matrix_fps: None, ..Default::default() };
        assert!(eval_ate_files(&g, &e, &raw).map_or(true, |r| r.n_matched < 5));
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn bad_files_are_named() {
        let dir = std::env::temp_dir().join(format!("s3slam-eval-bad-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let g = dir.join("gt.txt");
        write_tum(&g, &gt_traj()).unwrap();
        let e = dir.join("est.txt");
        std::fs::write(&e, "1 0 0 0 0 0 0 1\n1 0 0 0 0 0 0 1\n").unwrap();
        let err = eval_ate_files(&g, &e, &TrajectoryEvalOptions::default()).unwrap_err();
        assert!(err.to_string().contains("est.txt") && err.to_string().contains("duplicate"), "{err}");
        std::fs::write(&e, "1 0 0 nan 0 0 0 1\n").unwrap();
        let err = eval_ate_files(&g, &e, &TrajectoryEvalOptions::default()).unwrap_err();
        assert!(err.to_string().contains("est.txt:1"), "{err}");
        std::fs::write(&e, "").unwrap();
        assert!(matches!(eval_ate_files(&g, &e, &TrajectoryEvalOptions::default()), Err(EvalError::Io(_))));
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
