//! Ctrl-C, crashes and `--resume` through the binary: a real SIGINT stops `s3slam run` between
//! frames with a non-zero exit and a complete, resumable run folder; a SIGKILL after a periodic
//! checkpoint leaves a resumable one; `s3slam run --resume` then finishes either with the same
//! files, bit for bit, as an uninterrupted run.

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

/// Files in `dir` whose names start with `prefix`.
fn files_starting(dir: &Path, prefix: &str) -> usize {
    std::fs::read_dir(dir)
        .unwrap()
        .filter(|e| e.as_ref().unwrap().file_name().to_string_lossy().starts_with(prefix))
        .count()
}

fn synth(data: &Path, frames: &str) {
    let status = bin()
        .args(["synth", "--frames", frames, "--layout", "7scenes", "--intrinsics", "80,60,65.625,65.625,39.5,29.5"])
        .arg("--out")
        .arg(data)
        .stdout(Stdio::null())
        .status()
        .unwrap();
    assert!(status.success());
}

/// `s3slam run DATA --resume PART` (the run's own config).
fn resume_cmd(data: &Path, part: &Path) -> Command {
    let mut cmd = bin();
    cmd.args(["--threads", "1", "run"]).arg(data).arg("--no-progress").arg("--resume").arg(part);
    cmd
}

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
    synth(&data, "12");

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
    for f in ["trajectory.txt", "mesh.ply", "field.safetensors", "metrics.json", "resume.toml"] {
        assert!(part.join(f).is_file(), "{f} missing after the interrupt");
    }
    assert_eq!(files_starting(&part, "resume-arrays."), 1, "the keyframe arrays of the resume state");
    let metrics = std::fs::read_to_string(part.join("metrics.json")).unwrap();
    assert!(metrics.contains("\"interrupted\": true"), "{metrics}");

    let out = resume_cmd(&data, &part).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    for f in ["trajectory.txt", "keyframes.txt", "mesh.ply"] {
        let (a, b) = (std::fs::read(full.join(f)).unwrap(), std::fs::read(part.join(f)).unwrap());
        assert!(a == b, "{f}: interrupted + resumed differs from uninterrupted");
    }
    assert!(!part.join("resume.toml").exists());
    let _ = std::fs::remove_dir_all(&root);
}

/// A crash (`kill -9`, no chance to write anything) after a periodic checkpoint: `--resume`
/// continues from the last complete checkpoint and ends with the uninterrupted run's files.
#[test]
fn kill_9_after_a_periodic_checkpoint_resumes_to_the_uninterrupted_result() {
    let root = tmp_dir("kill9");
    let data = root.join("seq");
    synth(&data, "24");
    let every = ["--set", "run.checkpoint_every_keyframes=1"];

    let full = root.join("full");
    let out = run_cmd(&data).args(every).arg("--out").arg(&full).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let full_log = std::fs::read_to_string(full.join("log.txt")).unwrap();
    assert!(full_log.contains("checkpoint after frame 0"), "keyframe 0 is checkpointed: {full_log}");
    assert!(!full.join("resume.toml").exists() && files_starting(&full, "resume-") == 0, "a finished run keeps none");

    let part = root.join("part");
    let mut child =
        run_cmd(&data).args(every).arg("--out").arg(&part).stdout(Stdio::null()).stderr(Stdio::null()).spawn().unwrap();
    let t0 = Instant::now();
    while !std::fs::read_to_string(part.join("log.txt")).is_ok_and(|l| l.contains("checkpoint after frame")) {
        assert!(t0.elapsed() < Duration::from_secs(120), "no checkpoint was written");
        std::thread::sleep(Duration::from_millis(5));
    }
    child.kill().unwrap(); // SIGKILL
    let status = child.wait().unwrap();
    assert!(!status.success(), "the run was killed before it finished");
    assert!(!part.join("metrics.json").exists(), "a killed run wrote no end-of-run files");

    let out = resume_cmd(&data, &part).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let log = std::fs::read_to_string(part.join("log.txt")).unwrap();
    assert!(log.contains("resumed at frame"), "{log}");
    for f in s3slam_slam::run_folder::files::REPRODUCIBLE {
        let (a, b) = (std::fs::read(full.join(f)).unwrap(), std::fs::read(part.join(f)).unwrap());
        assert!(a == b, "{f}: killed + resumed differs from uninterrupted");
    }
    let metrics = std::fs::read_to_string(part.join("metrics.json")).unwrap();
    assert!(metrics.contains("\"resumed\": 1"), "{metrics}");
    assert!(!part.join("resume.toml").exists() && files_starting(&part, "resume-") == 0);
    let _ = std::fs::remove_dir_all(&root);
}
