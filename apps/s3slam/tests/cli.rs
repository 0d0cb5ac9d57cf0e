//! End-to-end tests of the `s3slam` binary: the JSON contracts of `eval ate` and `eval mesh`, clear
//! errors on bad input, and a tiny demo run that must produce a complete run folder. They do not
//! check numerical quality (the library crates' tests do); they check the product's surface.

#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use common::{TINY_SETS, bin, output, tmp_dir};
use std::path::Path;
use std::process::{Command, Output};

fn run(cmd: &mut Command) -> Output {
    output(cmd)
}

fn write(path: &Path, text: &str) {
    std::fs::write(path, text).unwrap();
}

/// Ground truth: 5 poses along x, 1 m apart, identity rotation. Estimate: the same, with frame 2
/// displaced by 0.5 m along y. Horn alignment then shifts everything by 0.1 m along y
/// (the mean), so the errors are 0.1, 0.1, 0.4, 0.1, 0.1 m: RMSE = sqrt((4·0.01 + 0.16)/5) = 0.2 m.
#[test]
fn eval_ate_json_has_the_contract_keys_and_hand_computed_rmse() {
    let dir = tmp_dir("ate");
    let gt: String = (0..5).map(|i| format!("{i}.0 {i}.0 0 0 0 0 0 1\n")).collect();
    let est: String = (0..5).map(|i| format!("{i}.0 {i}.0 {} 0 0 0 0 1\n", if i == 2 { 0.5 } else { 0.0 })).collect();
    write(&dir.join("gt.txt"), &gt);
    write(&dir.join("est.txt"), &est);
    let out = run(bin()
        .args(["eval", "ate", "--json", "--gt"])
        .arg(dir.join("gt.txt"))
        .arg("--est")
        .arg(dir.join("est.txt")));
    assert!(out.status.success(), "stderr: {}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).expect("eval ate --json prints one JSON object");
    for key in ["ate_rmse_m", "ate_mean_m", "ate_median_m", "ate_max_m", "rpe_trans_m", "rpe_rot_deg", "n_matched"] {
        assert!(v.get(key).is_some(), "missing key {key} in {v}");
    }
    assert_eq!(v["n_matched"], 5);
    let rmse = v["ate_rmse_m"].as_f64().unwrap();
    assert!((rmse - 0.2).abs() < 1e-9, "ATE RMSE {rmse}");
    assert!((v["ate_max_m"].as_f64().unwrap() - 0.4).abs() < 1e-9);
    assert!((v["ate_median_m"].as_f64().unwrap() - 0.1).abs() < 1e-9);
}

#[test]
fn bad_input_names_the_file() {
    let dir = tmp_dir("bad");
    write(&dir.join("gt.txt"), "0 0 0 0 0 0 0 1\n1 nan 0 0 0 0 0 1\n");
    let out = run(bin().args(["eval", "ate", "--gt"]).arg(dir.join("gt.txt")).arg("--est").arg(dir.join("gt.txt")));
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("gt.txt") && err.contains(":2"), "stderr: {err}");

    let out = run(bin().args(["run", "/definitely/not/here"]));
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("/definitely/not/here"));

    let out = run(bin().args(["run", "."]).args(["--set", "tracking.no_such_key=1"]));
    assert!(!out.status.success());

    let out = run(bin().args(["run", "/definitely/not/here", "--tum-camera", "fr9"]));
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("--tum-camera") && err.contains("fr1"), "stderr: {err}");
}

#[test]
fn eval_mesh_json_has_the_contract_keys() {
    let dir = tmp_dir("mesh");
    // A unit square in z = 0 and the same square lifted by 3 cm: Acc = Comp = 3 cm.
    let square = |z: f32| {
        format!(
            "ply\nformat ascii 1.0\nelement vertex 4\nproperty float x\nproperty float y\nproperty float z\nelement face 2\nproperty list uchar int vertex_indices\nend_header\n0 0 {z}\n1 0 {z}\n1 1 {z}\n0 1 {z}\n3 0 1 2\n3 0 2 3\n"
        )
    };
    write(&dir.join("a.ply"), &square(0.0));
    write(&dir.join("b.ply"), &square(0.03));
    let out = run(bin()
        .args(["eval", "mesh", "--json", "--samples", "20000", "--depth-views", "0", "--gt"])
        .arg(dir.join("a.ply"))
        .arg("--rec")
        .arg(dir.join("b.ply")));
    assert!(out.status.success(), "stderr: {}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    for key in ["acc_cm", "comp_cm", "comp_ratio_pct", "fscore_1cm", "fscore_5cm", "culling", "n_samples"] {
        assert!(v.get(key).is_some(), "missing key {key} in {v}");
    }
    assert_eq!(v["culling"], "none");
    // Point-to-point between independent samples adds the sampling floor (about 0.4 cm here).
    let acc = v["acc_cm"].as_f64().unwrap();
    assert!((3.0..3.6).contains(&acc), "acc {acc}");
}

