//! Command-line interface: one subcommand per stage of the data flow (ARCHITECTURE.md).

use clap::{Args, Parser, Subcommand, ValueEnum};
use std::path::PathBuf;

/// Dense RGB-D SLAM with a sparse tri-plane neural field (S3-SLAM), on the CPU.
#[derive(Parser, Debug)]
#[command(name = "s3slam", version, about, long_about = None, propagate_version = true)]
pub struct Cli {
    /// More log output (-v debug, -vv trace). RUST_LOG overrides.
    #[arg(short, long, action = clap::ArgAction::Count, global = true)]
    pub verbose: u8,
    /// Only warnings and errors.
    #[arg(short, long, global = true)]
    pub quiet: bool,
    /// Worker threads (default: all cores). Results do not depend on it.
    #[arg(long, global = true)]
    pub threads: Option<usize>,
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Subcommand, Debug)]
pub enum Command {
    /// Run SLAM on an RGB-D sequence folder and write a self-describing run folder.
    Run(RunArgs),
    /// Render the built-in synthetic scene, run SLAM on it and evaluate the result.
    Demo(DemoArgs),
    /// Evaluate trajectories or meshes (of any system) against ground truth.
    #[command(subcommand)]
    Eval(EvalCommand),
    /// Extract a coloured mesh from a saved field checkpoint.
    Mesh(MeshArgs),
    /// Render a synthetic RGB-D sequence from a mesh (or the built-in scene) along a trajectory.
    Synth(SynthArgs),
    /// Render colour and depth images from a saved field at given poses.
    Render(RenderArgs),
    /// Benchmarks that print numbers.
    #[command(subcommand)]
    Bench(BenchCommand),
    /// (Re)write a run folder's plots, rendered-vs-input mosaic and report.md from its files.
    Report(ReportArgs),
    /// Print every numeric metric of two run folders side by side, with differences.
    Compare(CompareArgs),
    /// Print the resolved configuration as TOML, or the reference of every config key.
    Config(ConfigArgs),
}

#[derive(Args, Debug)]
pub struct RunArgs {
    /// Dataset folder (TUM, Replica, ScanNet export or 7-Scenes layout; detected automatically).
    pub dataset: PathBuf,
    /// Dataset format, when detection is not wanted: tum, replica, scannet, 7scenes.
    #[arg(long)]
    pub format: Option<String>,
    /// Preset TOML that overrides defaults (see configs/).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Override one config value, e.g. --set tracking.iters=20 (repeatable).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub overrides: Vec<String>,
    /// Output folder (default: runs/<dataset name>-<time>).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Keep poses at ground truth: mapping only (no tracking).
    #[arg(long)]
    pub gt_poses: bool,
    /// Process at most this many frames.
    #[arg(long)]
    pub max_frames: Option<usize>,
    /// TUM camera (fr1, fr2, fr3) when the folder name does not say (e.g. renamed or custom TUM-layout data).
    #[arg(long, value_name = "CAMERA")]
    pub tum_camera: Option<String>,
    /// Pixels cut from every side of ScanNet frames (default 10, as the peers do).
    #[arg(long, value_name = "PX")]
    pub scannet_crop_px: Option<u32>,
    /// No progress bar.
    #[arg(long)]
    pub no_progress: bool,
    /// Continue the run folder DIR from its resume state (written when Ctrl-C stopped it, and every
    /// run.checkpoint_every_keyframes keyframes, so also after a crash), on the same dataset, with
    /// the run's own config (plus any --set and --max-frames); results equal an uninterrupted run's.
    #[arg(long, value_name = "DIR", conflicts_with_all = ["config", "out", "gt_poses"])]
    pub resume: Option<PathBuf>,
    /// Live viewer: `spawn` (starts Rerun's viewer), `save FILE.rrd` (headless recording, open it
    /// later with `rerun FILE.rrd`) or `off`. Needs a build with `--features viewer`.
    #[arg(long, num_args = 1..=2, value_names = ["MODE", "FILE"], default_value = "off")]
    pub viewer: Vec<String>,
    /// Viewer: trajectories, keyframes, live mesh and rendered views every N frames.
    #[arg(long, value_name = "N", default_value_t = 10)]
    pub viewer_every: usize,
    /// Viewer: voxel of the live mesh in metres (0: no live mesh; the final mesh is always shown).
    #[arg(long, value_name = "METRES", default_value_t = 0.05)]
    pub viewer_mesh_voxel: f64,
    /// Viewer: render colour and depth at 1/S of the input resolution (0: no rendered views).
    #[arg(long, value_name = "S", default_value_t = 4)]
    pub viewer_render_downscale: u32,
    /// Viewer: log the input images at every S-th pixel (1: full resolution, larger recordings).
    #[arg(long, value_name = "S", default_value_t = 2)]
    pub viewer_image_stride: u32,
}

