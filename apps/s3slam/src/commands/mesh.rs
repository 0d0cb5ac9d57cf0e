//! `s3slam mesh`: re-meshes a saved field.

use crate::cli::MeshArgs;
use anyhow::Result;

pub fn run(args: MeshArgs) -> Result<()> {
    let _ = args;
    anyhow::bail!("mesh: not wired yet")
}
