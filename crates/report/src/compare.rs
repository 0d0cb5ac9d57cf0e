//! `s3slam compare RUN_A RUN_B`: every numeric metric of two run folders side by
//! side — `metrics.json`, plus `demo_eval.json`, `mesh_eval.json` (a saved `s3slam eval mesh
//! --json`) and `report.json` (the mosaic's PSNR and depth L1) when present — with B − A and the
//! relative change (B − A)/|A|.

use crate::ReportError;
use crate::metrics::{NumericMetrics, fmt_num, numeric};
use crate::run_files::{read_json_object, read_metrics};
use s3slam_slam::RunFolder;
use s3slam_slam::run_folder::files;
use serde::Serialize;
use serde_json::Value;
use std::path::{Path, PathBuf};

/// Optional JSON results of a run folder, with the prefix their metrics get.
pub const EXTRA_RESULTS: [(&str, &str); 3] =
    [(files::DEMO_EVAL, "demo_eval."), (files::MESH_EVAL, "mesh_eval."), (files::REPORT_JSON, "report.")];

/// One metric of both runs.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct MetricDiff {
    /// Dotted name (prefixed by its file unless it comes from `metrics.json`).
    pub name: String,
    /// Value in run A (`None`: absent or null).
    pub a: Option<f64>,
    /// Value in run B.
    pub b: Option<f64>,
    /// B − A when both exist.
    pub diff: Option<f64>,
    /// (B − A)/|A| when both exist and A ≠ 0.
    pub rel: Option<f64>,
}

impl MetricDiff {
    /// The difference of two values.
    pub fn new(name: String, a: Option<f64>, b: Option<f64>) -> Self {
        let diff = a.zip(b).map(|(a, b)| b - a);
        let rel = a.zip(diff).filter(|(a, _)| *a != 0.0).map(|(a, d)| d / a.abs());
        Self { name, a, b, diff, rel }
    }
}

/// Two runs compared.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Comparison {
    /// Run folder A.
    pub run_a: PathBuf,
    /// Run folder B.
    pub run_b: PathBuf,
    /// `dataset` of A's metrics.json.
    pub dataset_a: Option<String>,
    /// `dataset` of B's metrics.json.
    pub dataset_b: Option<String>,
    /// Every numeric metric either run has, in A's order, then B's extras.
    pub metrics: Vec<MetricDiff>,
}

/// The numeric metrics of one run folder (metrics.json required).
pub fn run_metrics(dir: &Path) -> Result<(Option<String>, NumericMetrics), ReportError> {
    let folder = RunFolder::open(dir);
    let metrics = read_metrics(&folder)?;
    let m = serde_json::to_value(&metrics).map_err(|e| ReportError::bad(folder.path(files::METRICS), e.to_string()))?;
    let dataset = Some(metrics.dataset).filter(|d| !d.is_empty());
    let mut out = numeric(&m, "");
    for (file, prefix) in EXTRA_RESULTS {
        let path = folder.path(file);
        if path.exists() {
            out.extend(numeric(&read_json_object(&path)?, prefix));
        }
    }
    Ok((dataset, out))
}

/// Compares two run folders.
pub fn compare_runs(run_a: &Path, run_b: &Path) -> Result<Comparison, ReportError> {
    let (dataset_a, a) = run_metrics(run_a)?;
    let (dataset_b, b) = run_metrics(run_b)?;
    let lookup =
        |list: &[(String, Option<f64>)], name: &str| list.iter().find(|(n, _)| n == name).and_then(|(_, v)| *v);
    let mut metrics: Vec<MetricDiff> =
        a.iter().map(|(name, va)| MetricDiff::new(name.clone(), *va, lookup(&b, name))).collect();
    for (name, vb) in &b {
        if !a.iter().any(|(n, _)| n == name) {
            metrics.push(MetricDiff::new(name.clone(), None, *vb));
        }
    }
    Ok(Comparison { run_a: run_a.to_path_buf(), run_b: run_b.to_path_buf(), dataset_a, dataset_b, metrics })
}

impl Comparison {
    /// A plain-text table: metric, A, B, B − A, relative change.
    pub fn to_table(&self) -> String {
        let opt = |v: Option<f64>| v.map_or("—".to_string(), fmt_num);
        let rows: Vec<[String; 5]> = self
            .metrics
            .iter()
            .map(|m| {
                let rel = m.rel.map_or(String::new(), |r| format!("{:+.1} %", 100.0 * r));
                let diff =
                    m.diff.map_or(String::new(), |d| if d > 0.0 { format!("+{}", fmt_num(d)) } else { fmt_num(d) });
                [m.name.clone(), opt(m.a), opt(m.b), diff, rel]
            })
            .collect();
        let header = ["metric".to_string(), "A".into(), "B".into(), "B − A".into(), "rel.".into()];
        let width: Vec<usize> =
            (0..5).map(|c| rows.iter().chain([&header]).map(|r| r[c].chars().count()).max().unwrap_or(0)).collect();
        let line = |r: &[String; 5]| {
            let mut s = format!("{:<w$}", r[0], w = width[0]);
            for c in 1..5 {
                s.push_str(&format!("  {:>w$}", r[c], w = width[c]));
            }
            s.trim_end().to_string() + "\n"
        };
        let name = |d: &Option<String>| d.clone().unwrap_or_else(|| "?".into());
        let mut out = format!(
            "A: {} ({})\nB: {} ({})\n\n",
            self.run_a.display(),
            name(&self.dataset_a),
            self.run_b.display(),
            name(&self.dataset_b)
        );
        out.push_str(&line(&header));
        for r in &rows {
            out.push_str(&line(r));
        }
        out
    }

