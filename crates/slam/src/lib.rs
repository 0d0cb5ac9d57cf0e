//! The S3-SLAM system (paper §5; docs/model.md): configuration, the step core [`Slam`] and its
//! parts (tracking, keyframe selection and storage, the hierarchical ray sampler, hierarchical
//! bundle adjustment, meshing), the session loop over a dataset, and the run folder it writes.
//!
//! The flow of one frame: [`session`] reads it and calls [`Slam::step`], which runs
//! [`tracker`] → [`keyframe`] → [`mapper`] on the scene [`model`]; at the end the session writes
//! the [`run_folder`].

pub mod config;
pub mod config_doc;
pub mod depth_filter;
pub mod error;
pub mod intensity;
pub mod keyframe;
pub mod loop_closure;
pub mod mapper;
pub mod meshing;
pub mod model;
pub mod neural;
pub mod observer;
pub mod pose_adam;
pub mod pose_gn;
pub mod records;
pub mod refinement;
pub mod resume;
pub mod rolling_shutter;
pub mod run_folder;
pub mod sampler;
pub mod scene;
pub mod session;
pub mod slam;
pub mod submaps;
pub mod surface_voxels;
pub mod tracker;

#[cfg(test)]
mod test_support;

pub use config::{SceneBounds, SlamConfig};
pub use error::SlamError;
pub use keyframe::{
    Keyframe, KeyframeReason, KeyframeSelector, KeyframeStore, RayBudget, StoredRay, reprojection_overlap,
};
pub use model::{PassLoss, PassMode, PointSample, SceneModel, SceneQuery, SlotLoss};
pub use neural::NeuralModel;
pub use observer::{FrameData, FrameProgress, LiveView, NullObserver, RunObserver, TeeObserver};
pub use records::{RunMetrics, RunSummary};
pub use run_folder::{RunFolder, SavedRun, SavedSubmap};
pub use session::{resume, run, run_with_model};
pub use slam::{KeyframePose, ModelFactory, Slam, StepOutcome};
pub use tracker::FrameFlag;
