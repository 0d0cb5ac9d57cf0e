//! `s3slam run`: SLAM on a dataset folder, with a progress bar, into a self-describing run folder.

use crate::cli::RunArgs;
use anyhow::{Context, Result, bail};
use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};
use s3slam_io::{DatasetFormat, ReaderOptions, detect_format, open_dataset};
use s3slam_slam::{FrameProgress, RunObserver, RunSummary, SlamConfig};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

/// Draws frame, keyframe count, last tracking loss, per-frame time and ETA; asks the run to stop
/// when its interrupt flag is set (Ctrl-C).
pub struct ProgressObserver {
    bar: ProgressBar,
    stop: Option<Arc<AtomicBool>>,
}

impl ProgressObserver {
    /// A bar on stderr, or a hidden one (`--no-progress`, or stderr is not a terminal).
    pub fn new(enabled: bool) -> Self {
        let bar = ProgressBar::with_draw_target(
            Some(0),
            if enabled { ProgressDrawTarget::stderr() } else { ProgressDrawTarget::hidden() },
        );
        bar.set_style(
            ProgressStyle::with_template("{bar:30} {pos}/{len} frames  {msg}  [{elapsed_precise} < {eta_precise}]")
                .unwrap_or_else(|_| ProgressStyle::default_bar()),
        );
        Self { bar, stop: None }
    }

    /// Stops the run between frames once `flag` is set.
    pub fn stop_on(mut self, flag: Arc<AtomicBool>) -> Self {
        self.stop = Some(flag);
        self
    }
}

/// Ctrl-C (SIGINT): the first sets the returned flag, which the run polls between frames (it then
/// writes its folder, resumable, and `run` exits non-zero); a second one ends the process at once.
pub fn interrupt_flag() -> Result<Arc<AtomicBool>> {
    use signal_hook::consts::SIGINT;
    let flag = Arc::new(AtomicBool::new(false));
    // Registered first, so it sees the flag as the previous Ctrl-C left it.
    signal_hook::flag::register_conditional_shutdown(SIGINT, 130, Arc::clone(&flag))
        .context("installing the Ctrl-C handler")?;
    signal_hook::flag::register(SIGINT, Arc::clone(&flag)).context("installing the Ctrl-C handler")?;
    Ok(flag)
}

impl RunObserver for ProgressObserver {
    fn on_start(&mut self, total_frames: usize) {
        self.bar.set_length(total_frames as u64);
    }
    fn on_frame(&mut self, p: &FrameProgress) {
        self.bar.set_position(p.processed as u64);
        let loss = p.tracking_loss.map_or("-".to_string(), |l| format!("{l:.4}"));
        let flags = if p.flags.is_empty() { String::new() } else { format!("  flags {:?}", p.flags) };
        self.bar.set_message(format!("kf {}  loss {loss}  {:.2} s/frame{flags}", p.keyframes, p.frame_time_s));
    }
    fn on_log(&mut self, line: &str) {
        self.bar.suspend(|| tracing::debug!("{line}"));
    }
    fn should_stop(&mut self) -> bool {
        let stop = self.stop.as_ref().is_some_and(|f| f.load(Ordering::Relaxed));
        if stop {
            self.bar.suspend(|| eprintln!("interrupted: finishing the run folder (Ctrl-C again to quit at once)"));
        }
        stop
    }
}

impl Drop for ProgressObserver {
    fn drop(&mut self) {
        self.bar.finish_and_clear();
    }
}

/// Loads the config: defaults, then the preset (a TOML file, or the name of a built-in preset:
/// replica, scannet, tum, 7scenes, fast), then the overrides.
pub fn load_config(preset: Option<&Path>, overrides: &[String]) -> Result<SlamConfig> {
    let Some(preset) = preset else {
        return SlamConfig::load(None, overrides).context("loading the configuration");
    };
    if preset.is_file() {
        return SlamConfig::load(Some(preset), overrides).context("loading the configuration");
    }
    let name = preset.to_string_lossy();
    match s3slam_slam::config::builtin_preset(&name) {
        Some(text) => SlamConfig::load_text(Some((&format!("preset {name}"), text)), overrides)
            .context("loading the configuration"),
        None => anyhow::bail!(
            "config preset '{name}' is neither a file nor a built-in preset (replica, scannet, tum, 7scenes, fast)"
        ),
    }
}

