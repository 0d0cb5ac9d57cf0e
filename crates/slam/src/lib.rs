//! The S3-SLAM loop (paper §5, docs/model.md §Tracking, §Keyframes, §Mapping; docs/formats.md §Run folder):
//! configuration, tracking, keyframe selection and storage, the hierarchical ray sampler, hierarchical bundle
//! adjustment, and the per-frame pipeline that writes a self-describing run folder.

pub mod config;
pub mod config_doc;
pub mod error;
pub mod keyframe;
pub mod mapper;
pub mod model;
pub mod neural;
pub mod pipeline;
pub mod pose_adam;
pub mod report;
pub mod resume;
pub mod sampler;
pub mod saved;
pub mod scene;
pub mod tracker;

#[cfg(test)]
mod test_support;

pub use config::{SceneBounds, SlamConfig};
pub use error::SlamError;
pub use keyframe::{Keyframe, KeyframeStore, StoredRay, reprojection_overlap};
pub use model::{PassLoss, PassMode, SceneModel, SlotLoss};
pub use neural::NeuralModel;
pub use pipeline::{ModelFactory, resume, run, run_with_model};
pub use report::{
    FrameData, FrameProgress, KeyframePose, LiveRequest, LiveView, NullObserver, RenderedFrame, RunMetrics,
    RunObserver, RunSummary, TeeObserver,
};
pub use tracker::FrameFlag;
