//! Manual run: `cargo run --release -p s3slam-eval --example eval_mesh -- GT.ply REC.ply
//! [--cull frustum|frustum+occlusion --traj T [--stride N] [--first N]] [--views N] [--samples N] [--json]`.
//! The culling camera is Replica's (1200×680, f = 600, c = (599.5, 339.5)).

use s3slam_eval::{CullRule, MeshEvalFileOptions, eval_mesh_files};
use s3slam_io::trajectory::{format_tum, read_trajectory_auto};
use s3slam_math::{PinholeCamera, Trajectory};
use std::path::{Path, PathBuf};

fn main() {
    let args: Vec<String> = std::env::args().collect();
    if args.len() < 3 {
        eprintln!(
            "usage: eval_mesh GT.ply REC.ply [--cull RULE --traj T [--stride N] [--first N]] [--views N] [--samples N] [--json]"
        );
        std::process::exit(2);
    }
    let mut o = MeshEvalFileOptions {
        camera: PinholeCamera::new(1200, 680, 600.0, 600.0, 599.5, 339.5).ok(),
        ..Default::default()
    };
    let (mut json, mut first) = (false, None::<usize>);
    let mut k = 3;
    while k < args.len() {
        let val = args.get(k + 1).cloned().unwrap_or_default();
        match args[k].as_str() {
            "--json" => {
                json = true;
                k -= 1;
            }
            "--cull" => o.culling = CullRule::parse(&val).unwrap_or(CullRule::None),
            "--traj" => o.cull_trajectory = Some(PathBuf::from(val)),
            "--stride" => o.frame_stride = val.parse().unwrap_or(1),
            "--first" => first = val.parse().ok(),
            "--views" => o.depth.n_views = val.parse().unwrap_or(0),
            "--samples" => o.n_samples = val.parse().unwrap_or(200_000),
            other => eprintln!("ignoring {other}"),
        }
        k += 2;
    }
    // --first N: cull against the first N poses only (written to a temporary TUM file).
    if let (Some(n), Some(t)) = (first, o.cull_trajectory.clone()) {
        let full = read_trajectory_auto(&t).unwrap_or_default();
        let cut = Trajectory::new(full.poses.into_iter().take(n).collect());
        let tmp = std::env::temp_dir().join(format!("eval_mesh_first_{n}.txt"));
        if std::fs::write(&tmp, format_tum(&cut)).is_ok() {
            o.cull_trajectory = Some(tmp);
        }
    }
    let t0 = std::time::Instant::now();
    match eval_mesh_files(Path::new(&args[1]), Path::new(&args[2]), &o) {
        Ok(r) if json => println!("{}", r.to_json()),
        Ok(r) => print!("{}", r.to_table()),
        Err(e) => {
            eprintln!("error: {e}");
            std::process::exit(1);
        }
    }
    eprintln!("wall time {:.2} s", t0.elapsed().as_secs_f64());
}
