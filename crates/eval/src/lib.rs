//! Evaluation of SLAM outputs from files (docs/model.md §Evaluation): trajectory accuracy (ATE, RPE, TUM
//! benchmark definitions), reconstruction accuracy (Acc, Comp, Comp ratio, F-score on area-uniform surface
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
pub use ate::{AteReport, compute_ate};
pub use cull::{CullOptions, CullRule, CulledMesh, cull_mesh};
pub use depth_views::{DepthViewOptions, DepthViewsResult, depth_l1_views};
pub use error::EvalError;
pub use image_metrics::{DepthL1, DepthL1Pixels, depth_l1, psnr, psnr_f32};
pub use mesh_eval::{MeshEvalFileOptions, MeshEvalOptions, MeshEvalReport, eval_mesh_files, evaluate_meshes};
pub use point_metrics::{FScore, PointMetrics, point_metrics};
pub use rpe::{RpeDelta, RpeReport, compute_rpe};
pub use sampling::sample_surface;
pub use stats::ErrorStats;
pub use trajectory_eval::{
    TrajectoryEvalOptions, TrajectoryEvalReport, TrajectoryEvalSummary, eval_ate_files, evaluate_trajectories,
};
