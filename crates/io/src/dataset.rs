//! The one interface every RGB-D source implements (readers, and the synthesiser's in-memory sequences).

use crate::{Frame, IoError};
use s3slam_math::PinholeCamera;

/// A random-access RGB-D sequence.
pub trait Dataset: Send + Sync {
    /// Short human-readable name (format and folder), for logs.
    fn name(&self) -> String;
    /// Number of frames.
    fn len(&self) -> usize;
    /// True if the sequence has no frames.
    fn is_empty(&self) -> bool {
        self.len() == 0
    }
    /// The camera of every frame (after any resize or crop the reader applies).
    fn camera(&self) -> PinholeCamera;
    /// Decodes frame `index`.
    fn frame(&self, index: usize) -> Result<Frame, IoError>;
    /// Things the reader noticed and recovered from when opening (for example a trajectory longer
    /// than the image list); already logged with `tracing::warn!`.
    fn notes(&self) -> Vec<String> {
        Vec::new()
    }
}
