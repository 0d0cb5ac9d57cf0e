//! Ctrl-C and `--resume` through the binary: a real SIGINT stops `s3slam run` between
//! frames with a non-zero exit and a complete, resumable run folder; `s3slam run --resume` then
//! finishes it with the same trajectory and mesh, bit for bit, as an uninterrupted run.

#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use common::{bin, tmp_dir};
use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

/// Settings small enough for seconds per run (the slam crate's test config).
const SMALL: [&str; 11] = [
    "field.levels=8",
    "field.log2_table_size=14",
    "field.finest_cell_m=0.04",
    "render.samples_per_ray=24",
    "tracking.iters=8",
    "tracking.rays=256",
    "tracking.border_px=4",
    "mapping.iters=4",
    "mapping.rays=512",
    "mapping.first_frame_iters=100",
    "mesh.voxel_m=0.05",
];

fn run_cmd(data: &Path) -> Command {
    let mut cmd = bin();
    cmd.args(["--threads", "1", "run"]).arg(data).arg("--no-progress");
    for s in SMALL {
        cmd.args(["--set", s]);
    }
    cmd
}

#[test]
fn sigint_stops_between_frames_and_resume_matches_an_uninterrupted_run() {
    let root = tmp_dir("sigint");
    let data = root.join("seq");
    let status = bin()
        .args(["synth", "--frames", "12", "--layout", "7scenes", "--intrinsics", "80,60,65.625,65.625,39.5,29.5"])
        .arg("--out")
        .arg(&data)
        .stdout(Stdio::null())
        .status()
        .unwrap();
    assert!(status.success());

    let full = root.join("full");
    let out = run_cmd(&data).arg("--out").arg(&full).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));

    // Interrupted once the map is initialised (11 frames still to go: the signal lands mid-run).
    let part = root.join("part");
    let child = run_cmd(&data).arg("--out").arg(&part).stdout(Stdio::piped()).stderr(Stdio::piped()).spawn().unwrap();
    let t0 = Instant::now();
    while !std::fs::read_to_string(part.join("log.txt")).is_ok_and(|l| l.contains("initialised")) {
        assert!(t0.elapsed() < Duration::from_secs(120), "the run did not start");
        std::thread::sleep(Duration::from_millis(20));
    }
    let kill = Command::new("kill").args(["-INT", &child.id().to_string()]).status().unwrap();
    assert!(kill.success());
    let out = child.wait_with_output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "an interrupted run exits non-zero");
    assert!(stderr.contains("--resume"), "the error says how to resume: {stderr}");
    for f in ["trajectory.txt", "mesh.ply", "field.safetensors", "metrics.json", "resume.toml", "resume.safetensors"] {
        assert!(part.join(f).is_file(), "{f} missing after the interrupt");
    }
    let metrics = std::fs::read_to_string(part.join("metrics.json")).unwrap();
    assert!(metrics.contains("\"interrupted\": true"), "{metrics}");

    let out = bin()
        .args(["--threads", "1", "run"])
        .arg(&data)
        .arg("--no-progress")
        .arg("--resume")
        .arg(&part)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    for f in ["trajectory.txt", "keyframes.txt", "mesh.ply"] {
        let (a, b) = (std::fs::read(full.join(f)).unwrap(), std::fs::read(part.join(f)).unwrap());
        assert!(a == b, "{f}: interrupted + resumed differs from uninterrupted");
    }
    assert!(!part.join("resume.toml").exists());
    let _ = std::fs::remove_dir_all(&root);
}
