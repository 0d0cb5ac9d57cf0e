//! SLAM in your own loop over any dataset folder the readers know (TUM, Replica, ScanNet,
//! 7-Scenes): frames go through `Slam::step` one at a time, the pose comes back, and the run folder
//! is written at the end.
//!
//! `cargo run --release -p s3slam --example run_dataset -- DATASET_DIR [MAX_FRAMES] [OUT_DIR]`

use std::path::PathBuf;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut args = std::env::args().skip(1);
    let Some(dir) = args.next().map(PathBuf::from) else {
        return Err("usage: run_dataset DATASET_DIR [MAX_FRAMES] [OUT_DIR]".into());
    };
    let max_frames: usize = args.next().map_or(Ok(usize::MAX), |n| n.parse())?;
    let out = args.next().map_or_else(|| PathBuf::from("runs/run_dataset"), PathBuf::from);

    let dataset = s3slam::open_dataset(&dir)?;
    let config = s3slam::load_config(Some("fast"), &[])?;
    let mut slam = s3slam::Slam::new(config, dataset.camera())?;
    for index in 0..dataset.len().min(max_frames) {
        let frame = match dataset.frame(index) {
            Ok(frame) => frame,
            Err(e) => {
                eprintln!("frame {index}: skipped: {e}");
                continue;
            }
        };
        let outcome = slam.step(&frame)?;
        match outcome.world_from_cam {
            Some(pose) => println!(
                "frame {index}: t = {:?}{}",
                pose.translation.as_slice(),
                if outcome.keyframe.is_some() { " (keyframe)" } else { "" }
            ),
            None => println!("frame {index}: skipped before the map started"),
        }
    }
    slam.save(&out)?;
    println!(
        "run folder written to {} (s3slam eval ate --gt {0}/gt_trajectory.txt --est {0}/trajectory.txt)",
        out.display()
    );
    Ok(())
}
