//! Meshes from fields and meshes as geometry: marching cubes with colouring (docs/model.md §Meshing),
//! free-space carving of the result and dropping its small components, BVH ray casting of triangle
//! meshes (synthesiser, Depth L1, culling).

pub mod carve;
pub mod components;
pub mod error;
pub mod grid;
pub mod marching_cubes;
mod mc_table;
pub mod observed;
pub mod raycast;

pub use carve::{DepthView, FacingView, carve_back_faces, carve_free_space, drop_faces_at, seen_through};
pub use components::drop_small_components;
pub use error::MeshError;
pub use grid::MeshGrid;
pub use marching_cubes::{
    ColorBatchFn, MeshingConfig, MeshingStats, ObservedFn, SdfBatchFn, extract_mesh, extract_mesh_with_stats,
};
pub use observed::{DepthLimit, ObservedGrid, ObservedView, observed_by_frusta, observed_by_views};
pub use raycast::{MeshRaycaster, RayHit};
