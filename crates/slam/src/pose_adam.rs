//! Adam on a pose's right se(3) increment (paper appendix A; docs/model.md §Optimisation): T = T₀·exp(ξ),
//! with separate learning rates for the translation part ρ and the rotation part φ, re-anchored
//! (T₀ ← T, ξ ← 0) after each frame.
//!
//! The renderer returns g = ∂L/∂δ for a right perturbation of the pose it was given,
//! T·exp(δ). Since T₀·exp(ξ + dξ) ≈ T₀·exp(ξ)·exp(Jr(ξ)·dξ), the gradient in ξ is Jr(ξ)ᵀ·g.

use s3slam_math::{Se3, So3, Tangent6};

/// `pose` with its rotation projected onto SO(3) (the orthonormal polar factor, by Newton steps
/// R ← (R + R⁻ᵀ)/2, which converge quadratically). Pose products in f64 leave SO(3) by rounding,
/// ground-truth files can be off by 1e-4 (7-Scenes), and the constant-velocity product
/// T₁·T₀⁻¹·T₁ — whose inverse is a transpose — multiplies the scale error by about 1 + √2 per
/// frame: unprojected, a 7-Scenes run's rotations shrank by 2 % within 7 frames, and tracking
/// compensated the shrunken scene by pushing the camera forward. A degenerate (non-invertible)
/// matrix, possible only from non-finite input, is returned unchanged for the caller's finiteness check.
pub fn reorthonormalize(pose: &Se3) -> Se3 {
    // The math crate's constructor is the one projection onto SO(3) (SVD polar factor).
    Se3::new(So3::from_matrix_unchecked(pose.rotation.matrix()), pose.translation)
}

/// Adam hyper-parameters for a pose.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PoseAdamParams {
    /// Learning rate of the translation components.
    pub lr_trans: f64,
    /// Learning rate of the rotation components.
    pub lr_rot: f64,
    /// First-moment decay.
    pub beta1: f64,
    /// Second-moment decay.
    pub beta2: f64,
    /// Denominator guard.
    pub eps: f64,
}

impl PoseAdamParams {
    /// The paper's settings (docs/model.md §Optimisation) with the given learning rates.
    pub fn new(lr_trans: f64, lr_rot: f64) -> Self {
        Self { lr_trans, lr_rot, beta1: 0.9, beta2: 0.99, eps: 1e-8 }
    }
}

/// The optimisation state of one pose.
#[derive(Clone, Debug, PartialEq)]
pub struct PoseAdam {
    anchor: Se3,
    xi: Tangent6,
    m: Tangent6,
    v: Tangent6,
    steps: u32,
}

impl PoseAdam {
    /// Starts at `anchor` (re-orthonormalised) with ξ = 0 and fresh moments.
    pub fn new(anchor: Se3) -> Self {
        Self {
            anchor: reorthonormalize(&anchor),
            xi: Tangent6::zeros(),
            m: Tangent6::zeros(),
            v: Tangent6::zeros(),
            steps: 0,
        }
    }

    /// The current pose T₀·exp(ξ).
    pub fn pose(&self) -> Se3 {
        self.anchor * Se3::exp(&self.xi)
    }

    /// The current increment ξ.
    pub fn xi(&self) -> &Tangent6 {
        &self.xi
    }

    /// One Adam step from `grad_right` = ∂L/∂δ at T·exp(δ), δ = 0. Non-finite gradients are ignored
    /// (the step is skipped) so one bad batch cannot poison the pose; returns false then.
    pub fn step(&mut self, grad_right: &Tangent6, p: &PoseAdamParams) -> bool {
        if !grad_right.iter().all(|g| g.is_finite()) {
            return false;
        }
        let g = Se3::right_jacobian(&self.xi).transpose() * grad_right;
        self.steps += 1;
        let t = self.steps as i32;
        let bc1 = 1.0 - p.beta1.powi(t);
        let bc2 = 1.0 - p.beta2.powi(t);
        for i in 0..6 {
            self.m[i] = p.beta1 * self.m[i] + (1.0 - p.beta1) * g[i];
            self.v[i] = p.beta2 * self.v[i] + (1.0 - p.beta2) * g[i] * g[i];
            let lr = if i < 3 { p.lr_trans } else { p.lr_rot };
            let m_hat = self.m[i] / bc1;
            let v_hat = self.v[i] / bc2;
            self.xi[i] -= lr * m_hat / (v_hat.sqrt() + p.eps);
        }
        true
    }

