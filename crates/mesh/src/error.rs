//! The mesh crate's one error type (marching cubes, colouring, culling, ray casting).

use s3slam_math::MeshDefect;

/// What can go wrong when building or querying mesh geometry.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum MeshError {
    /// The input mesh is malformed (bad index, non-finite vertex, wrong colour count).
    #[error("invalid mesh: {0}")]
    InvalidMesh(#[from] MeshDefect),
    /// The operation needs at least one triangle.
    #[error("mesh has no faces")]
    NoFaces,
    /// Mesh extraction cannot run on this grid or configuration (bad box, voxel size, chunk size,
    /// camera, or a grid too large to index); the message names the value and the problem.
    #[error("mesh extraction: {0}")]
    InvalidMeshing(String),
}
