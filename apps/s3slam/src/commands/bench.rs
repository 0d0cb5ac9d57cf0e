//! `s3slam bench field|io|slam`: benchmarks that print numbers.

use crate::cli::BenchCommand;
use anyhow::Result;

pub fn run(cmd: BenchCommand, threads: Option<usize>) -> Result<()> {
    let _ = (cmd, threads);
    anyhow::bail!("bench: not wired yet")
}
