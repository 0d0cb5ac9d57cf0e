//! How much of each frame's view, at its ground-truth pose, lies inside the `auto` box of frame 0
//! (docs/model.md §Scene box, §Submaps): whether a sequence stays in one submap. Prints the lowest
//! share and the frames under the hand-off (0.8) and flag (0.5) thresholds. With `SIDES_M` (comma-separated)
//! it also prints, for cubes of those sides around the same centre, the lowest share and the parameter count
//! of the default field in that cube: how small a room's box can be before the sequence hands off.
//! Trailing `KEY=VALUE` arguments override the config (`scene.auto_center=view`, `scene.auto_depth_quantile=1`:
//! the rule until the twentieth session).
//!
//! `cargo run --release -p s3slam-slam --example box_share -- FOLDER [FRAMES] [MIN_SIDE_M] [SIDES_M] [KEY=VALUE ...]`

use s3slam_math::Aabb;
use s3slam_slam::scene::{MIN_INSIDE_FRACTION, SUBMAP_MIN_INSIDE_FRACTION, auto_scene_box, inside_fraction};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let (overrides, args): (Vec<String>, Vec<String>) = std::env::args().skip(1).partition(|a| a.contains('='));
    let folder = args.first().ok_or("usage: box_share FOLDER [FRAMES] [MIN_SIDE_M] [SIDES_M] [KEY=VALUE ...]")?;
    let ds = s3slam_io::open_dataset(std::path::Path::new(folder), None, &s3slam_io::ReaderOptions::default())?;
    let n = args.get(1).map_or(Ok(ds.len()), |s| s.parse::<usize>())?.min(ds.len());
    let mut cfg = s3slam_slam::SlamConfig::load(None, &overrides)?;
    if let Some(side) = args.get(2) {
        cfg.scene.min_side_m = side.parse()?;
    }
    let cam = ds.camera();
    let depth_max_m = cfg.render.depth_max_m as f32;
    let first = ds.frame(0)?;
    let pose0 = first.world_from_cam_gt.ok_or("frame 0 has no ground-truth pose")?;
    let scene_box = auto_scene_box(&first, &cam, &pose0, cfg.scene.auto_center, &cfg.scene, depth_max_m)
        .ok_or("frame 0 has no depth")?;
    println!("box {:?} .. {:?}", scene_box.min, scene_box.max);
    let sides_m: Vec<f64> = match args.get(3) {
        Some(list) => list.split(',').map(str::parse).collect::<Result<_, _>>()?,
        None => Vec::new(),
    };
    let cubes: Vec<_> = sides_m.iter().map(|&s| Aabb::cube(scene_box.center(), s)).collect();
    let mut cube_lowest = vec![(1.0f64, 0usize); cubes.len()];
    let (mut lowest, mut below_handoff, mut below_flag) = ((1.0f64, 0usize), Vec::new(), Vec::new());
    for i in 0..n {
        let f = ds.frame(i)?;
        let Some(pose) = f.world_from_cam_gt else { continue };
        for (cube, low) in cubes.iter().zip(&mut cube_lowest) {
            if let Some(share) = inside_fraction(&f, &cam, &pose, cube, depth_max_m, 4)
                && share < low.0
            {
                *low = (share, i);
            }
        }
        let Some(share) = inside_fraction(&f, &cam, &pose, &scene_box, depth_max_m, 4) else { continue };
        if share < lowest.0 {
            lowest = (share, i);
        }
        if share < SUBMAP_MIN_INSIDE_FRACTION {
            below_handoff.push(i);
        }
        if share < MIN_INSIDE_FRACTION {
            below_flag.push(i);
        }
    }
    println!("{n} frames: lowest share {:.3} at frame {}", lowest.0, lowest.1);
    println!(
        "under {SUBMAP_MIN_INSIDE_FRACTION} (a submap hand-off): {} frames {:?}",
        below_handoff.len(),
        below_handoff.first()
    );
    println!("under {MIN_INSIDE_FRACTION} (the flag): {} frames {:?}", below_flag.len(), below_flag.first());
    for ((side, low), cube) in sides_m.iter().zip(&cube_lowest).zip(&cubes) {
        // The count `metrics.json` reports for a field in that cube (a few tens of MB, built and dropped).
        let params = s3slam_field::Field::new(s3slam_field::FieldConfig::default(), *cube, 0)?.param_count();
        println!(
            "cube {side} m: lowest share {:.3} at frame {}, {:.2} M parameters",
            low.0,
            low.1,
            params as f64 / 1e6
        );
    }
    Ok(())
}
