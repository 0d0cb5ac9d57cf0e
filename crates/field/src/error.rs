//! Errors of the neural field crate (docs/model.md §Engineering rules: one `thiserror` enum per library
//! crate).

use std::path::PathBuf;

/// What can go wrong when building, running, optimising or (de)serialising a field.
#[derive(Debug, thiserror::Error)]
pub enum FieldError {
    /// A configuration value is out of its valid range.
    #[error("invalid field config: {0}")]
    BadConfig(String),
    /// The scene box is not finite, inverted or of zero size.
    #[error("invalid scene box: {0}")]
    BadSceneBox(String),
    /// Slices passed to a kernel disagree in length with the forward pass they refer to.
    #[error("length mismatch in {what}: expected {expected}, got {got}")]
    LengthMismatch { what: &'static str, expected: usize, got: usize },
    /// `backward` asked for a gradient the preceding `forward` did not prepare.
    #[error("backward asked for {0} gradients, but forward was not run with them in `BackwardNeeds`")]
    NotPrepared(&'static str),
    /// A two-pass forward's calls came out of order (e.g. a backward before the colour pass).
    #[error("field call out of order: {0}")]
    OutOfOrder(&'static str),
    /// Gradients or optimiser state built for a different field layout.
    #[error("incompatible {what}: built for a field with a different layout")]
    Incompatible { what: &'static str },
    /// A gradient handed to the optimiser was NaN or infinite; the step was not applied.
    #[error("non-finite field gradient: optimiser step refused, parameters unchanged")]
    NonFiniteGradient,
    /// File system error while reading or writing a checkpoint.
    #[error("checkpoint {path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    /// A checkpoint that is truncated, malformed, or from a different configuration.
    #[error("checkpoint {path}: {problem}")]
    Checkpoint { path: PathBuf, problem: String },
}
