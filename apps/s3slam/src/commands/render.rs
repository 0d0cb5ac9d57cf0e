//! `s3slam render`: colour and depth images rendered from a saved field at given poses
//! (the volume rendering of docs/model.md §Sampling and rendering, without depth guidance), written as PNG.

use super::parse_intrinsics;
use crate::cli::RenderArgs;
use anyhow::{Context, Result, bail};
use s3slam_math::Se3;
use s3slam_render::{ImageRenderConfig, render_image};
use s3slam_slam::SavedRun;
use s3slam_slam::run_folder::files;

/// Depth PNGs are 16-bit millimetres (as 7-Scenes and ScanNet store them).
const DEPTH_PNG_SCALE: f32 = 1000.0;

fn parse_pose(text: &str) -> Result<Se3> {
    let v: Vec<f64> = text
        .split(|c: char| c.is_whitespace() || c == ',')
        .filter(|t| !t.is_empty())
        .map(|t| t.parse::<f64>().with_context(|| format!("--pose '{text}': '{t}' is not a number")))
        .collect::<Result<_>>()?;
    if v.len() != 7 {
        bail!("--pose '{text}': expected 7 numbers \"tx ty tz qx qy qz qw\", got {}", v.len());
    }
    Se3::from_tum([v[0], v[1], v[2]], [v[3], v[4], v[5], v[6]]).with_context(|| format!("--pose '{text}'"))
}

pub fn run(args: RenderArgs) -> Result<()> {
    let dir = args.checkpoint.parent().map(std::path::Path::to_path_buf).unwrap_or_default();
    let run = SavedRun::load(&dir, Some(&args.checkpoint))
        .with_context(|| format!("loading the run in {}", dir.display()))?;
    let cam = match &args.intrinsics {
        Some(text) => parse_intrinsics(text)?,
        None => run.camera(),
    };
    let mut views: Vec<(String, Se3)> = Vec::new();
    if let Some(text) = &args.pose {
        views.push(("pose".into(), parse_pose(text)?));
    } else {
        let traj_path = args.traj.clone().unwrap_or_else(|| dir.join(files::TRAJECTORY));
        let traj = s3slam_io::trajectory::read_trajectory_auto(&traj_path)?;
        let frames = if args.frame.is_empty() { vec![0] } else { args.frame.clone() };
        for i in frames {
            let Some(p) = traj.poses.get(i) else {
                bail!("{}: has {} poses, no frame {i}", traj_path.display(), traj.len());
            };
            views.push((format!("{i:06}"), p.world_from_cam));
        }
    }
    std::fs::create_dir_all(&args.out).with_context(|| format!("creating {}", args.out.display()))?;
    for (name, pose) in views {
        // With several submaps, the one whose keyframe is nearest renders the view.
        let submap = run.submap_for_view(&pose);
        let mapped = submap.to_mapped(&pose);
        let view = render_image(&submap.field, &cam, &mapped, &run.config.render, &ImageRenderConfig::default())
            .with_context(|| format!("rendering view {name}"))?;
        let rgb_path = args.out.join(format!("rgb_{name}.png"));
        let depth_path = args.out.join(format!("depth_{name}.png"));
        view.write_rgb_png(&rgb_path)?;
        view.write_depth_png(&depth_path, DEPTH_PNG_SCALE)?;
        println!("{} and {} (depth in mm)", rgb_path.display(), depth_path.display());
    }
    Ok(())
}
