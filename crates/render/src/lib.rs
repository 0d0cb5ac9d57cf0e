//! Ray sampling, SDF→weight volume rendering, the four RGB-D losses and the fused ray-batch
//! forward/backward shared by tracking and mapping (paper §4, eq. (3)–(5);
//! docs/model.md §Sampling and rendering, §Losses, §Optimisation, §Tracking, §Performance model), plus
//! rendering colour and depth images from a field. The `bench` feature adds the `s3slam bench render`
//! measurement.

pub mod analytic;
pub mod batch;
#[cfg(feature = "bench")]
pub mod bench;
pub mod composite;
pub mod config;
pub mod error;
pub mod field_api;
pub mod neural;
pub mod real;
pub mod sampling;
pub mod synthetic;
pub mod view;

pub use analytic::AnalyticField;
pub use batch::{BatchKernel, LossReport, Mode, PhaseTimes, PoseLoss, RayBatch, pixel_dir_cam};
#[cfg(feature = "bench")]
pub use bench::{BenchConfig, BenchReport, bench_iteration};
pub use config::{LossWeights, RenderConfig};
pub use error::RenderError;
pub use field_api::{FieldSamples, GradNeeds, RenderField};
pub use real::Real;
pub use view::{ImageRenderConfig, RenderedView, render_image};
