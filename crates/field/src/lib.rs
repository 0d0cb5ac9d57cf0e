//! The neural field of S3-SLAM on the CPU (paper §3, docs/model.md §Encoding, §Decoders, §Optimisation,
//! §Performance model): multi-resolution sparse tri-plane encodings, tiny MLP decoders, Adam (lazy on the
//! tables), safetensors checkpoints, and fused chunk forward/backward kernels with runtime AVX-512 / AVX2
//! dispatch. The `bench` feature adds the `s3slam bench field` measurement.
//!
//! Renderer loop, per thread:
//! ```no_run
//! # use s3slam_field::*;
//! # fn demo(field: &Field, points: &[[f32; 3]], d_sdf: &[f32], d_rgb: &[[f32; 3]]) -> Result<(), FieldError> {
//! let mut scratch = FieldScratch::new();
//! let mut grads = field.new_grads();
//! let mut d_points = vec![[0.0f32; 3]; points.len()];
//! field.forward(points, &mut scratch, BackwardNeeds::ALL);
//! // ... render with scratch.sdf(), scratch.rgb(), scratch.inside(); compute d_sdf, d_rgb ...
//! field.backward(&mut scratch, d_sdf, d_rgb, Some(&mut grads), Some(&mut d_points))?;
//! # Ok(()) }
//! ```
//! Then merge the per-thread [`FieldGrads`] in a fixed order and call [`FieldOptimizer::step`].

// Kernels index several parallel arrays by the same loop variable, by design.
#![allow(clippy::needless_range_loop, clippy::too_many_arguments)]

pub mod adam;
#[cfg(feature = "bench")]
pub mod bench;
pub mod checkpoint;
pub mod config;
pub mod encoding;
pub mod error;
pub mod field;
pub mod grads;
mod hugemem;
pub mod mlp;
pub mod simd;

pub use adam::{FieldOptimizer, TableAdamMode};
pub use checkpoint::{Checkpoint, load_checkpoint, save_checkpoint};
pub use config::{EncodingLayout, FieldConfig, HIDDEN, LevelInfo};
pub use encoding::TriPlaneEncoding;
pub use error::FieldError;
pub use field::{BackwardNeeds, Field, FieldScratch, RefGrads, RefSample};
pub use grads::{FieldGrads, GradShape};
pub use mlp::{Mlp, OutputActivation};
pub use simd::{Isa, TILE};

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests;
