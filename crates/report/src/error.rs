//! The report crate's one error type (docs/model.md §Engineering rules): every variant names the file and the
//! problem.

use std::path::PathBuf;

/// Errors while reading a run folder or writing its report.
#[derive(Debug, thiserror::Error)]
pub enum ReportError {
    /// The OS refused to read or write a file.
    #[error("{path}: {source}")]
    Os {
        /// The file or folder.
        path: PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
    /// A run-folder file that exists but cannot be understood.
    #[error("{path}: {msg}")]
    BadFile {
        /// The file.
        path: PathBuf,
        /// What is wrong with it.
        msg: String,
    },
    /// A required run-folder file is missing.
    #[error("{path}: missing (is this a run folder written by `s3slam run` or `s3slam demo`?)")]
    Missing {
        /// The file expected.
        path: PathBuf,
    },
    /// Drawing or encoding a plot failed.
    #[error("plot {path}: {msg}")]
    Plot {
        /// The PNG being drawn.
        path: PathBuf,
        /// What failed.
        msg: String,
    },
    /// Loading the saved field, rendering or evaluating failed.
    #[error("{what}: {msg}")]
    Stage {
        /// The stage (e.g. "loading the saved run").
        what: String,
        /// The underlying error's text.
        msg: String,
    },
}

impl ReportError {
    /// An OS error on `path`.
    pub fn os(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Self::Os { path: path.into(), source }
    }

    /// A malformed file.
    pub fn bad(path: impl Into<PathBuf>, msg: impl Into<String>) -> Self {
        Self::BadFile { path: path.into(), msg: msg.into() }
    }

    /// A failing stage.
    pub fn stage(what: impl Into<String>, err: impl std::fmt::Display) -> Self {
        Self::Stage { what: what.into(), msg: err.to_string() }
    }
}