#[derive(Args, Debug)]
pub struct DemoArgs {
    /// Output folder.
    #[arg(long, default_value = "runs/demo")]
    pub out: PathBuf,
    /// Number of frames of the built-in sequence.
    #[arg(long, default_value_t = 60)]
    pub frames: usize,
    /// Use the `paper` preset (the paper's tracker and schedule) instead of `fast` (several times slower).
    #[arg(long)]
    pub paper: bool,
    /// Depth views for the Depth L1 metric (NICE-SLAM uses 1000; fewer keep the demo quick).
    #[arg(long, default_value_t = 100)]
    pub depth_views: usize,
    /// Override one config value (repeatable).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub overrides: Vec<String>,
    /// No progress bar.
    #[arg(long)]
    pub no_progress: bool,
}

#[derive(Subcommand, Debug)]
pub enum EvalCommand {
    /// ATE (Horn alignment, no scale) and RPE between two trajectories (TUM or 16-float lines).
    Ate(EvalAteArgs),
    /// Accuracy, completion, completion ratio, F-score and Depth L1 between two meshes.
    Mesh(EvalMeshArgs),
}

#[derive(Args, Debug)]
pub struct EvalAteArgs {
    /// Ground-truth trajectory.
    #[arg(long)]
    pub gt: PathBuf,
    /// Estimated trajectory.
    #[arg(long)]
    pub est: PathBuf,
    /// Maximum timestamp difference for association, in seconds.
    #[arg(long, default_value_t = 0.02)]
    pub max_diff: f64,
    /// RPE frame delta.
    #[arg(long, default_value_t = 1)]
    pub rpe_delta: usize,
    /// Print one JSON object instead of a table.
    #[arg(long)]
    pub json: bool,
}

#[derive(Clone, Copy, Debug, ValueEnum, PartialEq, Eq)]
pub enum CullingArg {
    /// No culling.
    None,
    /// NICE-SLAM frustum culling.
    Frustum,
    /// Frustum + occlusion (Co-SLAM's evaluation; S3-SLAM's tables).
    Occlusion,
}

#[derive(Args, Debug)]
pub struct EvalMeshArgs {
    /// Ground-truth mesh (PLY).
    #[arg(long)]
    pub gt: PathBuf,
    /// Reconstructed mesh (PLY).
    #[arg(long)]
    pub rec: PathBuf,
    /// Trajectory to cull both meshes against (TUM or 16-float lines).
    #[arg(long)]
    pub cull_traj: Option<PathBuf>,
    /// Culling rule (default: frustum when --cull-traj is given, else none).
    #[arg(long, value_enum)]
    pub culling: Option<CullingArg>,
    /// Camera for culling as "w,h,fx,fy,cx,cy" (default: Replica 1200,680,600,600,599.5,339.5).
    #[arg(long)]
    pub intrinsics: Option<String>,
    /// Surface samples per mesh.
    #[arg(long, default_value_t = 200_000)]
    pub samples: usize,
    /// Random virtual views for Depth L1 (0 to skip).
    #[arg(long, default_value_t = 1000)]
    pub depth_views: usize,
    /// Seed for sampling and views.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Print one JSON object instead of a table.
    #[arg(long)]
    pub json: bool,
}

