//! The run report and `s3slam compare` through the binary: a tiny demo run
//! must leave decodable, non-empty PNGs and a `report.md` naming every metric; `s3slam report`
//! regenerates it from the folder alone; `s3slam compare` gives hand-computed differences.

#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use common::{TINY_SETS, bin, output, tmp_dir};
use std::path::Path;
use std::process::{Command, Output};

fn run(cmd: &mut Command) -> Output {
    let out = output(cmd);
    assert!(out.status.success(), "stderr: {}", String::from_utf8_lossy(&out.stderr));
    out
}

/// Every leaf name of a JSON object, nested keys joined by dots (lists are leaves).
fn leaf_names(v: &serde_json::Value, prefix: &str, out: &mut Vec<String>) {
    for (k, v) in v.as_object().unwrap() {
        let name = if prefix.is_empty() { k.clone() } else { format!("{prefix}.{k}") };
        if v.is_object() {
            leaf_names(v, &name, out);
        } else {
            out.push(name);
        }
    }
}

fn read_json(path: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

const PNGS: [&str; 5] = ["trajectory_top.png", "trajectory_side.png", "errors.png", "timings.png", "mosaic.png"];

fn assert_pngs(dir: &Path) {
    for f in PNGS {
        let img = image::open(dir.join(f)).unwrap_or_else(|e| panic!("{f}: {e}")).to_rgb8();
        assert!(img.width() >= 100 && img.height() >= 100, "{f}: {}x{}", img.width(), img.height());
        // Something is drawn: plenty of pixels that are not the white background.
        let drawn = img.pixels().filter(|p| p.0 != [255, 255, 255]).count();
        assert!(drawn > img.pixels().len() / 50, "{f}: only {drawn} drawn pixels");
    }
}

#[test]
fn demo_writes_a_report_that_names_every_metric_and_report_regenerates_it() {
    let dir = tmp_dir("demo");
    let out = run(bin()
        .args(["demo", "--no-progress", "--frames", "4", "--depth-views", "2", "--out"])
        .arg(&dir)
        .args(TINY_SETS));
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(stdout.contains("report.md"), "stdout: {stdout}");
    assert_pngs(&dir);
    let md = std::fs::read_to_string(dir.join("report.md")).unwrap();
    for (file, required) in [("metrics.json", true), ("demo_eval.json", true)] {
        let mut names = Vec::new();
        leaf_names(&read_json(&dir.join(file)), "", &mut names);
        assert!(!required || names.len() > 5, "{file}: {names:?}");
        for n in names {
            assert!(md.contains(&format!("`{n}`")), "report.md does not name {file}'s {n}");
        }
    }
    for f in PNGS {
        assert!(md.contains(&format!("]({f})")), "report.md does not embed {f}");
    }
    // The per-frame records the timing plot draws: one per trajectory row.
    let metrics = read_json(&dir.join("metrics.json"));
    assert_eq!(metrics["frame_times"].as_array().map(Vec::len), Some(4));
    // The input frames were found (source.json): the mosaic has PSNR numbers.
    let report = read_json(&dir.join("report.json"));
    assert!(report["mean_psnr_db"].as_f64().is_some_and(|p| p > 5.0), "{report}");

    // Regenerated from the folder alone, with the frames reopened from source.json.
    for f in PNGS.iter().chain(&["report.md"]) {
        std::fs::remove_file(dir.join(f)).unwrap();
    }
    run(bin().args(["report", "--keyframes", "2"]).arg(&dir));
    assert_pngs(&dir);
    assert!(read_json(&dir.join("report.json"))["views"].as_array().is_some_and(|v| !v.is_empty()));

    // Without source.json the mosaic is render-only, with a note, not an error.
    std::fs::remove_file(dir.join("source.json")).unwrap();
    let out = run(bin().args(["report", "--keyframes", "1"]).arg(&dir));
    assert!(String::from_utf8_lossy(&out.stdout).contains("render-only"));
    assert!(read_json(&dir.join("report.json"))["mean_psnr_db"].is_null());

    // A run compared with itself differs by zero everywhere.
    let out = run(bin().args(["compare", "--json"]).arg(&dir).arg(&dir));
    let c: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let metrics = c["metrics"].as_array().unwrap();
    assert!(metrics.iter().any(|m| m["name"] == "demo_eval.mesh.acc_cm"));
    assert!(metrics.iter().all(|m| m["diff"].is_null() || m["diff"] == 0.0), "{c}");
}

/// A: ATE 2 cm, 100 frames, 2 s per frame. B: ATE 1.5 cm, 100 frames, 3 s per frame.
/// B − A: −0.005 m (−25 %), 0, +1 s (+50 %).
#[test]
fn compare_prints_hand_computed_differences() {
    let a = tmp_dir("cmp_a");
    let b = tmp_dir("cmp_b");
    std::fs::write(
        a.join("metrics.json"),
        r#"{"dataset": "A", "ate_rmse_m": 0.02, "frames": 100, "time_per_frame_s": 2.0}"#,
    )
    .unwrap();
    std::fs::write(
        b.join("metrics.json"),
        r#"{"dataset": "B", "ate_rmse_m": 0.015, "frames": 100, "time_per_frame_s": 3.0}"#,
    )
    .unwrap();
    let out = run(bin().arg("compare").arg(&a).arg(&b));
    let table = String::from_utf8_lossy(&out.stdout);
    let row = |name: &str| table.lines().find(|l| l.starts_with(name)).unwrap_or_else(|| panic!("{name}: {table}"));
    let ate: Vec<&str> = row("ate_rmse_m").split_whitespace().collect();
    assert_eq!(ate, ["ate_rmse_m", "0.02000", "0.01500", "-0.005000", "-25.0", "%"], "{table}");
    let t: Vec<&str> = row("time_per_frame_s").split_whitespace().collect();
    assert_eq!(t, ["time_per_frame_s", "2", "3", "+1", "+50.0", "%"], "{table}");
    let out = run(bin().args(["compare", "--json"]).arg(&a).arg(&b));
    let c: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let frames = c["metrics"].as_array().unwrap().iter().find(|m| m["name"] == "frames").unwrap();
    assert_eq!(
        (frames["a"].as_f64(), frames["diff"].as_f64(), frames["rel"].as_f64()),
        (Some(100.0), Some(0.0), Some(0.0))
    );

    let out = bin().arg("compare").arg(&a).arg("/definitely/not/here").output().unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("/definitely/not/here/metrics.json"));
}
