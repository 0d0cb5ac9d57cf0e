//! `s3slam eval ate|mesh`: judges trajectory and mesh files of any system.

use super::{parse_intrinsics, replica_camera};
use crate::cli::{CullingArg, EvalAteArgs, EvalCommand, EvalMeshArgs};
use anyhow::{Context, Result};
use s3slam_eval::mesh_eval::{MeshEvalFileOptions, eval_mesh_files};
use s3slam_eval::{CullRule, RpeDelta, TrajectoryEvalOptions, eval_ate_files};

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
    print_report(args.json, &report.to_json(), &report.to_table())
}

fn mesh(args: EvalMeshArgs) -> Result<()> {
    let culling = match (args.culling, &args.cull_traj) {
        (Some(CullingArg::None), _) => CullRule::None,
        (Some(CullingArg::Frustum), _) => CullRule::Frustum,
        (Some(CullingArg::Occlusion), _) => CullRule::FrustumOcclusion,
        (None, Some(_)) => CullRule::Frustum,
        (None, None) => CullRule::None,
    };
    if culling != CullRule::None && args.cull_traj.is_none() {
        anyhow::bail!("--culling {} needs --cull-traj", culling.as_str());
    }
    let camera = match &args.intrinsics {
        Some(text) => parse_intrinsics(text)?,
        None => replica_camera(),
    };
    let mut opts = MeshEvalFileOptions {
        n_samples: args.samples,
        seed: args.seed,
        culling,
        cull_trajectory: args.cull_traj.clone(),
        camera: Some(camera),
        ..MeshEvalFileOptions::default()
    };
    opts.depth.n_views = args.depth_views;
    let report = eval_mesh_files(&args.gt, &args.rec, &opts)
        .with_context(|| format!("evaluating {} against {}", args.rec.display(), args.gt.display()))?;
    print_report(args.json, &report.to_json(), &report.to_table())
}

/// One JSON object on stdout (`--json`), else the human-readable table.
fn print_report(json: bool, value: &serde_json::Value, table: &str) -> Result<()> {
    if json {
        println!("{}", serde_json::to_string_pretty(value)?);
    } else {
        println!("{table}");
    }
    Ok(())
}
