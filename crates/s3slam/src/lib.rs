//! Dense RGB-D SLAM in your own loop: the library API of s3slam, an implementation of S3-SLAM
//! (Zhang et al., ECCV 2024, "Sparse Tri-plane Encoding for Neural Implicit SLAM"; the model is in
//! docs/model.md, the files in docs/formats.md).
//!
//! Feed frames one at a time to a [`Slam`] and read the pose back; mesh or render the map whenever
//! you like; [`Slam::save`] writes a run folder that every `s3slam` command reads, and
//! [`Slam::resume`] continues it.
//!
//! ```
//! use s3slam::{Frame, PinholeCamera, Slam};
//!
//! # fn main() -> Result<(), s3slam::SlamError> {
//! // A small camera and a quick configuration (the `fast` preset with fewer iterations).
//! let camera = PinholeCamera::new(80, 60, 65.6, 65.6, 39.5, 29.5)?;
//! let overrides = ["mapping.first_frame_iters=20", "mapping.iters=2", "tracking.iters=2", "mesh.voxel_m=0.1"];
//! let config = s3slam::load_config(Some("fast"), &overrides.map(String::from))?;
//! let mut slam = Slam::new(config, camera)?;
//! for index in 0..3 {
//!     // Your frames: colour, depth in metres (0 or NaN where there is none), a timestamp.
//!     let frame = Frame {
//!         index,
//!         timestamp: index as f64 / 30.0,
//!         width: 80,
//!         height: 60,
//!         rgb: vec![[120, 100, 80]; 80 * 60],
//!         depth_m: (0..80 * 60).map(|i| 1.5 + (i % 80) as f32 * 0.01).collect(),
//!         world_from_cam_gt: None,
//!     };
//!     let outcome = slam.step(&frame)?;
//!     println!("frame {index}: pose {:?}, keyframe {:?}", outcome.world_from_cam, outcome.keyframe);
//! }
//! assert_eq!(slam.trajectory().len(), 3);
//! let mesh = slam.mesh(0.1)?;
//! println!("{} vertices, {} faces", mesh.num_vertices(), mesh.num_faces());
//! # Ok(())
//! # }
//! ```
//!
//! To run over a dataset folder instead, [`open_dataset`] reads TUM RGB-D, Replica, ScanNet and
//! 7-Scenes folders as downloaded (`examples/run_dataset.rs`).
//!
//! The surface is small on purpose: what is re-exported here is the API; the `s3slam-*` crates
//! behind it are internals that may change.

pub use s3slam_io::{Dataset, Frame};
pub use s3slam_math::{PinholeCamera, Se3, So3, StampedPose, Trajectory, TriMesh, Vec3};
pub use s3slam_render::RenderedView;
pub use s3slam_slam::meshing::SceneMesh;
pub use s3slam_slam::{
    FrameFlag, KeyframePose, KeyframeReason, RunFolder, RunMetrics, SavedRun, Slam, SlamConfig, SlamError, StepOutcome,
};

/// Evaluation with the field's standard protocols (ATE/RPE, mesh Accuracy/Completion/ratio,
/// Depth L1), as `s3slam eval` computes them.
pub mod eval {
    pub use s3slam_eval::*;
}

/// The defaults, then `preset` (a built-in preset name — `replica`, `scannet`, `tum`, `7scenes`,
/// `fast` — or a TOML file), then `overrides` (`KEY=VALUE`, as `s3slam run --set`).
///
/// ```
/// let config = s3slam::load_config(Some("tum"), &["tracking.iters=20".to_string()]).unwrap();
/// assert_eq!(config.tracking.iters, 20);
/// assert!(s3slam::load_config(Some("no-such-preset"), &[]).is_err());
/// ```
pub fn load_config(preset: Option<&str>, overrides: &[String]) -> Result<SlamConfig, SlamError> {
    s3slam_slam::config::load_preset(preset, overrides)
}

/// The dataset folder at `path`, its format (TUM, Replica, ScanNet export, 7-Scenes) detected from
/// its files, read with the default reader options.
pub fn open_dataset(path: &std::path::Path) -> Result<Box<dyn Dataset>, SlamError> {
    Ok(s3slam_io::open_dataset(path, None, &s3slam_io::ReaderOptions::default())?)
}
