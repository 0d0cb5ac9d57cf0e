//! The run report (docs/formats.md §Run folder): from a run folder's files alone — so it can be
//! regenerated for any saved run — it draws the trajectory (top-down and side, coloured by ATE
//! error), the ATE error and tracking loss over frames, the per-frame timings, and rendered vs
//! input colour and depth for a few keyframes, then writes `report.md` embedding them with a table
//! of every metric. [`compare::compare_runs`] sets two runs' metrics side by side.

pub mod axes;
pub mod compare;
pub mod error;
pub mod markdown;
pub mod metrics;
pub mod mosaic;
pub mod plots;
pub mod run_files;
pub mod source;

#[cfg(test)]
mod test_support;

pub use compare::{Comparison, MetricDiff, compare_runs};
pub use error::ReportError;
pub use mosaic::ViewMetrics;
pub use run_files::RunFiles;
pub use source::{RunSource, read_source, write_source};

use plots::{FrameSeries, TrajectoryPlot, TrajectoryView};
use s3slam_io::Dataset;
use s3slam_math::Se3;
use serde::Serialize;
use std::collections::HashSet;
use std::path::{Path, PathBuf};

/// The report's file names in the run folder.
pub mod files {
    /// Trajectory, top-down.
    pub const TRAJECTORY_TOP: &str = "trajectory_top.png";
    /// Trajectory, side view.
    pub const TRAJECTORY_SIDE: &str = "trajectory_side.png";
    /// ATE error and tracking loss over frames.
    pub const ERRORS: &str = "errors.png";
    /// Per-frame timings.
    pub const TIMINGS: &str = "timings.png";
    /// Rendered vs input keyframes.
    pub const MOSAIC: &str = "mosaic.png";
    /// The report.
    pub const REPORT_MD: &str = "report.md";
    /// The report's own numbers (for `s3slam compare`).
    pub const REPORT_JSON: &str = s3slam_slam::run_folder::files::REPORT_JSON;
}

/// What to put in the report.
#[derive(Clone, Copy)]
pub struct ReportOptions<'a> {
    /// Keyframes in the rendered-vs-input mosaic (0: no mosaic, no rendering).
    pub mosaic_keyframes: usize,
    /// The mosaic renders at the input size divided by the smallest integer that brings the width
    /// to at most this (rendering at full size takes seconds per view on two cores).
    pub mosaic_max_width_px: u32,
    /// The run's input frames; `None`: opened from the run's `source.json`, if any.
    pub dataset: Option<&'a dyn Dataset>,
}

impl Default for ReportOptions<'_> {
    fn default() -> Self {
        Self { mosaic_keyframes: 4, mosaic_max_width_px: 240, dataset: None }
    }
}

/// What [`write_report`] wrote and measured (also written as `report.json`).
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct ReportSummary {
    /// `report.md`.
    pub report_md: PathBuf,
    /// The PNGs written.
    pub images: Vec<PathBuf>,
    /// How the trajectory plots chose their axes.
    pub axes: String,
    /// The mosaic's keyframes and their image metrics.
    pub views: Vec<ViewMetrics>,
    /// Mean PSNR over the mosaic's keyframes with an input frame, dB.
    pub mean_psnr_db: Option<f64>,
    /// Mean depth L1 over the mosaic's keyframes with an input frame, metres.
    pub mean_depth_l1_m: Option<f64>,
    /// Things that were skipped, and why.
    pub notes: Vec<String>,
}

fn mean(v: impl Iterator<Item = f64>) -> Option<f64> {
    let (s, n) = v.fold((0.0, 0usize), |(s, n), x| (s + x, n + 1));
    (n > 0).then(|| s / n as f64)
}