    /// One JSON object: `{run_a, run_b, dataset_a, dataset_b, metrics: [{name, a, b, diff, rel}]}`.
    pub fn to_json(&self) -> Value {
        serde_json::to_value(self).unwrap_or(Value::Null)
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use crate::test_support::tmp_dir;

    /// Two hand-written runs: A has ATE 2 cm, 10 frames, 4 records; B has ATE 3 cm, 10 frames,
    /// 5 records, no `peak_rss_bytes` but a demo_eval.json.
    #[test]
    fn compare_by_hand() {
        let a = tmp_dir("cmp_a");
        let b = tmp_dir("cmp_b");
        let rec = |n: usize| {
            (0..n).map(|i| serde_json::json!({"frame": i, "initial_loss": 1.0, "best_loss": 0.5})).collect::<Vec<_>>()
        };
        let ma = serde_json::json!({"dataset": "da", "ate_rmse_m": 0.02, "frames": 10, "peak_rss_bytes": 100,
            "timings": {"total_s": 4.0}, "tracking": rec(4), "gt_poses": false});
        let mb = serde_json::json!({"dataset": "db", "ate_rmse_m": 0.03, "frames": 10, "timings": {"total_s": 3.0},
            "tracking": rec(5), "gt_poses": true});
        std::fs::write(a.join("metrics.json"), ma.to_string()).unwrap();
        std::fs::write(b.join("metrics.json"), mb.to_string()).unwrap();
        std::fs::write(b.join("demo_eval.json"), r#"{"mesh": {"acc_cm": 1.5}, "gt_mesh": "x.ply"}"#).unwrap();
        let c = compare_runs(&a, &b).unwrap();
        assert_eq!(c.dataset_a.as_deref(), Some("da"));
        let get = |n: &str| c.metrics.iter().find(|m| m.name == n).unwrap_or_else(|| panic!("{n} missing"));
        let ate = get("ate_rmse_m");
        assert_eq!((ate.a, ate.b), (Some(0.02), Some(0.03)));
        assert!((ate.diff.unwrap() - 0.01).abs() < 1e-15);
        assert!((ate.rel.unwrap() - 0.5).abs() < 1e-12);
        let frames = get("frames");
        assert_eq!((frames.diff, frames.rel), (Some(0.0), Some(0.0)));
        let t = get("timings.total_s");
        assert_eq!((t.diff, t.rel), (Some(-1.0), Some(-0.25)));
        assert_eq!(get("tracking.len").diff, Some(1.0));
        let rss = get("peak_rss_bytes");
        assert_eq!((rss.a, rss.b, rss.diff), (Some(100.0), None, None));
        let acc = get("demo_eval.mesh.acc_cm");
        assert_eq!((acc.a, acc.b), (None, Some(1.5)));
        // Booleans and strings are not metrics.
        assert!(c.metrics.iter().all(|m| m.name != "gt_poses" && m.name != "dataset"));
        // Keys neither run wrote read as their defaults (a typed schema), once each.
        let keyframes = get("keyframes");
        assert_eq!((keyframes.a, keyframes.b), (Some(0.0), Some(0.0)));
        let mut names: Vec<&str> = c.metrics.iter().map(|m| m.name.as_str()).collect();
        names.sort_unstable();
        assert!(names.windows(2).all(|w| w[0] != w[1]), "{names:?}");

        let table = c.to_table();
        assert!(table.contains("ate_rmse_m") && table.contains("+50.0 %") && table.contains("-25.0 %"), "{table}");
        let j = c.to_json();
        assert!(j["metrics"].as_array().unwrap().iter().any(|m| m["name"] == "ate_rmse_m" && m["b"] == 0.03));
        assert!(j["metrics"].as_array().unwrap().iter().any(|m| m["name"] == "peak_rss_bytes" && m["b"].is_null()));
    }

    #[test]
    fn zero_baseline_has_no_relative_change() {
        let m = MetricDiff::new("x".into(), Some(0.0), Some(2.0));
        assert_eq!((m.diff, m.rel), (Some(2.0), None));
        let m = MetricDiff::new("x".into(), Some(-4.0), Some(-2.0));
        assert_eq!(m.rel, Some(0.5));
    }
}
