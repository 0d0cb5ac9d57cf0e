//! Helpers shared by the binary's integration tests (each file under `tests/` is its own crate, so
//! each one includes this module; not every crate uses every helper).
#![allow(dead_code)]

pub use s3slam_io::testdata::ScratchDir;
use std::process::{Command, Output};

/// The `s3slam` binary under test.
pub fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_s3slam"))
}

/// Runs `cmd` to completion (whatever its exit status).
pub fn output(cmd: &mut Command) -> Output {
    cmd.output().unwrap_or_else(|e| panic!("could not start s3slam: {e}"))
}

/// A fresh, empty temporary folder, unique per test crate, `name` and process; removed when the
/// returned guard drops (kept when the test fails).
pub fn tmp_dir(name: &str) -> ScratchDir {
    let suite = module_path!().split("::").next().unwrap_or("tests");
    ScratchDir::new(&format!("{suite}-{name}"))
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
