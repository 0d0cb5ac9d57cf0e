//! `s3slam mesh`: re-meshes a saved run's field at any voxel size (docs/model.md §Meshing), over the box its
//! keyframes observed and only in the cells its meshing rule visits.

use crate::cli::MeshArgs;
use anyhow::{Context, Result, bail};
use s3slam_slam::SavedRun;
use s3slam_slam::meshing::mesh_saved_run;
use s3slam_slam::run_folder::files;
use std::time::Instant;

pub fn run(args: MeshArgs) -> Result<()> {
    if !(args.voxel.is_finite() && args.voxel > 0.0) {
        bail!("--voxel must be a positive size in metres, got {}", args.voxel);
    }
    let dir = args.checkpoint.parent().map(std::path::Path::to_path_buf).unwrap_or_default();
    let mut run = SavedRun::load(&dir, Some(&args.checkpoint))
        .with_context(|| format!("loading the run in {}", dir.display()))?;
    let free_space_carving = run.config.mesh.free_space_carving;
    let (keyframes, submaps) = (run.keyframe_poses.len(), run.submaps.len());
    if run.depth_limits.is_none() {
        tracing::warn!("{} has no keyframe depth limits: meshing whole keyframe frusta", dir.display());
    }
    if args.measured_surfaces_only {
        run.config.mesh.measured_surfaces_only = true;
    }
    if let Some(area) = args.min_component_area {
        run.config.mesh.min_component_area_m2 = area;
        run.config.validate().context("--min-component-area")?;
    }
    if run.config.mesh.measured_surfaces_only && run.submaps.iter().any(|s| s.surface.is_none()) {
        bail!(
            "{} has no surface voxels ({}; written from this version on unless mesh.surface_voxel_m = 0), \
             so it cannot be meshed with measured surfaces only",
            dir.display(),
            files::SURFACE_VOXELS
        );
    }
    let t = Instant::now();
    let scene = mesh_saved_run(run, args.voxel)?;
    if scene.keyframes_without_minima > 0 && free_space_carving {
        tracing::warn!(
            "{} of {} keyframes have no recorded depth minima (a run saved by an older version): \
             free-space carving used the other {}",
            scene.keyframes_without_minima,
            keyframes,
            keyframes - scene.keyframes_without_minima
        );
    }
    let mesh = scene.mesh;
    let out = args.out.unwrap_or_else(|| dir.join(files::MESH));
    s3slam_io::ply::write_ply(&out, &mesh)?;
    let from = if submaps > 1 { format!(" from {submaps} submaps") } else { String::new() };
    println!(
        "mesh{from}: {} vertices, {} faces ({} carved as seen-through free space, {} as seen from behind, {} in space \
         the frames saw through away from measured surfaces, {} in small pieces) at {} m voxels in {:.2} s -> {}",
        mesh.num_vertices(),
        mesh.num_faces(),
        scene.carved_faces,
        scene.back_faces,
        scene.seen_free_faces,
        scene.small_component_faces,
        args.voxel,
        t.elapsed().as_secs_f64(),
        out.display()
    );
    Ok(())
}
