//! Meshes from fields and meshes as geometry: marching cubes with colouring (DESIGN §4.10),
//! BVH ray casting of triangle meshes (synthesiser, Depth L1, culling).

pub mod error;
pub mod raycast;

pub use error::MeshError;
pub use raycast::{MeshRaycaster, RayHit};
