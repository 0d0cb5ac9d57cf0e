//! Evaluation of SLAM outputs from files (DESIGN §5): trajectory accuracy (ATE, RPE, TUM benchmark
//! definitions), reconstruction accuracy (Acc, Comp, Comp ratio, F-score on area-uniform surface
//! samples; Depth L1 over virtual views, NICE-SLAM's protocol; frustum and occlusion culling), and
//! image metrics for rendered views (PSNR, depth L1). It judges any system: it reads only files.

pub mod associate;
pub mod ate;
pub mod cull;
pub mod depth_views;
pub mod error;
pub mod image_metrics;
pub mod mesh_eval;
pub mod point_metrics;
pub mod rpe;
pub mod sampling;
pub mod stats;
pub mod trajectory_eval;

pub use associate::associate;
pub use ate::{compute_ate, AteReport};
pub use error::EvalError;
pub use rpe::{compute_rpe, RpeDelta, RpeReport};
pub use stats::ErrorStats;
pub use trajectory_eval::{eval_ate_files, evaluate_trajectories, TrajectoryEvalOptions, TrajectoryEvalReport, TrajectoryEvalSummary};
pub use cull::{cull_mesh, CullOptions, CullRule, CulledMesh};
pub use point_metrics::{point_metrics, FScore, PointMetrics};
pub use sampling::sample_surface;
pub use depth_views::{depth_l1_views, DepthViewOptions, DepthViewsResult};
pub use image_metrics::{depth_l1, psnr, psnr_f32, DepthL1, DepthL1Pixels};
pub use mesh_eval::{eval_mesh_files, evaluate_meshes, MeshEvalFileOptions, MeshEvalOptions, MeshEvalReport};
