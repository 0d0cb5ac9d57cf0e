//! Closed-form rigid (optionally similarity) alignment of corresponding point sets: Horn (1987)
//! via the SVD form of Umeyama (1991), as the TUM benchmark's `evaluate_ate` uses for ATE.

use crate::{Mat3, MathError, Se3, So3, Vec3};

/// The transform that maps the `source` points onto the `target` points: `target ≈ s·R·source + t`.
#[derive(Clone, Copy, Debug)]
pub struct RigidAlignment {
    /// `target_from_source` (rotation and translation; the translation includes the scale).
    pub target_from_source: Se3,
    /// Scale `s`: 1 for a rigid alignment.
    pub scale: f64,
}

impl RigidAlignment {
    /// Applies the alignment to a source point.
    pub fn apply(&self, p: &Vec3) -> Vec3 {
        self.target_from_source.rotation.rotate(p) * self.scale + self.target_from_source.translation
    }
}

/// Least-squares alignment of `source` onto `target` (same length, ≥ 3 pairs, finite).
/// With `with_scale = false` this is the rigid Horn alignment used by ATE; with `true`, Umeyama's
/// similarity (for monocular comparisons).
pub fn align_rigid(source: &[Vec3], target: &[Vec3], with_scale: bool) -> Result<RigidAlignment, MathError> {
    if source.len() != target.len() {
        return Err(MathError::LengthMismatch(source.len(), target.len()));
    }
    let n = source.len();
    if n < 3 {
        return Err(MathError::TooFewPoints(n));
    }
    if source.iter().chain(target.iter()).any(|p| p.iter().any(|x| !x.is_finite())) {
        return Err(MathError::NonFinite { what: "alignment points" });
    }
    let inv_n = 1.0 / n as f64;
    let mu_s: Vec3 = source.iter().sum::<Vec3>() * inv_n;
    let mu_t: Vec3 = target.iter().sum::<Vec3>() * inv_n;
    let mut cov = Mat3::zeros();
    let mut var_s = 0.0;
    for (s, t) in source.iter().zip(target) {
        let ds = s - mu_s;
        cov += (t - mu_t) * ds.transpose();
        var_s += ds.norm_squared();
    }
    cov *= inv_n;
    var_s *= inv_n;
    let svd = cov.svd(true, true);
    let (Some(u), Some(v_t)) = (svd.u, svd.v_t) else {
        return Err(MathError::NonFinite { what: "alignment SVD" });
    };
    // Reflection guard: flip the smallest singular direction if det(U Vᵀ) < 0.
    let mut d = Mat3::identity();
    if (u * v_t).determinant() < 0.0 {
        d[(2, 2)] = -1.0;
    }
    let r = u * d * v_t;
    let scale =
        if with_scale && var_s > 0.0 { (svd.singular_values.component_mul(&d.diagonal())).sum() / var_s } else { 1.0 };
    let t = mu_t - r * mu_s * scale;
    Ok(RigidAlignment { target_from_source: Se3::new(So3::from_matrix_unchecked(&r), t), scale })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{Rng, Tangent6};
    use proptest::prelude::*;

    proptest! {
        #[test]
        fn recovers_a_known_transform_exactly(seed in 0u64..1000, with_scale in any::<bool>()) {
            let mut rng = Rng::new(seed);
            let xi = Tangent6::from_fn(|i, _| if i < 3 { rng.uniform_f64(-3.0, 3.0) } else { rng.uniform_f64(-1.5, 1.5) });
            let truth = Se3::exp(&xi);
            let s_true = if with_scale { rng.uniform_f64(0.5, 2.0) } else { 1.0 };
            let src: Vec<Vec3> = (0..20).map(|_| Vec3::new(rng.uniform_f64(-2.0, 2.0), rng.uniform_f64(-2.0, 2.0), rng.uniform_f64(-2.0, 2.0))).collect();
            let dst: Vec<Vec3> = src.iter().map(|p| truth.rotation.rotate(p) * s_true + truth.translation).collect();
            let a = align_rigid(&src, &dst, with_scale).unwrap();
            prop_assert!((a.target_from_source.to_matrix4() - truth.to_matrix4()).abs().max() < 1e-9);
            prop_assert!((a.scale - s_true).abs() < 1e-9);
            for (s, d) in src.iter().zip(&dst) {
                prop_assert!((a.apply(s) - d).norm() < 1e-9);
            }
        }
    }

    #[test]
    fn rejects_degenerate_input() {
        let p = vec![Vec3::zeros(); 2];
        assert!(matches!(align_rigid(&p, &p, false), Err(MathError::TooFewPoints(2))));
        let q = vec![Vec3::zeros(); 3];
        assert!(matches!(align_rigid(&q, &p, false), Err(MathError::LengthMismatch(3, 2))));
        let mut r = vec![Vec3::zeros(); 3];
        r[1].x = f64::NAN;
        assert!(align_rigid(&r, &q, false).is_err());
    }

    #[test]
    fn planar_points_do_not_reflect() {
        // Coplanar points leave one singular value at zero: the result must still be a rotation.
        let src: Vec<Vec3> = (0..10).map(|i| Vec3::new(i as f64, (i * i) as f64 * 0.1, 0.0)).collect();
        let a = align_rigid(&src, &src, false).unwrap();
        assert!((a.target_from_source.rotation.matrix().determinant() - 1.0).abs() < 1e-12);
        assert!(a.target_from_source.log().norm() < 1e-9);
    }
}
