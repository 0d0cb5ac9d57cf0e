//! `s3slam demo`: the built-in synthetic scene end to end. Renders the procedural room along the
//! default trajectory, runs SLAM on it, and evaluates the trajectory (ATE) and the mesh (Acc, Comp,
//! Comp ratio, F-score, Depth L1, frustum culling) against the scene's ground truth.

use super::run::{ProgressObserver, load_config, print_summary};
use crate::cli::DemoArgs;
use anyhow::{Context, Result};
use s3slam_eval::mesh_eval::{MeshEvalOptions, evaluate_meshes};
use s3slam_eval::{CullOptions, CullRule};
use s3slam_io::Dataset;
use s3slam_slam::run_folder::files;
use s3slam_synth::{SyntheticSequence, procedural_room};
use std::path::Path;

/// Seed of the built-in scene.
const SCENE_SEED: u64 = 0;

pub fn run(args: DemoArgs) -> Result<()> {
    let out = &args.out;
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let preset = Some(Path::new(if args.paper { "paper" } else { "fast" }));
    let cfg = load_config(preset, &args.overrides)?;

    println!("demo: {} frames of the built-in procedural room -> {}", args.frames, out.display());
    let gt_mesh = procedural_room(SCENE_SEED);
    let sequence = SyntheticSequence::procedural(SCENE_SEED, args.frames).context("building the synthetic sequence")?;
    let gt_mesh_path = out.join(files::GT_MESH);
    s3slam_io::ply::write_ply(&gt_mesh_path, &gt_mesh)?;
    // The run writes gt_trajectory.txt itself (the ground truth of the frames it processed).
    let gt_traj_path = out.join(files::GT_TRAJECTORY);

    let mut observer = ProgressObserver::new(!args.no_progress);
    let summary =
        s3slam_slam::run(&sequence, &cfg, out, &mut observer).context("SLAM run on the synthetic scene failed")?;
    drop(observer);
    print_summary(&summary);

    let rec_path = out.join(files::MESH);
    let rec_mesh = s3slam_io::ply::read_ply(&rec_path)?;
    let poses = sequence.trajectory().poses.iter().map(|p| p.world_from_cam).collect();
    let mut opts = MeshEvalOptions {
        culling: Some(CullOptions::new(CullRule::Frustum, sequence.camera(), poses)),
        ..MeshEvalOptions::default()
    };
    opts.depth.n_views = args.depth_views;
    let report = evaluate_meshes(&gt_mesh, &rec_mesh, &opts).context("evaluating the demo mesh")?;
    println!("{}", report.to_table());

    let eval = serde_json::json!({
        "ate_rmse_m": summary.ate_rmse_m,
        "mesh": report.to_json(),
        "gt_mesh": gt_mesh_path,
        "gt_trajectory": gt_traj_path,
    });
    let eval_path = out.join(files::DEMO_EVAL);
    std::fs::write(&eval_path, serde_json::to_string_pretty(&eval)?)
        .with_context(|| format!("writing {}", eval_path.display()))?;
    println!("evaluation written to {}", eval_path.display());
    let source = s3slam_report::RunSource::Procedural { scene_seed: SCENE_SEED, frames: args.frames };
    super::report::after_run(out, &source, &sequence);
    Ok(())
}