/// The built-in preset for a dataset format (the paper's per-dataset settings).
fn preset_for(format: DatasetFormat) -> &'static str {
    match format {
        DatasetFormat::Tum => "tum",
        DatasetFormat::Replica => "replica",
        DatasetFormat::Scannet => "scannet",
        DatasetFormat::SevenScenes => "7scenes",
    }
}

/// Prints the end-of-run summary.
pub fn print_summary(summary: &RunSummary) {
    println!("run folder      {}", summary.out_dir.display());
    println!(
        "frames          {} ({} keyframes, {} flagged)",
        summary.frames, summary.keyframes, summary.flagged_frames
    );
    if let Some(ate) = summary.ate_rmse_m {
        println!("ATE RMSE        {:.2} cm", ate * 100.0);
    }
    println!("time per frame  {:.3} s", summary.time_per_frame_s);
    println!("parameters      {:.2} MB", summary.param_bytes as f64 / 1e6);
    if let Some(rss) = summary.peak_rss_bytes {
        println!("peak memory     {:.0} MiB", rss as f64 / (1024.0 * 1024.0));
    }
}

pub fn run(args: RunArgs) -> Result<()> {
    let format = args
        .format
        .as_deref()
        .map(|f| f.parse::<DatasetFormat>().map_err(|e| anyhow::anyhow!("--format {f}: {e}")))
        .transpose()?;
    let dataset = open_dataset(&args.dataset, format, &ReaderOptions::default())
        .with_context(|| format!("opening dataset {}", args.dataset.display()))?;
    // Without --config, the detected format's preset applies (ScanNet: 128 samples, 15 iterations).
    let preset = match &args.config {
        Some(p) => p.clone(),
        None => {
            let detected = match format {
                Some(f) => f,
                None => detect_format(&args.dataset)?,
            };
            let name = preset_for(detected);
            tracing::info!("format {detected}: using the built-in '{name}' preset (--config to choose another)");
            PathBuf::from(name)
        }
    };
    let mut cfg = load_config(Some(&preset), &args.overrides)?;
    if args.gt_poses {
        cfg.run.gt_poses = true;
    }
    if let Some(n) = args.max_frames {
        cfg.run.max_frames = n;
    }
    let out = match (&args.resume, args.out) {
        (Some(dir), _) => dir.clone(),
        (None, Some(o)) => o,
        (None, None) => default_out_dir(&args.dataset),
    };
    tracing::info!("{} frames from {} -> {}", dataset.len(), dataset.name(), out.display());
    let mut observer = ProgressObserver::new(!args.no_progress).stop_on(interrupt_flag()?);
    // A resumed run keeps its own config.toml; --set and --max-frames still apply on top.
    let mut resume_overrides = args.overrides.clone();
    if let Some(n) = args.max_frames {
        resume_overrides.push(format!("run.max_frames={n}"));
    }
    let summary = match &args.resume {
        Some(dir) => s3slam_slam::resume(dataset.as_ref(), dir, &resume_overrides, &mut observer),
        None => s3slam_slam::run(dataset.as_ref(), &cfg, &out, &mut observer),
    }
    .context("SLAM run failed")?;
    drop(observer);
    print_summary(&summary);
    super::report::after_run(&out, &s3slam_report::RunSource::folder(&args.dataset, format), dataset.as_ref());
    if summary.interrupted {
        bail!(
            "interrupted after {} frames; the run folder is complete and resumable: s3slam run {} --resume {}",
            summary.frames,
            args.dataset.display(),
            out.display()
        );
    }
    Ok(())
}

fn default_out_dir(dataset: &Path) -> PathBuf {
    let name = dataset.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_else(|| "run".into());
    let secs = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_secs()).unwrap_or(0);
    PathBuf::from("runs").join(format!("{name}-{secs}"))
}
