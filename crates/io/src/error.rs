//! The io crate's one error type. Every variant names the file it is about.

use std::path::PathBuf;

/// Errors from reading or writing datasets, trajectories and meshes.
#[derive(Debug, thiserror::Error)]
pub enum IoError {
    /// The OS refused (missing file, permissions, disk full).
    #[error("{path}: {source}")]
    Os {
        /// The file or folder.
        path: PathBuf,
        /// The underlying error.
        #[source]
        source: std::io::Error,
    },
    /// A text file has a line that cannot be parsed.
    #[error("{path}:{line}: {msg}")]
    Parse {
        /// The file.
        path: PathBuf,
        /// 1-based line number.
        line: usize,
        /// What is wrong.
        msg: String,
    },
    /// An image could not be decoded, or has the wrong kind or size.
    #[error("{path}: bad image: {msg}")]
    Image {
        /// The image file.
        path: PathBuf,
        /// What is wrong.
        msg: String,
    },
    /// A folder does not have the layout of the expected (or any known) dataset format.
    #[error("{path}: {msg}")]
    Layout {
        /// The folder.
        path: PathBuf,
        /// What is missing or unexpected.
        msg: String,
    },
    /// A pose that is NaN/inf where the format does not allow it, or not a rigid transform.
    #[error("{path}:{line}: bad pose: {msg}")]
    BadPose {
        /// The file.
        path: PathBuf,
        /// 1-based line number (0 when the file holds a single pose).
        line: usize,
        /// What is wrong.
        msg: String,
    },
    /// A PLY file that is malformed or uses something this reader does not support.
    #[error("{path}: PLY: {msg}")]
    Ply {
        /// The PLY file.
        path: PathBuf,
        /// What is wrong or unsupported.
        msg: String,
    },
    /// A file or sequence that holds nothing usable.
    #[error("{path}: empty: {what}")]
    Empty {
        /// The file or folder.
        path: PathBuf,
        /// What is missing.
        what: String,
    },
    /// The background frame decoder could not start, or stopped before delivering every frame.
    #[error("background frame decoder: {msg}")]
    Decoder {
        /// What happened.
        msg: String,
    },
    /// A frame index past the end of the sequence.
    #[error("frame {index} out of range: the sequence has {len} frames")]
    FrameOutOfRange {
        /// Requested index.
        index: usize,
        /// Sequence length.
        len: usize,
    },
}

impl IoError {
    /// True for an error that concerns one frame's files only (missing, unreadable or corrupt
    /// image, a bad pose file), after which a pipeline may skip that frame and go on; false for
    /// errors of the sequence itself (layout, nothing in it, the decoder thread, an index past
    /// the end).
    pub fn is_frame_local(&self) -> bool {
        matches!(self, Self::Os { .. } | Self::Parse { .. } | Self::Image { .. } | Self::BadPose { .. })
    }

    /// Wraps an OS error with the path it concerns.
    pub fn os(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Self::Os { path: path.into(), source }
    }
}
