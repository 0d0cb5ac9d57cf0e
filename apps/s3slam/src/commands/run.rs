//! `s3slam run`: SLAM on a dataset folder.

use crate::cli::RunArgs;
use anyhow::Result;

pub fn run(args: RunArgs) -> Result<()> {
    let _ = args;
    anyhow::bail!("run: not wired yet")
}