/// The trajectory views' data: in the ground truth's frame (estimate aligned) when there is one.
fn trajectory_data(run: &RunFiles, ate: Option<&run_files::AteSeries>) -> (axes::ViewAxes, TrajectoryPlot) {
    let kf: HashSet<usize> = run.keyframe_frames.iter().copied().collect();
    let keyframe_rows = (0..run.trajectory.len()).filter(|&r| kf.contains(&run.frame_of_row(r))).collect();
    let est_poses: Vec<Se3> = run.trajectory.poses.iter().map(|p| p.world_from_cam).collect();
    match (ate, &run.gt) {
        (Some(a), Some(gt)) => {
            let gt_poses: Vec<Se3> = gt.poses.iter().map(|p| p.world_from_cam).collect();
            let mut est_error_m = vec![None; est_poses.len()];
            for (&r, &e) in a.est_rows.iter().zip(&a.errors_m) {
                est_error_m[r] = Some(e);
            }
            let plot = TrajectoryPlot {
                gt: gt_poses.iter().map(|p| p.translation).collect(),
                est: est_poses.iter().map(|p| a.gt_from_est.transform_point(&p.translation)).collect(),
                est_error_m,
                keyframe_rows,
            };
            (axes::choose_axes(&gt_poses), plot)
        }
        _ => {
            let plot = TrajectoryPlot {
                gt: Vec::new(),
                est: est_poses.iter().map(|p| p.translation).collect(),
                est_error_m: vec![None; est_poses.len()],
                keyframe_rows,
            };
            (axes::choose_axes(&est_poses), plot)
        }
    }
}

/// Writes the plots, the mosaic, `report.json` and `report.md` into `run_dir`, from its files.
/// Missing optional inputs (ground truth, per-frame times, input frames, the field) leave a note
/// in the report instead of failing it.
pub fn write_report(run_dir: &Path, opts: &ReportOptions<'_>) -> Result<ReportSummary, ReportError> {
    let run = RunFiles::load(run_dir)?;
    let mut notes = Vec::new();
    let ate = match run.ate_series() {
        Ok(a) => a,
        Err(e) => {
            notes.push(format!("per-frame ATE not computed: {e}"));
            None
        }
    };
    if run.gt.is_none() {
        notes.push("no gt_trajectory.txt: trajectory plots show the estimate alone".into());
    }
    let (view_axes, traj) = trajectory_data(&run, ate.as_ref());
    let mut images = Vec::new();
    for (file, view) in
        [(files::TRAJECTORY_TOP, TrajectoryView::TopDown), (files::TRAJECTORY_SIDE, TrajectoryView::Side)]
    {
        let path = run_dir.join(file);
        plots::plot_trajectory(&path, &traj, &view_axes, view)?;
        images.push(path);
    }

    let series = FrameSeries {
        ate_error_m: ate
            .as_ref()
            .map(|a| a.est_rows.iter().zip(&a.errors_m).map(|(&r, &e)| (run.frame_of_row(r), e)).collect())
            .unwrap_or_default(),
        ate_rmse_m: ate.as_ref().map(|a| a.rmse_m),
        loss: run.metrics.records.tracking.iter().map(|l| (l.frame, l.initial_loss, l.best_loss)).collect(),
        flagged: run.flagged.clone(),
        keyframes: run.keyframe_frames.clone(),
        times: run
            .metrics
            .records
            .frame_times
            .iter()
            .filter(|f| [f.time_s, f.tracking_s, f.mapping_s].iter().all(|t| t.is_finite()))
            .map(|f| (f.frame, f.time_s, f.tracking_s, f.mapping_s, f.keyframe))
            .collect(),
    };
    if run.metrics.records.frame_times.is_empty() {
        notes.push("metrics.json has no frame_times (a run older than the report): no per-frame timings".into());
    }
    for (file, draw) in [
        (files::ERRORS, plots::plot_errors as fn(&Path, &FrameSeries) -> plots::DrawOutcome),
        (files::TIMINGS, plots::plot_timings),
    ] {
        let path = run_dir.join(file);
        draw(&path, &series)?;
        images.push(path);
    }

    let (views, mosaic) = if opts.mosaic_keyframes == 0 {
        (Vec::new(), None)
    } else {
        match mosaic_views(run_dir, &run, opts, &mut notes) {
            Ok(v) => {
                images.push(run_dir.join(files::MOSAIC));
                (v, Some(files::MOSAIC))
            }
            Err(e) => {
                notes.push(format!("no rendered-vs-input mosaic: {e}"));
                (Vec::new(), None)
            }
        }
    };
    for n in &notes {
        tracing::warn!("report: {n}");
    }

    let extras: Vec<(String, serde_json::Value)> = compare::EXTRA_RESULTS
        .iter()
        .filter(|(f, _)| *f != files::REPORT_JSON)
        .filter_map(|(f, _)| {
            let path = run_dir.join(f);
            path.exists().then(|| run_files::read_json_object(&path).map(|v| (f.to_string(), v)))
        })
        .collect::<Result<_, _>>()?;
    let md_path = run_dir.join(files::REPORT_MD);
    let summary = ReportSummary {
        report_md: md_path.clone(),
        images,
        axes: view_axes.how.clone(),
        mean_psnr_db: mean(views.iter().filter_map(|v| v.psnr_db)),
        mean_depth_l1_m: mean(views.iter().filter_map(|v| v.depth_l1_m)),
        views,
        notes,
    };
    let run_dir_text = run_dir.display().to_string();
    let md = markdown::render_markdown(&markdown::MarkdownInput {
        run_dir: &run_dir_text,
        metrics: &run.metrics_json,
        extras: &extras,
        axes_how: &summary.axes,
        has_gt: !traj.gt.is_empty(),
        mosaic,
        views: &summary.views,
        notes: &summary.notes,
    });
    std::fs::write(&md_path, md).map_err(|e| ReportError::os(&md_path, e))?;
    let json_path = run_dir.join(files::REPORT_JSON);
    let json = serde_json::to_string_pretty(&summary).map_err(|e| ReportError::bad(&json_path, e.to_string()))?;
    std::fs::write(&json_path, json + "\n").map_err(|e| ReportError::os(&json_path, e))?;
    Ok(summary)
}

