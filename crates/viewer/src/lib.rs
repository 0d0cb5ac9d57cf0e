//! Live viewer for s3slam runs (behind the `viewer` cargo feature): a [`s3slam_slam::RunObserver`]
//! that logs a run to Rerun — camera frustum and images per frame, estimated and ground-truth
//! trajectories, keyframes, the mesh every N frames, and rendered versus input colour and depth —
//! to a spawned viewer or to an `.rrd` file (headless).
//!
//! Rerun (about 440 crates) is behind this crate's `rerun` feature, off by default, so that
//! `cargo build/test --workspace` never compiles it; the CLI's `viewer` feature turns it on.
//! Without it only the conversions in [`convert`] are built (and tested).

pub mod convert;
#[cfg(feature = "rerun")]
mod observer;

#[cfg(feature = "rerun")]
pub use observer::{RerunObserver, ViewerError, ViewerOptions, ViewerSink};

/// The Rerun release this crate is written against (the last one that builds on Rust 1.95); a
/// spawned viewer must be the same version.
pub const RERUN_VERSION: &str = "0.36.3";
