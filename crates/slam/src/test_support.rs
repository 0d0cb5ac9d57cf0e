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
