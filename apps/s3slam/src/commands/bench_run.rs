//! `s3slam bench run`: the end-to-end benchmark. Runs SLAM on fixed workloads and prints, per
//! workload, the median wall time per frame, the first frame's time, the tracking/mapping split,
//! the accuracy reached (ATE) and the FMA peak measured in the same sitting (docs/model.md
//! §Performance model), so that runs on a noisy shared machine compare by ratio.

use super::replica_camera;
use super::run::{ProgressObserver, load_config};
use crate::cli::{BenchRunArgs, BenchWorkload};
use anyhow::{Context, Result, bail};
use s3slam_slam::RunFolder;
use s3slam_synth::{Layout, SynthOptions, synth_from_mesh};
use serde::Serialize;
use std::path::{Path, PathBuf};

/// One workload's result; the keys of `--json` (a contract: keep them stable).
#[derive(Clone, Debug, Serialize)]
struct WorkloadResult {
    workload: String,
    frames: usize,
    /// Median wall time of the frames after the first, seconds.
    time_per_frame_s: f64,
    frames_per_s: f64,
    /// The first frame (its initial mapping), seconds.
    first_frame_s: f64,
    /// Mean tracking and mapping time per frame after the first, seconds.
    tracking_s_per_frame: f64,
    mapping_s_per_frame: f64,
    ate_rmse_m: Option<f64>,
    /// FMA peak of this machine, measured right after the workload, GFLOP/s.
    fma_peak_gflops: f64,
    /// Mean wall time per frame over all frames, the first included, seconds.
    mean_time_per_frame_s: f64,
    run_folder: PathBuf,
}

pub fn run(args: BenchRunArgs) -> Result<()> {
    let data = match &args.data {
        Some(d) => d.clone(),
        None => s3slam_io::testdata::shared_data_dir().context("no --data given, and the shared data is missing")?,
    };
    let out_root = args.out.clone().unwrap_or_else(|| std::env::temp_dir().join("s3slam-bench-run"));
    let workloads = match args.workload {
        BenchWorkload::All => vec![BenchWorkload::Redkitchen, BenchWorkload::Office0],
        w => vec![w],
    };
    for workload in workloads {
        let result = run_workload(workload, &args, &data, &out_root)?;
        if args.json {
            println!("{}", serde_json::to_string(&result)?);
        } else {
            print_table(&result);
        }
    }
    Ok(())
}

fn run_workload(workload: BenchWorkload, args: &BenchRunArgs, data: &Path, out_root: &Path) -> Result<WorkloadResult> {
    let (name, dataset_dir, preset) = match workload {
        BenchWorkload::Redkitchen => ("7scenes-redkitchen", data.join("7scenes-redkitchen"), "7scenes"),
        BenchWorkload::Office0 => ("office0-synth", office0_frames(data, args.frames, out_root)?, "replica"),
        BenchWorkload::All => bail!("internal: `all` is expanded before"),
    };
    let preset = args.config.clone().unwrap_or_else(|| PathBuf::from(preset));
    let mut overrides = args.overrides.clone();
    overrides.push(format!("run.max_frames={}", args.frames));
    let cfg = load_config(Some(&preset), &overrides)?;
    let dataset = s3slam_io::open_dataset(&dataset_dir, None, &s3slam_io::ReaderOptions::default())
        .with_context(|| format!("opening {}", dataset_dir.display()))?;
    let out = out_root.join(name);
    if !args.json {
        println!("bench run: {name}, {} frames, preset {}", args.frames, preset.display());
    }
    let mut observer = ProgressObserver::new(!args.json && !args.no_progress);
    s3slam_slam::run(dataset.as_ref(), &cfg, &out, &mut observer).with_context(|| format!("SLAM on {name}"))?;
    drop(observer);
    let (fma_peak_gflops, _) = s3slam_field::bench::fma_peak_gflops();
    let metrics = RunFolder::open(&out).read_metrics()?;
    let times = &metrics.records.frame_times;
    let Some((first, rest)) = times.split_first() else { bail!("{name}: no frame was processed") };
    let mut wall: Vec<f64> = rest.iter().map(|t| t.time_s).collect();
    wall.sort_by(f64::total_cmp);
    let median = if wall.is_empty() { first.time_s } else { wall[wall.len() / 2] };
    let mean = |f: fn(&s3slam_slam::records::FrameTiming) -> f64| {
        if rest.is_empty() { 0.0 } else { rest.iter().map(f).sum::<f64>() / rest.len() as f64 }
    };
    Ok(WorkloadResult {
        workload: name.into(),
        frames: times.len(),
        time_per_frame_s: median,
        frames_per_s: 1.0 / median,
        first_frame_s: first.time_s,
        tracking_s_per_frame: mean(|t| t.tracking_s),
        mapping_s_per_frame: mean(|t| t.mapping_s),
        ate_rmse_m: metrics.ate_rmse_m,
        fma_peak_gflops,
        mean_time_per_frame_s: metrics.time_per_frame_s,
        run_folder: out,
    })
}

/// The first `frames` frames of Replica office0 rendered from its mesh along its trajectory
/// (as `s3slam synth --mesh … --traj …`), cached under `out_root`.
fn office0_frames(data: &Path, frames: usize, out_root: &Path) -> Result<PathBuf> {
    let src = data.join("replica-office0");
    let dir = out_root.join(format!("office0-frames-{frames}"));
    let done = dir.join("complete");
    if done.is_file() {
        return Ok(dir);
    }
    let mut opts = SynthOptions::new(Layout::Replica, &dir);
    opts.camera = replica_camera();
    opts.mesh = Some(src.join("office0_mesh.ply"));
    opts.trajectory = Some(src.join("office0").join("traj.txt"));
    opts.num_frames = Some(frames);
    // On stderr: with --json, stdout holds only the result objects.
    eprintln!("bench run: rendering {frames} frames of office0 into {} (once)", dir.display());
    synth_from_mesh(&opts, &|_| {}).with_context(|| format!("rendering office0 into {}", dir.display()))?;
    std::fs::write(&done, "").with_context(|| format!("writing {}", done.display()))?;
    Ok(dir)
}

fn print_table(r: &WorkloadResult) {
    let ate = r.ate_rmse_m.map_or("n/a".to_string(), |a| format!("{:.2} cm", 100.0 * a));
    println!("  frames                {}", r.frames);
    println!("  median per frame      {:.3} s  ({:.2} frames/s)", r.time_per_frame_s, r.frames_per_s);
    println!("  first frame           {:.2} s", r.first_frame_s);
    println!("  tracking / mapping    {:.3} / {:.3} s per frame", r.tracking_s_per_frame, r.mapping_s_per_frame);
    println!("  mean per frame        {:.3} s (first frame included)", r.mean_time_per_frame_s);
    println!("  ATE RMSE              {ate}");
    println!("  FMA peak              {:.1} GFLOP/s (same sitting)", r.fma_peak_gflops);
    println!("  run folder            {}", r.run_folder.display());
}
