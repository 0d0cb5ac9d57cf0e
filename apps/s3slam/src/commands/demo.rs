//! `s3slam demo`: the built-in synthetic scene end to end.

use crate::cli::DemoArgs;
use anyhow::Result;

pub fn run(args: DemoArgs) -> Result<()> {
    let _ = args;
    anyhow::bail!("demo: not wired yet")
}
