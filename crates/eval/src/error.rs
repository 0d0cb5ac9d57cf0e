//! The eval crate's one error type: bad files, too little overlap, unusable meshes or options.

use s3slam_io::IoError;
use s3slam_math::MathError;
use s3slam_mesh::MeshError;

/// Everything that can stop an evaluation.
#[derive(Debug, thiserror::Error)]
pub enum EvalError {
    /// Reading a trajectory or mesh file failed (the message names the file and line).
    #[error(transparent)]
    Io(#[from] IoError),
    /// Geometry failed (alignment of degenerate point sets, bad intrinsics).
    #[error("{what}: {source}")]
    Math {
        /// What was being computed.
        what: String,
        /// The underlying error.
        #[source]
        source: MathError,
    },
    /// Ray casting could not be set up for a mesh.
    #[error("{what}: {source}")]
    Raycast {
        /// Which mesh.
        what: String,
        /// The underlying error.
        #[source]
        source: MeshError,
    },
    /// Too few pose pairs survive timestamp association.
    #[error(
        "only {matched} of {n_est} estimated poses match a ground-truth pose within {max_diff_s} s (need at least {needed}); check the files, the clocks and the offset"
    )]
    TooFewMatches {
        /// Matched pairs.
        matched: usize,
        /// Poses in the estimate.
        n_est: usize,
        /// The association window used.
        max_diff_s: f64,
        /// Minimum required.
        needed: usize,
    },
    /// A trajectory that cannot be associated: duplicate or non-finite timestamps, or no poses.
    #[error("{what}: {msg}")]
    BadTrajectory {
        /// Which trajectory (its file, or "ground truth"/"estimate").
        what: String,
        /// What is wrong.
        msg: String,
    },
    /// A mesh that cannot be evaluated: empty, zero area, NaN vertices, bad indices.
    #[error("{what}: {msg}")]
    BadMesh {
        /// Which mesh (its file, or "ground truth"/"reconstruction").
        what: String,
        /// What is wrong.
        msg: String,
    },
    /// Two images or arrays that must have the same size do not.
    #[error("{what}: sizes differ ({a} vs {b})")]
    SizeMismatch {
        /// What was compared.
        what: String,
        /// First size.
        a: usize,
        /// Second size.
        b: usize,
    },
    /// An option value that cannot work.
    #[error("invalid evaluation option: {0}")]
    BadOption(String),
    /// Nothing to average over (no valid pixels, no RPE pairs, no views).
    #[error("nothing to evaluate: {0}")]
    Nothing(String),
}

impl EvalError {
    /// Wraps a geometry error with what was being computed.
    pub fn math(what: impl Into<String>, source: MathError) -> Self {
        Self::Math { what: what.into(), source }
    }

    /// A mesh problem.
    pub fn bad_mesh(what: impl Into<String>, msg: impl Into<String>) -> Self {
        Self::BadMesh { what: what.into(), msg: msg.into() }
    }
}