/// Loads the saved field and the input frames, and draws the mosaic.
fn mosaic_views(
    run_dir: &Path,
    run: &RunFiles,
    opts: &ReportOptions<'_>,
    notes: &mut Vec<String>,
) -> Result<Vec<ViewMetrics>, ReportError> {
    let saved =
        s3slam_slam::SavedRun::load(run_dir, None).map_err(|e| ReportError::stage("loading the saved run", e))?;
    let opened;
    let dataset: Option<&dyn Dataset> = match opts.dataset {
        Some(d) => Some(d),
        None => match read_source(run_dir).and_then(|s| s.map(|s| s.open()).transpose()) {
            Ok(Some(d)) => {
                opened = d;
                Some(opened.as_ref())
            }
            Ok(None) => None,
            Err(e) => {
                notes.push(format!("input frames not available ({e}): render-only mosaic"));
                None
            }
        },
    };
    let (views, mosaic_notes) = mosaic::write_mosaic(
        &run_dir.join(files::MOSAIC),
        &saved,
        &run.keyframe_frames,
        dataset,
        opts.mosaic_keyframes,
        opts.mosaic_max_width_px,
    )?;
    // A render-only note is redundant when the reason was already noted.
    if !(dataset.is_none() && notes.iter().any(|n| n.contains("render-only"))) {
        notes.extend(mosaic_notes);
    }
    Ok(views)
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use crate::test_support::{tmp_dir, write_tum};
    use s3slam_math::{So3, Vec3};

    /// A circle of radius 1 m at height 1.5 m in a z-up world, cameras level (looking along the
    /// tangent), and an estimate whose error grows linearly from 0 to 10 cm outwards.
    fn circle(n: usize, radial_error_m: impl Fn(usize) -> f64) -> Vec<Se3> {
        (0..n)
            .map(|i| {
                let a = std::f64::consts::TAU * i as f64 / n as f64;
                let r = 1.0 + radial_error_m(i);
                let forward = Vec3::new(-a.sin(), a.cos(), 0.0);
                let down = Vec3::new(0.0, 0.0, -1.0);
                let right = down.cross(&forward);
                let m = s3slam_math::Mat3::from_columns(&[right, down, forward]);
                Se3::new(So3::from_matrix(&m).unwrap(), Vec3::new(r * a.cos(), r * a.sin(), 1.5))
            })
            .collect()
    }

    fn decode(path: &Path) -> image::RgbImage {
        image::open(path).unwrap_or_else(|e| panic!("{}: {e}", path.display())).to_rgb8()
    }

    #[test]
    fn report_from_hand_made_files() {
        let dir = tmp_dir("hand_made");
        let n = 40;
        write_tum(&dir.join("gt_trajectory.txt"), &circle(n, |_| 0.0));
        write_tum(&dir.join("trajectory.txt"), &circle(n, |i| 0.1 * i as f64 / (n - 1) as f64));
        let frame_times: Vec<serde_json::Value> = (0..n)
            .map(|i| {
                let t = if i == 0 { 20.0 } else { 0.5 + 0.01 * i as f64 };
                serde_json::json!({"frame": i, "time_s": t, "tracking_s": 0.2, "mapping_s": t - 0.3, "keyframe": i % 10 == 0})
            })
            .collect();
        let tracking: Vec<serde_json::Value> = (1..n)
            .map(|i| serde_json::json!({"frame": i, "initial_loss": 0.02 + 0.001 * i as f64, "best_loss": 0.01}))
            .collect();
        let metrics = serde_json::json!({"dataset": "hand-made circle", "frames": n, "keyframes": 4,
            "ate_rmse_m": 0.05, "timings": {"total_s": 40.0}, "frame_times": frame_times, "tracking": tracking,
            "flagged": [{"frame": 7, "flags": []}], "scene_box_min": [-2.0, -2.0, 0.0]});
        std::fs::write(dir.join("metrics.json"), metrics.to_string()).unwrap();
        let kf: String = (0..n).step_by(10).map(|i| format!("{i} {} 0 0 0 0 0 0 1\n", 0.1 * i as f64)).collect();
        std::fs::write(dir.join("keyframes.txt"), kf).unwrap();

        let summary = write_report(&dir, &ReportOptions::default()).unwrap();
        // No config.toml / field: plots only, and the report says why.
        assert_eq!(summary.images.len(), 4);
        assert!(summary.notes.iter().any(|n| n.contains("no rendered-vs-input mosaic")), "{:?}", summary.notes);
        assert!(summary.axes.contains("z is up"), "{}", summary.axes);
        let top = decode(&dir.join(files::TRAJECTORY_TOP));
        assert_eq!(top.dimensions(), (1000, 820));
        // The largest error (10 cm, the colour bar's top) is drawn: yellow pixels of viridis(1).
        let yellowish = top
            .enumerate_pixels()
            .filter(|(x, _, p)| *x < 1000 - plots::COLORBAR_W && p[0] > 200 && p[1] > 200 && p[2] < 90)
            .count();
        assert!(yellowish > 30, "{yellowish} yellow pixels left of the colour bar");
        for f in [files::TRAJECTORY_SIDE, files::ERRORS, files::TIMINGS] {
            let img = decode(&dir.join(f));
            let non_white = img.pixels().filter(|p| p.0 != [255, 255, 255]).count();
            assert!(non_white > 5000, "{f}: {non_white} drawn pixels");
        }
        let md = std::fs::read_to_string(&summary.report_md).unwrap();
        for name in
            ["dataset", "frames", "keyframes", "ate_rmse_m", "timings.total_s", "frame_times", "tracking", "flagged"]
        {
            assert!(md.contains(&format!("`{name}`")), "report.md lacks {name}");
        }
        for f in [files::TRAJECTORY_TOP, files::TRAJECTORY_SIDE, files::ERRORS, files::TIMINGS] {
            assert!(md.contains(&format!("({f})")), "report.md does not embed {f}");
        }
        let rj = run_files::read_json_object(&dir.join(files::REPORT_JSON)).unwrap();
        assert!(rj["notes"].as_array().is_some_and(|a| !a.is_empty()));
    }

    #[test]
    fn run_without_ground_truth_or_frame_times_still_reports() {
        let dir = tmp_dir("no_gt");
        write_tum(&dir.join("trajectory.txt"), &circle(10, |_| 0.0));
        std::fs::write(dir.join("metrics.json"), r#"{"frames": 10, "ate_rmse_m": null}"#).unwrap();
        let summary = write_report(&dir, &ReportOptions { mosaic_keyframes: 0, ..ReportOptions::default() }).unwrap();
        assert_eq!(summary.images.len(), 4);
        assert!(summary.notes.iter().any(|n| n.contains("no gt_trajectory.txt")));
        assert!(summary.notes.iter().any(|n| n.contains("no frame_times")));
        let md = std::fs::read_to_string(&summary.report_md).unwrap();
        assert!(md.contains("no ATE (no ground truth)"));
    }
}
