//! `s3slam eval ate|mesh`: judges trajectory and mesh files of any system.

use crate::cli::{CullingArg, EvalAteArgs, EvalCommand, EvalMeshArgs};
use anyhow::{Context, Result};
use s3slam_eval::{RpeDelta, TrajectoryEvalOptions, eval_ate_files};

pub fn run(cmd: EvalCommand) -> Result<()> {
    match cmd {
        EvalCommand::Ate(args) => ate(args),
        EvalCommand::Mesh(args) => mesh(args),
    }
}

fn ate(args: EvalAteArgs) -> Result<()> {
    let opts = TrajectoryEvalOptions {
        max_diff_s: args.max_diff,
        rpe_delta: RpeDelta::Frames(args.rpe_delta),
        ..TrajectoryEvalOptions::default()
    };
    let report = eval_ate_files(&args.gt, &args.est, &opts)
        .with_context(|| format!("evaluating {} against {}", args.est.display(), args.gt.display()))?;
    if args.json {
        println!("{}", serde_json::to_string_pretty(&report.to_json())?);
    } else {
        println!("{}", report.to_table());
    }
    Ok(())
}

fn mesh(args: EvalMeshArgs) -> Result<()> {
    let _ = (args, CullingArg::None);
    anyhow::bail!("eval mesh: not wired yet")
}
