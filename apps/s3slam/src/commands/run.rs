//! `s3slam run`: SLAM on a dataset folder, with a progress bar, into a self-describing run folder;
//! optionally logged to the live Rerun viewer (`--viewer`, built with `--features viewer`).

use crate::cli::RunArgs;
use anyhow::{Context, Result, bail};
use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};
use s3slam_io::{DatasetFormat, ReaderOptions, detect_format, open_dataset};
use s3slam_slam::{FrameProgress, RunObserver, RunSummary, SlamConfig, TeeObserver};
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
    let preset = preset.map(|p| p.to_string_lossy().into_owned());
    s3slam_slam::config::load_preset(preset.as_deref(), overrides).context("loading the configuration")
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
    println!(
        "parameters      {:.2} M ({:.2} MB), {:.2} M stored",
        summary.param_count as f64 / 1e6,
        summary.param_bytes as f64 / 1e6,
        summary.stored_param_count as f64 / 1e6
    );
    if let Some(rss) = summary.peak_rss_bytes {
        println!("peak memory     {:.0} MiB", rss as f64 / (1024.0 * 1024.0));
    }
}

/// Where `--viewer` sends the live view.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum ViewerChoice {
    /// No viewer (the default).
    Off,
    /// A spawned Rerun viewer.
    Spawn,
    /// A headless `.rrd` recording.
    Save(PathBuf),
}

/// Parses `--viewer MODE [FILE]`; without the `viewer` feature, anything but `off` is an error
/// that says how to get it.
pub fn parse_viewer(values: &[String]) -> Result<ViewerChoice> {
    let choice = match values {
        [m] if m == "off" => ViewerChoice::Off,
        [m] if m == "spawn" => ViewerChoice::Spawn,
        [m, file] if m == "save" => ViewerChoice::Save(PathBuf::from(file)),
        [m] if m == "save" => bail!("--viewer save needs a file name, e.g. --viewer save run.rrd"),
        [m, extra] if m == "off" || m == "spawn" => bail!(
            "--viewer {m} takes no file name (got '{extra}'); if '{extra}' is the dataset, put it before --viewer"
        ),
        _ => bail!("--viewer: expected spawn, save FILE.rrd or off (got '{}')", values.join(" ")),
    };
    if !cfg!(feature = "viewer") && choice != ViewerChoice::Off {
        bail!(
            "--viewer {}: this s3slam was built without the live viewer; rebuild it with \
             `cargo build --release -p s3slam --features viewer` (adds Rerun: about 440 crates, 20 minutes \
             the first time)",
            values.join(" ")
        );
    }
    Ok(choice)
}

#[cfg(feature = "viewer")]
type Viewer = s3slam_viewer::RerunObserver;
#[cfg(not(feature = "viewer"))]
type Viewer = s3slam_slam::NullObserver;

/// Opens the viewer chosen by `--viewer` (`None` for `off`).
#[cfg(feature = "viewer")]
fn open_viewer(choice: &ViewerChoice, args: &RunArgs) -> Result<Option<Viewer>> {
    use s3slam_viewer::{ViewerOptions, ViewerSink};
    let sink = match choice {
        ViewerChoice::Off => return Ok(None),
        ViewerChoice::Spawn => ViewerSink::Spawn,
        ViewerChoice::Save(path) => ViewerSink::Save(path.clone()),
    };
    let opts = ViewerOptions {
        every_frames: args.viewer_every,
        mesh_voxel_m: (args.viewer_mesh_voxel != 0.0).then_some(args.viewer_mesh_voxel),
        render_downscale: (args.viewer_render_downscale != 0).then_some(args.viewer_render_downscale),
        image_stride: args.viewer_image_stride,
    };
    Ok(Some(Viewer::new(&sink, opts)?))
}

/// Without the feature [`parse_viewer`] accepts only `off`.
#[cfg(not(feature = "viewer"))]
fn open_viewer(_choice: &ViewerChoice, _args: &RunArgs) -> Result<Option<Viewer>> {
    Ok(None)
}

/// Flushes the viewer's recording and reports a logging failure (the run itself succeeded).
fn finish_viewer(viewer: Viewer) -> Result<()> {
    #[cfg(feature = "viewer")]
    viewer.finish().context("the run finished, but its viewer recording is incomplete")?;
    #[cfg(not(feature = "viewer"))]
    let _ = viewer;
    Ok(())
}

/// The reader options the flags ask for (the defaults otherwise).
fn reader_options(args: &RunArgs) -> Result<ReaderOptions> {
    let mut options = ReaderOptions::default();
    if let Some(camera) = &args.tum_camera {
        options.tum_camera = Some(camera.parse().map_err(|e: String| anyhow::anyhow!("--tum-camera: {e}"))?);
    }
    if let Some(px) = args.scannet_crop_px {
        options.scannet_crop_px = px;
    }
    Ok(options)
}

pub fn run(args: RunArgs) -> Result<()> {
    // First, so that a build without the viewer says so before any work.
    let viewer_choice = parse_viewer(&args.viewer)?;
    let format = args
        .format
        .as_deref()
        .map(|f| f.parse::<DatasetFormat>().map_err(|e| anyhow::anyhow!("--format {f}: {e}")))
        .transpose()?;
    let reader_options = reader_options(&args)?;
    let dataset = open_dataset(&args.dataset, format, &reader_options)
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
    // After the dataset and config loaded: a spawned viewer should not open for a failing run.
    let mut viewer = open_viewer(&viewer_choice, &args)?;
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
    let go = |hooks: &mut dyn RunObserver| match &args.resume {
        Some(dir) => s3slam_slam::resume(dataset.as_ref(), dir, &resume_overrides, hooks),
        None => s3slam_slam::run(dataset.as_ref(), &cfg, &out, hooks),
    };
    let summary = match viewer.as_mut() {
        Some(v) => go(&mut TeeObserver(&mut observer, v)),
        None => go(&mut observer),
    }
    .context("SLAM run failed")?;
    drop(observer);
    print_summary(&summary);
    super::report::after_run(
        &out,
        &s3slam_report::RunSource::folder(&args.dataset, format, &reader_options),
        dataset.as_ref(),
    );
    if let Some(v) = viewer {
        finish_viewer(v)?;
        if let ViewerChoice::Save(path) = &viewer_choice {
            println!("viewer recording {} (open it with `rerun {}`)", path.display(), path.display());
        }
    }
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

#[cfg(test)]
mod tests {
    use super::*;

    fn args(v: &[&str]) -> Vec<String> {
        v.iter().map(|s| s.to_string()).collect()
    }

    #[test]
    fn viewer_modes_parse_and_mistakes_are_explained() {
        assert_eq!(parse_viewer(&args(&["off"])).unwrap(), ViewerChoice::Off);
        let err = |v: &[&str]| format!("{:#}", parse_viewer(&args(v)).unwrap_err());
        assert!(err(&["save"]).contains("needs a file name"));
        assert!(err(&["spawn", "data/tum"]).contains("put it before --viewer"));
        assert!(err(&["web"]).contains("expected spawn, save FILE.rrd or off"));
        if cfg!(feature = "viewer") {
            assert_eq!(parse_viewer(&args(&["spawn"])).unwrap(), ViewerChoice::Spawn);
            assert_eq!(parse_viewer(&args(&["save", "x.rrd"])).unwrap(), ViewerChoice::Save("x.rrd".into()));
        } else {
            assert!(err(&["spawn"]).contains("--features viewer"));
            assert!(err(&["save", "x.rrd"]).contains("--features viewer"));
        }
    }
}