#[test]
fn tiny_demo_writes_a_complete_run_folder() {
    let dir = tmp_dir("demo");
    let out = run(bin()
        .args(["demo", "--no-progress", "--frames", "3", "--depth-views", "2", "--out"])
        .arg(&dir)
        .args(TINY_SETS));
    assert!(out.status.success(), "stderr: {}", String::from_utf8_lossy(&out.stderr));
    for file in [
        "config.toml",
        "trajectory.txt",
        "gt_trajectory.txt",
        "keyframes.txt",
        "mesh.ply",
        "field.safetensors",
        "metrics.json",
        "log.txt",
        "demo_eval.json",
        "run_info.json",
        "surface_voxels.safetensors",
    ] {
        let p = dir.join(file);
        assert!(p.exists(), "missing {}", p.display());
    }
    let metrics: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("metrics.json")).unwrap()).unwrap();
    for key in ["frames", "keyframes", "param_bytes", "peak_rss_bytes", "time_per_frame_s", "ate_rmse_m"] {
        assert!(metrics.get(key).is_some(), "metrics.json lacks {key}");
    }
    assert_eq!(metrics["frames"], 3);
    let traj = std::fs::read_to_string(dir.join("trajectory.txt")).unwrap();
    assert_eq!(traj.lines().filter(|l| !l.starts_with('#') && !l.trim().is_empty()).count(), 3);

    // The run folder alone is enough to evaluate the trajectory.
    let out = run(bin()
        .args(["eval", "ate", "--json", "--gt"])
        .arg(dir.join("gt_trajectory.txt"))
        .arg("--est")
        .arg(dir.join("trajectory.txt")));
    assert!(out.status.success(), "stderr: {}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["n_matched"], 3);
    assert!((v["ate_rmse_m"].as_f64().unwrap() - metrics["ate_rmse_m"].as_f64().unwrap()).abs() < 1e-6);

    // The saved run can be re-meshed at another resolution and rendered at its poses.
    let ckpt = dir.join("field.safetensors");
    let coarse = dir.join("coarse.ply");
    let out = run(bin().args(["mesh", "--voxel", "0.2", "--checkpoint"]).arg(&ckpt).arg("--out").arg(&coarse));
    assert!(out.status.success(), "stderr: {}", String::from_utf8_lossy(&out.stderr));
    assert!(std::fs::metadata(&coarse).unwrap().len() > 100);
    // Meshing only near measured surfaces reads the saved surface voxels; without them it says so.
    let measured = dir.join("measured.ply");
    let out = run(bin()
        .args(["mesh", "--voxel", "0.2", "--measured-surfaces-only", "--checkpoint"])
        .arg(&ckpt)
        .arg("--out")
        .arg(&measured));
    assert!(out.status.success(), "stderr: {}", String::from_utf8_lossy(&out.stderr));
    assert!(std::fs::metadata(&measured).unwrap().len() > 100);
    std::fs::remove_file(dir.join("surface_voxels.safetensors")).unwrap();
    let out =
        run(bin().args(["mesh", "--measured-surfaces-only", "--checkpoint"]).arg(&ckpt).arg("--out").arg(&measured));
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && stderr.contains("surface_voxels.safetensors"), "stderr: {stderr}");
    let views = dir.join("views");
    let out = run(bin()
        .args(["render", "--frame", "0,2", "--intrinsics", "40,30,30,30,19.5,14.5", "--checkpoint"])
        .arg(&ckpt)
        .arg("--out")
        .arg(&views));
    assert!(out.status.success(), "stderr: {}", String::from_utf8_lossy(&out.stderr));
    for f in ["rgb_000000.png", "depth_000000.png", "rgb_000002.png", "depth_000002.png"] {
        let img = image::open(views.join(f)).unwrap_or_else(|e| panic!("{f}: {e}"));
        assert_eq!((img.width(), img.height()), (40, 30));
    }
    let out = run(bin().args(["render", "--frame", "7", "--checkpoint"]).arg(&ckpt).arg("--out").arg(&views));
    assert!(!out.status.success(), "frame 7 of a 3-frame run must be an error");
}