    /// Sets the increment directly (used to restore the best pose seen).
    pub fn set_pose(&mut self, pose: Se3) {
        self.anchor = reorthonormalize(&pose);
        self.xi = Tangent6::zeros();
    }

    /// Folds ξ into the anchor and resets the moments (after a frame's optimisation).
    pub fn reanchor(&mut self) {
        *self = Self::new(self.pose());
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use s3slam_math::Mat3;
    use s3slam_math::{So3, Vec3};

    use crate::test_support::{grad_right_fd, pose_well as loss};

    fn orthonormality_error(p: &Se3) -> f64 {
        let r = *p.rotation.matrix();
        (r.transpose() * r - Mat3::identity()).abs().max()
    }

    #[test]
    fn reorthonormalize_projects_a_scaled_rotation_and_keeps_a_proper_one() {
        let rot = So3::exp(&Vec3::new(0.3, -0.2, 0.5));
        let proper = Se3::new(rot, Vec3::new(1.0, 2.0, 3.0));
        let same = reorthonormalize(&proper);
        assert!((same.rotation.matrix() - rot.matrix()).abs().max() < 1e-15);
        assert_eq!(same.translation, proper.translation);
        // A long chain of compositions (what constant velocity does every frame) stays on SO(3).
        let mut chain = proper;
        for _ in 0..1000 {
            chain = reorthonormalize(&(chain * proper));
        }
        assert!(orthonormality_error(&chain) < 1e-14, "{:e}", orthonormality_error(&chain));
    }

    #[test]
    fn converges_to_a_target_pose() {
        let target = Se3::new(So3::exp(&Vec3::new(0.05, -0.03, 0.08)), Vec3::new(0.04, -0.02, 0.03));
        let mut opt = PoseAdam::new(Se3::identity());
        let p = PoseAdamParams::new(0.005, 0.005);
        let start = loss(&opt.pose(), &target);
        for _ in 0..200 {
            let g = grad_right_fd(&opt.pose(), &target);
            assert!(opt.step(&g, &p));
        }
        let end = loss(&opt.pose(), &target);
        assert!(end < 1e-3 * start, "{start} -> {end}");
    }

    #[test]
    fn first_step_moves_each_component_by_its_lr() {
        // Adam's first step is lr·sign(g) (up to ε): translation and rotation use their own rates.
        let mut opt = PoseAdam::new(Se3::identity());
        let p = PoseAdamParams::new(0.01, 0.002);
        assert!(opt.step(&Tangent6::new(3.0, -1.0, 0.5, 2.0, -4.0, 1.0), &p));
        let xi = opt.xi();
        let expected = [-0.01, 0.01, -0.01, -0.002, 0.002, -0.002];
        for i in 0..6 {
            assert!((xi[i] - expected[i]).abs() < 1e-9, "{i}: {}", xi[i]);
        }
    }

    #[test]
    fn non_finite_gradient_is_skipped_and_reanchor_keeps_the_pose() {
        let mut opt = PoseAdam::new(Se3::identity());
        let p = PoseAdamParams::new(0.01, 0.01);
        assert!(!opt.step(&Tangent6::new(f64::NAN, 0.0, 0.0, 0.0, 0.0, 0.0), &p));
        assert_eq!(opt.xi(), &Tangent6::zeros());
        assert!(opt.step(&Tangent6::new(1.0, 1.0, 1.0, 1.0, 1.0, 1.0), &p));
        let before = opt.pose();
        opt.reanchor();
        assert_eq!(opt.xi(), &Tangent6::zeros());
        let after = opt.pose();
        assert!((before.translation - after.translation).norm() < 1e-15);
    }
}
