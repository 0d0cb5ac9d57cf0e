//! Helpers shared by the binary's integration tests (each file under `tests/` is its own crate, so
//! each one includes this module; not every crate uses every helper).
#![allow(dead_code)]

use std::path::PathBuf;
use std::process::{Command, Output};

/// The `s3slam` binary under test.
pub fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_s3slam"))
}

/// Runs `cmd` to completion (whatever its exit status).
pub fn output(cmd: &mut Command) -> Output {
    cmd.output().unwrap_or_else(|e| panic!("could not start s3slam: {e}"))
}

/// A fresh, empty temporary folder, unique per test crate, `name` and process.
pub fn tmp_dir(name: &str) -> PathBuf {
    let suite = module_path!().split("::").next().unwrap_or("tests");
    let dir = std::env::temp_dir().join(format!("s3slam-{suite}-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// `--set` arguments that make a demo or a run take seconds: few iterations and a coarse mesh.
/// They check the product's surface, not numerical quality.
pub const TINY_SETS: [&str; 8] = [
    "--set",
    "mapping.first_frame_iters=10",
    "--set",
    "mapping.iters=2",
    "--set",
    "tracking.iters=2",
    "--set",
    "mesh.voxel_m=0.1",
];
