//! The `--viewer` option of `s3slam run`: without the `viewer` feature (the default and
//! CI build) it must refuse clearly; with it, `--viewer save` must write a recording headless.

mod common;

use common::{bin, output, tmp_dir};
use std::process::Output;

fn s3slam(args: &[&str]) -> Output {
    output(bin().args(args))
}

#[test]
fn viewer_without_the_feature_says_how_to_get_it() {
    let dir = tmp_dir("off");
    let rrd = dir.join("x.rrd");
    for mode in [vec!["save", rrd.to_str().unwrap()], vec!["spawn"]] {
        let mut args = vec!["run", "."];
        args.push("--viewer");
        args.extend(&mode);
        let out = s3slam(&args);
        assert!(!out.status.success(), "--viewer {mode:?} must fail without the viewer feature");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains("--features viewer"), "stderr: {err}");
    }
    assert!(!rrd.exists());
    // `off` is accepted (the run then fails on the dataset, not on the option).
    let err = String::from_utf8_lossy(&s3slam(&["run", "/definitely/not/here", "--viewer", "off"]).stderr).into_owned();
    assert!(err.contains("/definitely/not/here") && !err.contains("--viewer"), "stderr: {err}");
}

#[cfg(feature = "viewer")]
#[test]
fn viewer_save_writes_a_recording_headless() {
    let dir = tmp_dir("save");
    let data = dir.join("data");
    let data_s = data.to_str().unwrap();
    let out = s3slam(&["synth", "--frames", "3", "--intrinsics", "40,30,30,30,19.5,14.5", "--out", data_s]);
    assert!(out.status.success(), "synth: {}", String::from_utf8_lossy(&out.stderr));
    let rrd = dir.join("x.rrd");
    let run_dir = dir.join("run");
    let (run_s, rrd_s) = (run_dir.to_str().unwrap(), rrd.to_str().unwrap());
    let mut args = vec!["run", data_s, "--config", "fast", "--no-progress", "--out", run_s];
    args.extend(common::TINY_SETS);
    args.extend(["--viewer", "save", rrd_s, "--viewer-every", "1"]);
    args.extend(["--viewer-mesh-voxel", "0.2", "--viewer-render-downscale", "2"]);
    let out = s3slam(&args);
    assert!(out.status.success(), "run: {}", String::from_utf8_lossy(&out.stderr));
    let bytes = std::fs::read(&rrd).unwrap_or_else(|e| panic!("{}: {e}", rrd.display()));
    assert!(bytes.len() > 10_000, "{}: only {} bytes", rrd.display(), bytes.len());
    assert_eq!(&bytes[..4], b"RRF2", "not an .rrd stream");
    let log = std::fs::read_to_string(run_dir.join("log.txt")).unwrap();
    assert!(log.contains("live viewer extras"), "log.txt: {log}");
}
