//! Errors of the geometry crate.

/// What can go wrong in geometry: degenerate or non-finite input.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum MathError {
    /// A matrix or vector contained NaN or infinity.
    #[error("non-finite value in {what}")]
    NonFinite { what: &'static str },
    /// A 3×3 block that should be a rotation is not orthonormal with det +1.
    #[error("not a rotation matrix (|RᵀR − I| = {orthogonality_error:.3e}, det = {det:.6})")]
    NotARotation { orthogonality_error: f64, det: f64 },
    /// The bottom row of a homogeneous transform is not [0 0 0 1].
    #[error("bottom row of a rigid transform is not [0 0 0 1]")]
    BadBottomRow,
    /// Alignment needs at least 3 non-collinear point pairs.
    #[error("alignment needs at least 3 point pairs, got {0}")]
    TooFewPoints(usize),
    /// Point sets of different length.
    #[error("point sets differ in length: {0} vs {1}")]
    LengthMismatch(usize, usize),
    /// Camera intrinsics that cannot project (non-positive focal length, zero size).
    #[error("invalid camera intrinsics: {0}")]
    BadIntrinsics(String),
}