#[derive(Args, Debug)]
pub struct MeshArgs {
    /// Field checkpoint (field.safetensors of a run folder).
    #[arg(long)]
    pub checkpoint: PathBuf,
    /// Marching-cubes voxel size in metres.
    #[arg(long, default_value_t = 0.02)]
    pub voxel: f64,
    /// Output PLY (default: mesh.ply next to the checkpoint).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Mesh only near surfaces some frame measured (`mesh.measured_surfaces_only`; the run must have
    /// saved its surface voxels).
    #[arg(long)]
    pub measured_surfaces_only: bool,
    /// Drop connected pieces of the mesh smaller than this many square metres (`mesh.min_component_area_m2`;
    /// default: the run's setting); 0 keeps every piece.
    #[arg(long, value_name = "M2")]
    pub min_component_area: Option<f64>,
}

#[derive(Clone, Copy, Debug, ValueEnum, PartialEq, Eq)]
pub enum LayoutArg {
    /// NICE-SLAM Replica layout.
    Replica,
    /// TUM RGB-D layout.
    Tum,
    /// 7-Scenes layout.
    #[value(name = "7scenes")]
    SevenScenes,
}

#[derive(Clone, Copy, Debug, ValueEnum, PartialEq, Eq)]
pub enum SceneArg {
    /// The furnished 6 x 5 x 3 m room of the demo (300 frames by default).
    Room,
    /// A 30.4 x 15.2 m office floor: eight furnished rooms, doors and a corridor, and a 2000-frame
    /// walk through every room back to its start (a loop). Two rooms are identical copies.
    Floor,
}

#[derive(Args, Debug)]
pub struct SynthArgs {
    /// Mesh to render (PLY with vertex colours); default: the built-in --scene.
    #[arg(long, conflicts_with = "scene")]
    pub mesh: Option<PathBuf>,
    /// Built-in scene to render when no --mesh is given; its ground-truth mesh is written as
    /// gt_mesh.ply next to the frames.
    #[arg(long, value_enum, default_value = "room")]
    pub scene: SceneArg,
    /// Trajectory (Replica traj.txt, TUM groundtruth); default: the built-in scene's own path.
    #[arg(long)]
    pub traj: Option<PathBuf>,
    /// First frame of the trajectory to render.
    #[arg(long, default_value_t = 0)]
    pub first: usize,
    /// Number of frames to render (default: all of the trajectory; the room's path 300, the floor's 2000).
    #[arg(long)]
    pub frames: Option<usize>,
    /// Output layout.
    #[arg(long, value_enum, default_value = "replica")]
    pub layout: LayoutArg,
    /// Camera "w,h,fx,fy,cx,cy" (default: Replica's for --mesh, the built-in one otherwise).
    #[arg(long)]
    pub intrinsics: Option<String>,
    /// Apply the depth-noise model.
    #[arg(long)]
    pub noise: bool,
    /// Add a fast yaw/pitch look-around to the trajectory (peaks 1.26 and 1.10 rad/s, like a
    /// hand-held roll/pitch/yaw sequence); positions unchanged, no motion blur.
    #[arg(long)]
    pub fast_rotation: bool,
    /// Motion-blur the colour over an exposure of this many milliseconds (5 renders averaged per
    /// frame; depth stays sharp). 30 is a typical indoor exposure.
    #[arg(long, value_name = "MS")]
    pub motion_blur_ms: Option<f64>,
    /// Render through a rolling shutter: rows are exposed top to bottom over this many
    /// milliseconds while the camera moves, colour and depth alike (33: over a whole 30 Hz frame
    /// interval). The ground-truth pose is the middle row's.
    #[arg(long, value_name = "MS")]
    pub rolling_shutter_ms: Option<f64>,
    /// Seed for the scene and the noise.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Output folder.
    #[arg(long)]
    pub out: PathBuf,
}

