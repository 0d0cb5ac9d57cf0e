//! Geometry and numerics shared by every stage: SE(3)/SO(3) Lie algebra (pose parametrisation of
//! paper §5.1/§5.3, docs/model.md §Optimisation), the pinhole camera and its rays
//! (docs/model.md §Sampling and rendering), boxes, rigid alignment for ATE (Horn 1987), triangle meshes,
//! trajectories, pose-graph optimisation for loop closure (docs/model.md §Loop closure) and a seeded RNG
//! (docs/model.md §Engineering rules).

pub mod align;
pub mod bbox;
pub mod camera;
pub mod error;
pub mod lie;
pub mod pose_graph;
pub mod rng;
pub mod trajectory;
pub mod trimesh;

pub use align::{RigidAlignment, align_rigid};
pub use bbox::Aabb;
pub use camera::PinholeCamera;
pub use error::MathError;
pub use lie::{Se3, So3, Tangent6, hat, vee};
pub use pose_graph::{PoseEdge, PoseGraph, PoseGraphError, PoseGraphOptions, PoseGraphReport};
pub use rng::Rng;
pub use trajectory::{StampedPose, Trajectory};
pub use trimesh::{MeshDefect, TriMesh};

/// Double-precision 3-vector (pose algebra and evaluation use f64, docs/model.md §Conventions).
pub type Vec3 = nalgebra::Vector3<f64>;
/// Double-precision 3×3 matrix.
pub type Mat3 = nalgebra::Matrix3<f64>;
/// Double-precision 4×4 matrix.
pub type Mat4 = nalgebra::Matrix4<f64>;
/// Double-precision 6×6 matrix (SE(3) adjoints and Jacobians).
pub type Mat6 = nalgebra::Matrix6<f64>;
