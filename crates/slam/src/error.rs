//! The slam crate's one error type (docs/model.md §Engineering rules): every variant says what input was
//! wrong and where.

use std::path::PathBuf;

/// Errors of configuration, the per-frame pipeline and the run folder.
#[derive(Debug, thiserror::Error)]
pub enum SlamError {
    /// A config file or `--set` override that cannot be read, parsed or applied.
    #[error("{source_name}: {msg}")]
    Config {
        /// The preset file, or `--set KEY=VALUE` for an override.
        source_name: String,
        /// What is wrong.
        msg: String,
    },
    /// A key that no config section has (typo or stale preset).
    #[error("{source_name}: unknown config key `{key}`; known keys here: {known}")]
    UnknownKey {
        /// The preset file, or `--set KEY=VALUE` for an override.
        source_name: String,
        /// The dotted key as given.
        key: String,
        /// The keys valid at that level, comma separated.
        known: String,
    },
    /// A config value outside its valid range (checked after loading).
    #[error("config: `{key}` = {value}: {msg}")]
    InvalidValue {
        /// Dotted key.
        key: String,
        /// The value, as text.
        value: String,
        /// Why it is invalid.
        msg: String,
    },
    /// The OS refused a file operation on the run folder or a config file.
    #[error("{path}: {source}")]
    Os {
        /// The file or folder.
        path: PathBuf,
        /// The underlying error.
        #[source]
        source: std::io::Error,
    },
    /// A dataset frame could not be read.
    #[error(transparent)]
    Io(#[from] s3slam_io::IoError),
    /// Geometry failed (bad intrinsics, degenerate alignment).
    #[error(transparent)]
    Math(#[from] s3slam_math::MathError),
    /// The dataset has no frame that can start the map.
    #[error("{dataset}: {msg}")]
    BadSequence {
        /// The dataset's name.
        dataset: String,
        /// What is wrong.
        msg: String,
    },
    /// The scene model (field, renderer, mesher) reported an error.
    #[error("{stage}: {source}")]
    Model {
        /// The stage that failed (for example `mapping`, `mesh extraction`).
        stage: &'static str,
        /// The underlying error (a plain message where there is no error value).
        #[source]
        source: Box<dyn std::error::Error + Send + Sync>,
    },
    /// A run folder that cannot be resumed (missing or corrupt state, another dataset).
    #[error("resume {path}: {msg}")]
    Resume {
        /// The state file or run folder.
        path: PathBuf,
        /// What is wrong.
        msg: String,
    },
    /// A loss or pose became NaN or infinite: the optimisation diverged.
    #[error("frame {frame}: non-finite {what}")]
    NonFinite {
        /// Frame index in the stream.
        frame: usize,
        /// What went non-finite.
        what: &'static str,
    },
}

impl SlamError {
    /// Wraps an OS error with its path.
    pub fn os(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Self::Os { path: path.into(), source }
    }

    /// An error from the scene model at `stage`: an error value (kept as the source) or a message.
    pub fn model(stage: &'static str, err: impl Into<Box<dyn std::error::Error + Send + Sync>>) -> Self {
        Self::Model { stage, source: err.into() }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::error::Error as _;

    #[test]
    fn a_model_error_keeps_its_source_and_its_text() {
        let inner = std::io::Error::other("disk full");
        let e = SlamError::model("checkpoint", inner);
        assert_eq!(e.to_string(), "checkpoint: disk full");
        let source = e.source().expect("the source is kept");
        assert!(source.downcast_ref::<std::io::Error>().is_some(), "{source:?}");
        // A plain message still works and reads the same.
        assert_eq!(SlamError::model("resume", format!("{}: no state", "a/b")).to_string(), "resume: a/b: no state");
    }
}