#[derive(Args, Debug)]
pub struct RenderArgs {
    /// Field checkpoint.
    #[arg(long)]
    pub checkpoint: PathBuf,
    /// Pose as "tx ty tz qx qy qz qw" (world_from_cam, TUM order).
    #[arg(long, conflicts_with = "traj")]
    pub pose: Option<String>,
    /// Trajectory file to take poses from.
    #[arg(long)]
    pub traj: Option<PathBuf>,
    /// Frame indices of --traj to render (comma-separated; default: 0).
    #[arg(long, value_delimiter = ',')]
    pub frame: Vec<usize>,
    /// Camera "w,h,fx,fy,cx,cy" (default: the run's camera from config.toml next to the checkpoint).
    #[arg(long)]
    pub intrinsics: Option<String>,
    /// Output folder for PNGs.
    #[arg(long, default_value = "render")]
    pub out: PathBuf,
}

#[derive(Subcommand, Debug)]
pub enum BenchCommand {
    /// Field kernels: samples/s for forward, mapping and tracking passes; lazy-Adam step time.
    Field(BenchArgs),
    /// Dataset decoding cost per frame.
    Io(BenchIoArgs),
    /// Tracking and mapping iterations at paper settings, per phase.
    Slam(BenchArgs),
    /// End to end: SLAM on fixed workloads (the 7-Scenes sample, office0 rendered by `synth`);
    /// median time per frame, first frame, tracking/mapping split, ATE, FMA peak.
    Run(BenchRunArgs),
}

/// Which workloads `bench run` runs.
#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub enum BenchWorkload {
    /// Both.
    All,
    /// The first frames of the shared 7-Scenes redkitchen sample, `7scenes` preset.
    #[value(name = "7scenes")]
    Redkitchen,
    /// Replica office0 rendered from its mesh along its trajectory, `replica` preset.
    Office0,
}

#[derive(Args, Debug)]
pub struct BenchRunArgs {
    /// Workload.
    #[arg(long, value_enum, default_value = "all")]
    pub workload: BenchWorkload,
    /// Frames per workload.
    #[arg(long, default_value_t = 100)]
    pub frames: usize,
    /// Preset or TOML file instead of each workload's default preset.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Override one config value (repeatable).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub overrides: Vec<String>,
    /// Shared data folder (default: $S3SLAM_DATA, else ../shared/data).
    #[arg(long)]
    pub data: Option<PathBuf>,
    /// Where the run folders (and the rendered office0 frames, kept for the next run) go.
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// One JSON object per workload.
    #[arg(long)]
    pub json: bool,
    /// No progress bar.
    #[arg(long)]
    pub no_progress: bool,
}

#[derive(Args, Debug)]
pub struct BenchArgs {
    /// Print one JSON object (per thread count) instead of a table.
    #[arg(long)]
    pub json: bool,
}

#[derive(Args, Debug)]
pub struct BenchIoArgs {
    /// Dataset folder (default: the shared 7-Scenes redkitchen sample).
    pub dataset: Option<PathBuf>,
    /// Frames to decode.
    #[arg(long, default_value_t = 30)]
    pub frames: usize,
    /// Print JSON.
    #[arg(long)]
    pub json: bool,
}

#[derive(Args, Debug)]
pub struct ConfigArgs {
    /// Preset: a built-in name (replica, scannet, tum, 7scenes, fast) or a TOML file.
    #[arg(long, visible_alias = "config", conflicts_with = "reference")]
    pub preset: Option<PathBuf>,
    /// Override one config value, e.g. --set tracking.iters=20 (repeatable).
    #[arg(long = "set", value_name = "KEY=VALUE", conflicts_with = "reference")]
    pub overrides: Vec<String>,
    /// Print the Markdown reference of every key (type, default, preset values, description).
    #[arg(long)]
    pub reference: bool,
}

#[derive(Args, Debug)]
pub struct ReportArgs {
    /// Run folder (written by `s3slam run` or `s3slam demo`).
    pub run_dir: PathBuf,
    /// Keyframes in the rendered-vs-input mosaic (0: no rendering).
    #[arg(long, default_value_t = 4)]
    pub keyframes: usize,
}

#[derive(Args, Debug)]
pub struct CompareArgs {
    /// First run folder (A).
    pub run_a: PathBuf,
    /// Second run folder (B); differences are B − A.
    pub run_b: PathBuf,
    /// Print one JSON object instead of a table.
    #[arg(long)]
    pub json: bool,
}
