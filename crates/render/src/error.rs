//! Errors of the rendering crate: bad configuration, malformed ray batches, non-finite results,
//! and image file output.

use std::path::PathBuf;

/// Everything that can go wrong in sampling, rendering, losses and image output.
#[derive(Debug, thiserror::Error)]
pub enum RenderError {
    /// A configuration value outside its domain.
    #[error("invalid render config: {0}")]
    BadConfig(String),
    /// A ray batch with no rays.
    #[error("ray batch is empty")]
    EmptyBatch,
    /// The structure-of-arrays fields of a ray batch disagree in length.
    #[error("ray batch fields differ in length: {what} has {got} entries, expected {expected}")]
    BatchLength { what: &'static str, got: usize, expected: usize },
    /// A ray refers to a pose that was not passed.
    #[error("ray {ray} uses pose index {index}, but only {num_poses} poses were given")]
    PoseIndex { ray: usize, index: u32, num_poses: usize },
    /// A ray direction that is not finite or does not have z = 1.
    #[error("ray {ray} has direction {dir:?}: directions must be finite with z = 1")]
    BadDirection { ray: usize, dir: [f32; 3] },
    /// A colour target outside [0, 1] or non-finite.
    #[error("ray {ray} has colour target {rgb:?}: expected finite values in [0, 1]")]
    BadColour { ray: usize, rgb: [f32; 3] },
    /// A pose with NaN or infinite entries.
    #[error("pose {index} is not finite")]
    NonFinitePose { index: usize },
    /// A gradient output buffer of the wrong size.
    #[error("pose gradient buffer has {got} entries for {expected} poses")]
    PoseGradLength { got: usize, expected: usize },
    /// The field produced values that made the loss NaN or infinite.
    #[error("loss is not finite ({term} = {value}); the field or its inputs contain NaN/inf")]
    NonFiniteLoss { term: &'static str, value: f64 },
    /// Two images that should be compared have different sizes.
    #[error("image sizes differ: {0} vs {1} pixels")]
    ImageSize(usize, usize),
    /// Writing an image file failed.
    #[error("cannot write image {path}: {source}")]
    ImageWrite { path: PathBuf, source: image::ImageError },
    /// An error reported by the neural field.
    #[error("field: {0}")]
    Field(#[from] s3slam_field::FieldError),
}
