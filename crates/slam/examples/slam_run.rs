//! Manual end-to-end run, on the built-in synthetic room or a dataset folder:
//! `cargo run --release -p s3slam-slam --example slam_run -- [FRAMES] [OUT_DIR] [--data FOLDER]
//! [--camera small|kinect|tiny] [--config PRESET.toml] [--set key=value ...]`.
//! Prints per-frame progress, the summary and `metrics.json`; the run folder lands in OUT_DIR.

use s3slam_io::Dataset;
use s3slam_math::PinholeCamera;
use s3slam_slam::{FrameProgress, RunObserver, SlamConfig, run};
use s3slam_synth::{SyntheticSequence, camera_preset, default_trajectory, procedural_room};
use std::time::Instant;

struct Print;

impl RunObserver for Print {
    fn on_frame(&mut self, p: &FrameProgress) {
        eprintln!(
            "frame {:4}/{:4}  kf {:3}  loss {:>10}  {:.3} s {}",
            p.processed,
            p.total,
            p.keyframes,
            p.tracking_loss.map(|l| format!("{l:.3e}")).unwrap_or_default(),
            p.frame_time_s,
            if p.flags.is_empty() { String::new() } else { format!("{:?}", p.flags) }
        );
    }
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let mut positional = Vec::new();
    let mut overrides = Vec::new();
    let mut camera = "small".to_string();
    let mut preset = None;
    let mut data = None;
    let mut i = 0;
    while i < args.len() {
        match args[i].as_str() {
            "--set" => {
                overrides.push(args[i + 1].clone());
                i += 1;
            }
            "--camera" => {
                camera = args[i + 1].clone();
                i += 1;
            }
            "--data" => {
                data = Some(std::path::PathBuf::from(&args[i + 1]));
                i += 1;
            }
            "--config" => {
                preset = Some(std::path::PathBuf::from(&args[i + 1]));
                i += 1;
            }
            a => positional.push(a.to_string()),
        }
        i += 1;
    }
    let frames: usize = positional.first().map(|s| s.parse()).transpose()?.unwrap_or(30);
    let out = positional.get(1).cloned().unwrap_or_else(|| "/tmp/s3slam-example-run".into());
    let cam = if camera == "tiny" {
        PinholeCamera { width: 80, height: 60, fx: 65.625, fy: 65.625, cx: 39.5, cy: 29.5 }
    } else {
        camera_preset(&camera).ok_or("unknown camera")?
    };
    let mut cfg = SlamConfig::load(preset.as_deref(), &overrides)?;
    let t = Instant::now();
    let seq: Box<dyn Dataset> = match &data {
        Some(folder) => {
            cfg.run.max_frames = frames;
            s3slam_io::open_dataset(folder, None, &s3slam_io::ReaderOptions::default())?
        }
        None => Box::new(SyntheticSequence::new(
            "procedural room",
            &procedural_room(1),
            cam,
            default_trajectory(frames),
            None,
        )?),
    };
    eprintln!("dataset opened in {:.2} s", t.elapsed().as_secs_f64());
    let t = Instant::now();
    let summary = run(seq.as_ref(), &cfg, std::path::Path::new(&out), &mut Print)?;
    eprintln!("run: {:.2} s total", t.elapsed().as_secs_f64());
    println!("{summary:#?}");
    println!(
        "{}",
        std::fs::read_to_string(std::path::Path::new(&out).join("metrics.json"))?
            .lines()
            .take(60)
            .collect::<Vec<_>>()
            .join("\n")
    );
    Ok(())
}
