//! `s3slam render`: colour and depth images from a saved field.

use crate::cli::RenderArgs;
use anyhow::Result;

pub fn run(args: RenderArgs) -> Result<()> {
    let _ = args;
    anyhow::bail!("render: not wired yet")
}
