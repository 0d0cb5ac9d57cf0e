//! Writes a mesh culled to what a trajectory saw (docs/model.md §Evaluation), to look at what the
//! mesh metrics score: `cargo run --release -p s3slam-eval --example cull_mesh -- MESH.ply TRAJ OUT.ply
//! w,h,fx,fy,cx,cy [frustum|frustum+occlusion]`.

use s3slam_eval::cull::{CullOptions, CullRule, cull_mesh};
use s3slam_io::trajectory::read_trajectory_auto;
use s3slam_math::PinholeCamera;
use std::path::Path;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let [mesh, traj, out, intrinsics, rest @ ..] = args.as_slice() else {
        return Err("usage: cull_mesh MESH.ply TRAJ OUT.ply w,h,fx,fy,cx,cy [RULE]".into());
    };
    let v: Vec<f64> = intrinsics.split(',').map(str::parse).collect::<Result<_, _>>()?;
    let [w, h, fx, fy, cx, cy] = v.as_slice() else { return Err("intrinsics: w,h,fx,fy,cx,cy".into()) };
    let camera = PinholeCamera::new(*w as u32, *h as u32, *fx, *fy, *cx, *cy)?;
    let rule = match rest.first() {
        Some(r) => CullRule::parse(r).ok_or(format!("unknown rule {r}"))?,
        None => CullRule::FrustumOcclusion,
    };
    let poses = read_trajectory_auto(Path::new(traj))?.poses.iter().map(|p| p.world_from_cam).collect();
    let mesh = s3slam_io::read_ply(Path::new(mesh))?;
    let culled = cull_mesh(&mesh, &CullOptions::new(rule, camera, poses), "mesh")?;
    eprintln!("kept {} of {} faces", culled.mesh.num_faces(), culled.faces_before);
    s3slam_io::write_ply(Path::new(out), &culled.mesh)?;
    Ok(())
}
