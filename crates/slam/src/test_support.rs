//! Test helpers shared by the slam crate's unit tests (compiled only for tests).

use s3slam_math::{Se3, Tangent6};

/// L(T) = ½‖log(T_target⁻¹·T)‖², whose right-perturbation gradient at T is
/// Jr(e)⁻ᵀ·e ≈ e for small e = log(T_target⁻¹·T); tests use the finite difference for exactness.
pub fn pose_well(t: &Se3, target: &Se3) -> f64 {
    0.5 * (target.inverse() * *t).log().norm_squared()
}

/// Central-difference gradient of [`pose_well`] with respect to a right perturbation of `t`.
pub fn grad_right_fd(t: &Se3, target: &Se3) -> Tangent6 {
    let h = 1e-6;
    let mut g = Tangent6::zeros();
    for i in 0..6 {
        let mut d = Tangent6::zeros();
        d[i] = h;
        g[i] = (pose_well(&(*t * Se3::exp(&d)), target) - pose_well(&(*t * Se3::exp(&-d)), target)) / (2.0 * h);
    }
    g
}

/// A 40×30 depth map's limits in 8-pixel blocks, with one pixel without depth (its block has no minimum).
pub fn depth_limit(seed: f32) -> s3slam_mesh::DepthLimit {
    let depth: Vec<f32> = (0..40 * 30).map(|i| if i == 5 { 0.0 } else { 1.0 + seed + (i % 7) as f32 * 0.1 }).collect();
    s3slam_mesh::DepthLimit::from_depth(&depth, 40, 30, 8, 10.0).expect("a valid depth map")
}

/// The error of a test model asked for something it does not model (geometry, checkpoints).
pub fn not_modelled(model: &'static str, what: &str) -> crate::SlamError {
    crate::SlamError::model("test model", format!("{model} models a pose loss only, no {what}"))
}

/// [`crate::model::SceneQuery`] for a test model with a pose loss and no scene: no parameters, no
/// buffers or phases, and every geometric query an error saying so.
macro_rules! scene_query_without_geometry {
    ($model:ty) => {
        impl $crate::model::SceneQuery for $model {
            fn param_count(&self) -> usize {
                0
            }
            fn param_bytes(&self) -> usize {
                0
            }
            fn query_sdf_m(&self, _: &[[f32; 3]], _: &mut [f32]) -> Result<(), $crate::SlamError> {
                Err($crate::test_support::not_modelled(stringify!($model), "SDF"))
            }
            fn query_rgb(&self, _: &[[f32; 3]], _: &mut [[f32; 3]]) -> Result<(), $crate::SlamError> {
                Err($crate::test_support::not_modelled(stringify!($model), "colour"))
            }
            fn query_point_grads(
                &self,
                _: &[[f32; 3]],
                _: &mut [$crate::model::PointSample],
            ) -> Result<(), $crate::SlamError> {
                Err($crate::test_support::not_modelled(stringify!($model), "SDF"))
            }
            fn render_view(
                &self,
                _: &s3slam_math::PinholeCamera,
                _: &s3slam_math::Se3,
            ) -> Result<s3slam_render::RenderedView, $crate::SlamError> {
                Err($crate::test_support::not_modelled(stringify!($model), "images"))
            }
            fn memory_bytes(&self) -> Vec<(&'static str, usize)> {
                Vec::new()
            }
            fn phase_times_s(&self) -> Vec<(&'static str, f64)> {
                Vec::new()
            }
        }
    };
}
pub(crate) use scene_query_without_geometry;
