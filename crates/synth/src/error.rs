//! The synthesiser's one error type.

use std::path::PathBuf;

/// What can go wrong while building scenes, rendering or writing sequences.
#[derive(Debug, thiserror::Error)]
pub enum SynthError {
    /// Reading a mesh or trajectory, or a dataset frame, failed.
    #[error(transparent)]
    Io(#[from] s3slam_io::IoError),
    /// The mesh cannot be ray cast (malformed, or no faces).
    #[error("{path}: {source}")]
    Mesh {
        /// The mesh file, or `<procedural>` for a built-in scene.
        path: PathBuf,
        /// The underlying problem.
        #[source]
        source: s3slam_mesh::MeshError,
    },
    /// A camera, frame range or noise parameter that cannot work.
    #[error("bad synthesis options: {0}")]
    BadOptions(String),
    /// A frame needed for a layout lacks a ground-truth pose.
    #[error("frame {index} has no ground-truth pose, but the {layout} layout stores one per frame")]
    MissingPose {
        /// Frame index in the source dataset.
        index: usize,
        /// The layout being written.
        layout: &'static str,
    },
    /// Encoding or writing an output file failed.
    #[error("{path}: {msg}")]
    Write {
        /// The output file or folder.
        path: PathBuf,
        /// What failed.
        msg: String,
    },
}

impl SynthError {
    pub(crate) fn write(path: impl Into<PathBuf>, err: impl std::fmt::Display) -> Self {
        Self::Write { path: path.into(), msg: err.to_string() }
    }
}