/// docs/model.md §Engineering rules: the same seed gives the same output whatever the thread count.
#[test]
fn demo_is_bit_identical_on_one_and_two_threads() {
    let mut outputs = Vec::new();
    for threads in ["1", "2"] {
        let dir = tmp_dir(&format!("det{threads}"));
        let out = run(bin()
            .args(["--threads", threads, "demo", "--no-progress", "--frames", "3", "--depth-views", "0", "--out"])
            .arg(&dir)
            .args(TINY_SETS));
        assert!(out.status.success(), "stderr: {}", String::from_utf8_lossy(&out.stderr));
        let read = |f: &str| std::fs::read(dir.join(f)).unwrap_or_else(|e| panic!("{f}: {e}"));
        let files = ["trajectory.txt", "mesh.ply", "keyframes.txt", "field.safetensors", "keyframe_depth.safetensors"];
        outputs.push(files.map(|f| (f, read(f))));
    }
    for ((name, one), (_, two)) in outputs[0].iter().zip(&outputs[1]) {
        assert!(one == two, "{name} differs between 1 and 2 threads");
    }
}

/// `bench run --json` on a few frames of the 7-Scenes sample with tiny settings: one object with
/// the contract keys, times that add up, and the ATE of the run it made.
#[test]
fn bench_run_json_has_the_contract_keys() {
    let dir = tmp_dir("bench-run");
    let data = std::env::var_os("S3SLAM_DATA")
        .map(std::path::PathBuf::from)
        .unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join("../../../shared/data"));
    let out = run(bin()
        .args([
            "--threads",
            "2",
            "bench",
            "run",
            "--workload",
            "7scenes",
            "--frames",
            "4",
            "--config",
            "fast",
            "--json",
        ])
        .args(["--set", "field.levels=8", "--set", "field.log2_table_size=14"])
        .args(TINY_SETS)
        .arg("--data")
        .arg(&data)
        .arg("--out")
        .arg(&dir));
    assert!(out.status.success(), "stderr: {}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).expect("one JSON object");
    for key in [
        "workload",
        "frames",
        "time_per_frame_s",
        "frames_per_s",
        "first_frame_s",
        "tracking_s_per_frame",
        "mapping_s_per_frame",
        "ate_rmse_m",
        "fma_peak_gflops",
    ] {
        assert!(v.get(key).is_some(), "missing key {key} in {v}");
    }
    assert_eq!((v["workload"].as_str(), v["frames"].as_u64()), (Some("7scenes-redkitchen"), Some(4)));
    let (t, fps) = (v["time_per_frame_s"].as_f64().unwrap(), v["frames_per_s"].as_f64().unwrap());
    assert!(t > 0.0 && (t * fps - 1.0).abs() < 1e-9, "{v}");
    assert!(v["tracking_s_per_frame"].as_f64().unwrap() + v["mapping_s_per_frame"].as_f64().unwrap() <= t * 4.0);
    assert!(v["fma_peak_gflops"].as_f64().unwrap() > 1.0, "{v}");
    let metrics: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("7scenes-redkitchen/metrics.json")).unwrap()).unwrap();
    assert_eq!(v["ate_rmse_m"], metrics["ate_rmse_m"], "the ATE of the run folder it wrote");
    let _ = std::fs::remove_dir_all(&dir);
}

/// `synth --scene floor` renders the floor along its loop and writes its ground-truth mesh; a mesh
/// file and a built-in scene together are refused.
#[test]
fn synth_renders_the_floor_scene_with_its_ground_truth_mesh() {
    let dir = tmp_dir("synth-floor");
    let out_dir = dir.join("floor");
    let out = run(bin()
        .args(["synth", "--scene", "floor", "--frames", "2", "--intrinsics", "32,24,26,26,15.5,11.5", "--out"])
        .arg(&out_dir));
    assert!(out.status.success(), "stderr: {}", String::from_utf8_lossy(&out.stderr));
    assert!(String::from_utf8_lossy(&out.stdout).contains("gt_mesh.ply"));
    assert!(out_dir.join("gt_mesh.ply").is_file() && out_dir.join("results/depth000001.png").is_file());
    let traj = std::fs::read_to_string(out_dir.join("traj.txt")).unwrap();
    assert_eq!(traj.lines().count(), 2);

    let out = run(bin().args(["synth", "--scene", "floor", "--mesh", "m.ply", "--out"]).arg(dir.join("x")));
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("--scene"), "{}", String::from_utf8_lossy(&out.stderr));
}
