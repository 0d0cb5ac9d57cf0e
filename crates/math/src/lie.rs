//! SO(3) and SE(3): exp/log maps, composition, inverse, adjoint and right Jacobians.
//!
//! Tangent ordering is ξ = [ρ; φ] (translation part first, rotation second). A pose is optimised
//! as `T = T₀ · exp(ξ)` (docs/model.md §Conventions): the increment sits on the right, in the camera frame.
//! The right Jacobian `Jr(ξ)` satisfies `exp(ξ + δ) ≈ exp(ξ) · exp(Jr(ξ) δ)`.

use crate::{Mat3, Mat4, Mat6, MathError, Vec3};
use nalgebra::{Matrix3, Matrix4, Rotation3, UnitQuaternion, Vector6};

/// se(3) tangent vector [ρ (translation); φ (rotation)].
pub type Tangent6 = Vector6<f64>;

/// How far from orthonormal (max |RᵀR − I| entry, and |det − 1|) a stored rotation may be.
/// Dataset pose files are printed with few digits: 7-Scenes' are off by ~1e-4, so 1e-4 is too strict;
/// 1e-2 still rejects anything that is not meant to be a rotation.
pub const ROTATION_TOLERANCE: f64 = 1e-2;

/// Below this angle (rad) closed forms are replaced by Taylor series to avoid cancellation.
const SMALL_ANGLE: f64 = 1e-2;

/// Skew-symmetric matrix `[v]×` such that `[v]× w = v × w`.
pub fn hat(v: &Vec3) -> Mat3 {
    Matrix3::new(0.0, -v.z, v.y, v.z, 0.0, -v.x, -v.y, v.x, 0.0)
}

/// Inverse of [`hat`]: reads the axial vector of the skew part of `m`.
pub fn vee(m: &Mat3) -> Vec3 {
    Vec3::new(0.5 * (m[(2, 1)] - m[(1, 2)]), 0.5 * (m[(0, 2)] - m[(2, 0)]), 0.5 * (m[(1, 0)] - m[(0, 1)]))
}

/// A rotation, stored as an orthonormal matrix with determinant +1.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct So3 {
    mat: Mat3,
}

impl Default for So3 {
    fn default() -> Self {
        Self::identity()
    }
}

impl So3 {
    /// The identity rotation.
    pub fn identity() -> Self {
        Self { mat: Mat3::identity() }
    }

    /// Accepts `m` if it is a finite rotation to within [`ROTATION_TOLERANCE`], then
    /// re-orthonormalises it.
    pub fn from_matrix(m: &Mat3) -> Result<Self, MathError> {
        if m.iter().any(|x| !x.is_finite()) {
            return Err(MathError::NonFinite { what: "rotation matrix" });
        }
        let orthogonality_error = (m.transpose() * m - Mat3::identity()).abs().max();
        let det = m.determinant();
        if orthogonality_error > ROTATION_TOLERANCE || (det - 1.0).abs() > ROTATION_TOLERANCE {
            return Err(MathError::NotARotation { orthogonality_error, det });
        }
        Ok(Self::from_matrix_unchecked(m))
    }

    /// The nearest rotation to `m` (polar factor U·Vᵀ of its SVD, det +1); `m` must be close to a
    /// rotation. Pose files print few digits (7-Scenes' are off by ~1e-4): without this the error
    /// survives and compounds under composition (a constant-velocity product amplified it ~2.4× per frame).
    pub fn from_matrix_unchecked(m: &Mat3) -> Self {
        let svd = m.svd(true, true);
        if let (Some(u), Some(v_t)) = (svd.u, svd.v_t) {
            let mut d = Mat3::identity();
            if (u * v_t).determinant() < 0.0 {
                d[(2, 2)] = -1.0;
            }
            return Self { mat: u * d * v_t };
        }
        // SVD cannot fail on a finite 3×3 matrix; keep a defined answer anyway.
        let q = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(*m));
        Self { mat: *UnitQuaternion::new_normalize(*q.quaternion()).to_rotation_matrix().matrix() }
    }

    /// Keeps `m` bit for bit (no re-projection) after the checks of [`So3::from_matrix`], with a
    /// tolerance of 1e-9: for restoring a matrix saved from [`So3::matrix`], so that a resumed run
    /// continues from exactly the state it stopped in.
    pub fn from_matrix_exact(m: &Mat3) -> Result<Self, MathError> {
        if m.iter().any(|x| !x.is_finite()) {
            return Err(MathError::NonFinite { what: "rotation matrix" });
        }
        let orthogonality_error = (m.transpose() * m - Mat3::identity()).abs().max();
        let det = m.determinant();
        if orthogonality_error > 1e-9 || (det - 1.0).abs() > 1e-9 {
            return Err(MathError::NotARotation { orthogonality_error, det });
        }
        Ok(Self { mat: *m })
    }

    /// From a unit quaternion.
    pub fn from_quaternion(q: &UnitQuaternion<f64>) -> Self {
        Self { mat: *q.to_rotation_matrix().matrix() }
    }

    /// As a unit quaternion (w ≥ 0 not guaranteed).
    pub fn to_quaternion(&self) -> UnitQuaternion<f64> {
        UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(self.mat))
    }

    /// The rotation matrix.
    pub fn matrix(&self) -> &Mat3 {
        &self.mat
    }

    /// Rodrigues' formula: axis-angle vector φ to rotation.
    pub fn exp(phi: &Vec3) -> Self {
        let theta2 = phi.norm_squared();
        let theta = theta2.sqrt();
        let k = hat(phi);
        let (a, b) = if theta < SMALL_ANGLE {
            (1.0 - theta2 / 6.0 + theta2 * theta2 / 120.0, 0.5 - theta2 / 24.0 + theta2 * theta2 / 720.0)
        } else {
            (theta.sin() / theta, (1.0 - theta.cos()) / theta2)
        };
        Self { mat: Mat3::identity() + k * a + k * k * b }
    }

    /// Logarithm: rotation to axis-angle φ with |φ| ≤ π. Robust near 0 and π (via the quaternion).
    pub fn log(&self) -> Vec3 {
        let q = self.to_quaternion();
        let (mut w, mut v) = (q.w, q.imag());
        if w < 0.0 {
            w = -w;
            v = -v;
        }
        let s = v.norm();
        if s < 1e-12 {
            // 2·atan2(s, w)/s → 2/w as s → 0.
            return v * (2.0 / w);
        }
        v * (2.0 * s.atan2(w) / s)
    }

    /// Inverse rotation (transpose).
    pub fn inverse(&self) -> Self {
        Self { mat: self.mat.transpose() }
    }

    /// Rotates a vector.
    pub fn rotate(&self, v: &Vec3) -> Vec3 {
        self.mat * v
    }

    /// Rotation angle in radians, in [0, π].
    pub fn angle(&self) -> f64 {
        self.log().norm()
    }

    /// Left Jacobian of SO(3): `exp(φ + δ) ≈ exp(Jl(φ) δ) exp(φ)`.
    pub fn left_jacobian(phi: &Vec3) -> Mat3 {
        let theta2 = phi.norm_squared();
        let theta = theta2.sqrt();
        let k = hat(phi);
        let (a, b) = if theta < SMALL_ANGLE {
            (0.5 - theta2 / 24.0 + theta2 * theta2 / 720.0, 1.0 / 6.0 - theta2 / 120.0 + theta2 * theta2 / 5040.0)
        } else {
            ((1.0 - theta.cos()) / theta2, (theta - theta.sin()) / (theta2 * theta))
        };
        Mat3::identity() + k * a + k * k * b
    }

    /// Inverse of the left Jacobian of SO(3).
    pub fn left_jacobian_inverse(phi: &Vec3) -> Mat3 {
        let theta2 = phi.norm_squared();
        let theta = theta2.sqrt();
        let k = hat(phi);
        // (1/θ²)(1 − (θ/2)·cot(θ/2)), finite up to θ = π.
        let c = if theta < SMALL_ANGLE {
            1.0 / 12.0 + theta2 / 720.0 + theta2 * theta2 / 30240.0
        } else {
            let half = 0.5 * theta;
            (1.0 - half * half.cos() / half.sin()) / theta2
        };
        Mat3::identity() - k * 0.5 + k * k * c
    }

    /// Right Jacobian of SO(3): `exp(φ + δ) ≈ exp(φ) exp(Jr(φ) δ)`; equals `Jl(−φ)`.
    pub fn right_jacobian(phi: &Vec3) -> Mat3 {
        Self::left_jacobian(&-phi)
    }

    /// Inverse of the right Jacobian of SO(3).
    pub fn right_jacobian_inverse(phi: &Vec3) -> Mat3 {
        Self::left_jacobian_inverse(&-phi)
    }
}

impl std::ops::Mul for So3 {
    type Output = So3;
    fn mul(self, rhs: So3) -> So3 {
        So3 { mat: self.mat * rhs.mat }
    }
}

/// A rigid transform `b_from_a`: `p_b = R p_a + t`. Name values by their frames (`world_from_cam`).
#[derive(Clone, Copy, Debug, PartialEq, Default)]
pub struct Se3 {
    /// Rotation part.
    pub rotation: So3,
    /// Translation part, in metres.
    pub translation: Vec3,
}

impl Se3 {
    /// The identity transform.
    pub fn identity() -> Self {
        Self { rotation: So3::identity(), translation: Vec3::zeros() }
    }

    /// From parts.
    pub fn new(rotation: So3, translation: Vec3) -> Self {
        Self { rotation, translation }
    }

    /// From a homogeneous 4×4 matrix; rejects non-finite values, non-rotations and a bad bottom row.
    pub fn from_matrix4(m: &Mat4) -> Result<Self, MathError> {
        if m.iter().any(|x| !x.is_finite()) {
            return Err(MathError::NonFinite { what: "rigid transform" });
        }
        let bottom = [m[(3, 0)], m[(3, 1)], m[(3, 2)], m[(3, 3)]];
        if bottom.iter().zip([0.0, 0.0, 0.0, 1.0]).any(|(a, b)| (a - b).abs() > 1e-6) {
            return Err(MathError::BadBottomRow);
        }
        let r: Mat3 = m.fixed_view::<3, 3>(0, 0).into_owned();
        let t: Vec3 = m.fixed_view::<3, 1>(0, 3).into_owned();
        Ok(Self { rotation: So3::from_matrix(&r)?, translation: t })
    }

    /// From 16 row-major values (the Replica / 7-Scenes pose layout).
    pub fn from_row_major(v: &[f64; 16]) -> Result<Self, MathError> {
        Self::from_matrix4(&Matrix4::from_row_slice(v))
    }

    /// From a translation and a unit quaternion given as (qx, qy, qz, qw), the TUM order.
    /// The quaternion is normalised; a zero or non-finite quaternion is an error.
    pub fn from_tum(t: [f64; 3], q_xyzw: [f64; 4]) -> Result<Self, MathError> {
        if t.iter().chain(q_xyzw.iter()).any(|x| !x.is_finite()) {
            return Err(MathError::NonFinite { what: "TUM pose" });
        }
        let q = nalgebra::Quaternion::new(q_xyzw[3], q_xyzw[0], q_xyzw[1], q_xyzw[2]);
        if q.norm() < 1e-9 {
            return Err(MathError::NonFinite { what: "TUM pose quaternion (zero norm)" });
        }
        Ok(Self {
            rotation: So3::from_quaternion(&UnitQuaternion::from_quaternion(q)),
            translation: Vec3::new(t[0], t[1], t[2]),
        })
    }

    /// As translation and quaternion (qx, qy, qz, qw) with qw ≥ 0, the TUM order.
    pub fn to_tum(&self) -> ([f64; 3], [f64; 4]) {
        let q = self.rotation.to_quaternion();
        let s = if q.w < 0.0 { -1.0 } else { 1.0 };
        let t = self.translation;
        ([t.x, t.y, t.z], [s * q.i, s * q.j, s * q.k, s * q.w])
    }

    /// Homogeneous 4×4 matrix.
    pub fn to_matrix4(&self) -> Mat4 {
        let mut m = Mat4::identity();
        m.fixed_view_mut::<3, 3>(0, 0).copy_from(self.rotation.matrix());
        m.fixed_view_mut::<3, 1>(0, 3).copy_from(&self.translation);
        m
    }

    /// Inverse transform: `a_from_b` from `b_from_a`.
    pub fn inverse(&self) -> Self {
        let r_inv = self.rotation.inverse();
        Self { rotation: r_inv, translation: -(r_inv.rotate(&self.translation)) }
    }

    /// Applies the transform to a point.
    pub fn transform_point(&self, p: &Vec3) -> Vec3 {
        self.rotation.rotate(p) + self.translation
    }

    /// Applies only the rotation (to a direction).
    pub fn transform_vector(&self, v: &Vec3) -> Vec3 {
        self.rotation.rotate(v)
    }

    /// True when every entry is finite.
    pub fn is_finite(&self) -> bool {
        self.rotation.matrix().iter().chain(self.translation.iter()).all(|x| x.is_finite())
    }

    /// Exponential map se(3) → SE(3), with ξ = [ρ; φ].
    pub fn exp(xi: &Tangent6) -> Self {
        let rho = Vec3::new(xi[0], xi[1], xi[2]);
        let phi = Vec3::new(xi[3], xi[4], xi[5]);
        Self { rotation: So3::exp(&phi), translation: So3::left_jacobian(&phi) * rho }
    }

    /// Logarithm SE(3) → se(3), ξ = [ρ; φ].
    pub fn log(&self) -> Tangent6 {
        let phi = self.rotation.log();
        let rho = So3::left_jacobian_inverse(&phi) * self.translation;
        Tangent6::new(rho.x, rho.y, rho.z, phi.x, phi.y, phi.z)
    }

    /// Adjoint: `T exp(ξ) T⁻¹ = exp(Ad_T ξ)`, as [[R, [t]×R], [0, R]] for ξ = [ρ; φ].
    pub fn adjoint(&self) -> Mat6 {
        let r = self.rotation.matrix();
        let mut ad = Mat6::zeros();
        ad.fixed_view_mut::<3, 3>(0, 0).copy_from(r);
        ad.fixed_view_mut::<3, 3>(3, 3).copy_from(r);
        ad.fixed_view_mut::<3, 3>(0, 3).copy_from(&(hat(&self.translation) * r));
        ad
    }

    /// Left Jacobian of SE(3) (Barfoot's Q block), ordering [ρ; φ].
    pub fn left_jacobian(xi: &Tangent6) -> Mat6 {
        let rho = Vec3::new(xi[0], xi[1], xi[2]);
        let phi = Vec3::new(xi[3], xi[4], xi[5]);
        let jl = So3::left_jacobian(&phi);
        let mut j = Mat6::zeros();
        j.fixed_view_mut::<3, 3>(0, 0).copy_from(&jl);
        j.fixed_view_mut::<3, 3>(3, 3).copy_from(&jl);
        j.fixed_view_mut::<3, 3>(0, 3).copy_from(&q_block(&rho, &phi));
        j
    }

    /// Right Jacobian of SE(3): `exp(ξ + δ) ≈ exp(ξ) exp(Jr(ξ) δ)`; equals `Jl(−ξ)`.
    pub fn right_jacobian(xi: &Tangent6) -> Mat6 {
        Self::left_jacobian(&-xi)
    }

    /// Distance-like measures used by RPE: translation norm (m) and rotation angle (rad).
    pub fn translation_norm(&self) -> f64 {
        self.translation.norm()
    }
}

impl std::ops::Mul for Se3 {
    type Output = Se3;
    /// Composition `a_from_c = a_from_b * b_from_c`.
    fn mul(self, rhs: Se3) -> Se3 {
        Se3 {
            rotation: self.rotation * rhs.rotation,
            translation: self.rotation.rotate(&rhs.translation) + self.translation,
        }
    }
}

/// The coupling block Q(ρ, φ) of the SE(3) left Jacobian (Barfoot, State Estimation, eq. 7.86).
fn q_block(rho: &Vec3, phi: &Vec3) -> Mat3 {
    let theta2 = phi.norm_squared();
    let theta = theta2.sqrt();
    let rx = hat(rho);
    let px = hat(phi);
    let (c1, c2, c3) = if theta < SMALL_ANGLE {
        (1.0 / 6.0 - theta2 / 120.0, 1.0 / 24.0 - theta2 / 720.0, 1.0 / 120.0 - theta2 / 2520.0)
    } else {
        let (s, c) = (theta.sin(), theta.cos());
        (
            (theta - s) / (theta2 * theta),
            (theta2 + 2.0 * c - 2.0) / (2.0 * theta2 * theta2),
            (2.0 * theta - 3.0 * s + theta * c) / (2.0 * theta2 * theta2 * theta),
        )
    };
    rx * 0.5
        + (px * rx + rx * px + px * rx * px) * c1
        + (px * px * rx + rx * px * px - px * rx * px * 3.0) * c2
        + (px * rx * px * px + px * px * rx * px) * c3
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_relative_eq;
    use proptest::prelude::*;

    #[test]
    fn from_matrix_exact_keeps_the_bits_and_rejects_non_rotations() {
        let r = So3::exp(&Vec3::new(0.3, -1.1, 0.7)) * So3::exp(&Vec3::new(-0.2, 0.05, 0.4));
        assert_eq!(So3::from_matrix_exact(r.matrix()).unwrap(), r);
        assert!(So3::from_matrix_exact(&(*r.matrix() * 1.001)).is_err());
        let mut nan = *r.matrix();
        nan[(1, 2)] = f64::NAN;
        assert!(So3::from_matrix_exact(&nan).is_err());
    }

    fn tangent() -> impl Strategy<Value = Tangent6> {
        // Rotation angles up to ~3 rad (log is unique below π), translations up to 5 m.
        (prop::array::uniform3(-5.0..5.0f64), prop::array::uniform3(-1.7..1.7f64))
            .prop_map(|(r, p)| Tangent6::new(r[0], r[1], r[2], p[0], p[1], p[2]))
    }

    proptest! {
        #[test]
        fn se3_exp_log_round_trip(xi in tangent()) {
            let back = Se3::exp(&xi).log();
            prop_assert!((back - xi).norm() < 1e-9, "{back} vs {xi}");
        }

        #[test]
        fn so3_exp_is_rotation(xi in tangent()) {
            let r = Se3::exp(&xi).rotation;
            let m = r.matrix();
            prop_assert!((m.transpose() * m - Mat3::identity()).abs().max() < 1e-12);
            prop_assert!((m.determinant() - 1.0).abs() < 1e-12);
        }

        #[test]
        fn inverse_composes_to_identity(xi in tangent()) {
            let t = Se3::exp(&xi);
            let e = (t * t.inverse()).log();
            prop_assert!(e.norm() < 1e-12);
        }

        #[test]
        fn adjoint_moves_tangent_across(xi in tangent(), d in tangent()) {
            let t = Se3::exp(&xi);
            let d = d * 0.1;
            let lhs = t * Se3::exp(&d) * t.inverse();
            let rhs = Se3::exp(&(t.adjoint() * d));
            prop_assert!((lhs.to_matrix4() - rhs.to_matrix4()).abs().max() < 1e-9);
        }

        #[test]
        fn se3_right_jacobian_matches_finite_differences(xi in tangent()) {
            // exp(ξ)⁻¹ exp(ξ + h e_k) ≈ exp(h Jr e_k): column k of Jr is log(...)/h.
            let jr = Se3::right_jacobian(&xi);
            let h = 1e-6;
            for k in 0..6 {
                let mut d = Tangent6::zeros();
                d[k] = h;
                let plus = (Se3::exp(&xi).inverse() * Se3::exp(&(xi + d))).log();
                let minus = (Se3::exp(&xi).inverse() * Se3::exp(&(xi - d))).log();
                let col = (plus - minus) / (2.0 * h);
                for i in 0..6 {
                    prop_assert!((col[i] - jr[(i, k)]).abs() < 1e-6, "col {k} row {i}: {} vs {}", col[i], jr[(i, k)]);
                }
            }
        }

        #[test]
        fn so3_right_jacobian_matches_finite_differences(p in prop::array::uniform3(-2.5..2.5f64)) {
            let phi = Vec3::new(p[0], p[1], p[2]);
            let jr = So3::right_jacobian(&phi);
            let h = 1e-6;
            for k in 0..3 {
                let mut d = Vec3::zeros();
                d[k] = h;
                let plus = (So3::exp(&phi).inverse() * So3::exp(&(phi + d))).log();
                let minus = (So3::exp(&phi).inverse() * So3::exp(&(phi - d))).log();
                let col = (plus - minus) / (2.0 * h);
                for i in 0..3 {
                    prop_assert!((col[i] - jr[(i, k)]).abs() < 1e-6);
                }
            }
            let jri = So3::right_jacobian_inverse(&phi);
            prop_assert!((jr * jri - Mat3::identity()).abs().max() < 1e-9);
        }

        #[test]
        fn tum_quaternion_round_trip(xi in tangent()) {
            let t = Se3::exp(&xi);
            let (tr, q) = t.to_tum();
            let back = Se3::from_tum(tr, q).unwrap();
            prop_assert!((back.to_matrix4() - t.to_matrix4()).abs().max() < 1e-12);
            prop_assert!(q[3] >= 0.0);
        }
    }

    #[test]
    fn log_near_pi_is_stable() {
        for &angle in &[std::f64::consts::PI - 1e-9, std::f64::consts::PI] {
            let axis = Vec3::new(1.0, 2.0, -0.5).normalize();
            let r = So3::exp(&(axis * angle));
            let back = So3::exp(&r.log());
            assert_relative_eq!(back.matrix(), r.matrix(), epsilon = 1e-9);
            assert_relative_eq!(r.angle(), angle, epsilon = 1e-7);
        }
    }

    #[test]
    fn small_angles_use_series_consistently() {
        // Either side of the series threshold the Jacobians agree to high precision.
        let axis = Vec3::new(0.3, -0.2, 0.9).normalize();
        let a = So3::left_jacobian(&(axis * (SMALL_ANGLE * 0.999999)));
        let b = So3::left_jacobian(&(axis * (SMALL_ANGLE * 1.000001)));
        assert_relative_eq!(a, b, epsilon = 1e-8);
        let xi_a = Tangent6::new(1.0, 2.0, 3.0, 0.0, 0.0, SMALL_ANGLE * 0.999999);
        let xi_b = Tangent6::new(1.0, 2.0, 3.0, 0.0, 0.0, SMALL_ANGLE * 1.000001);
        assert_relative_eq!(Se3::left_jacobian(&xi_a), Se3::left_jacobian(&xi_b), epsilon = 1e-7);
    }

    #[test]
    fn near_rotations_are_made_orthonormal() {
        // A rotation scaled by 1 + 1e-4 (as in 7-Scenes pose files) comes out exactly orthonormal.
        let r = So3::exp(&Vec3::new(0.3, -0.2, 0.5));
        let m = r.matrix() * (1.0 + 1e-4);
        let fixed = So3::from_matrix(&m).unwrap();
        let f = fixed.matrix();
        assert!((f.transpose() * f - Mat3::identity()).abs().max() < 1e-12);
        assert!((f - r.matrix()).abs().max() < 1e-9);
        // Composition does not amplify the error.
        let mut acc = fixed;
        for _ in 0..100 {
            acc = acc * fixed;
        }
        let a = acc.matrix();
        assert!((a.transpose() * a - Mat3::identity()).abs().max() < 1e-10);
    }

    #[test]
    fn from_matrix4_rejects_bad_input() {
        let mut m = Mat4::identity();
        m[(0, 3)] = f64::NAN;
        assert!(matches!(Se3::from_matrix4(&m), Err(MathError::NonFinite { .. })));
        let mut m = Mat4::identity();
        m[(0, 0)] = 2.0;
        assert!(matches!(Se3::from_matrix4(&m), Err(MathError::NotARotation { .. })));
        let mut m = Mat4::identity();
        m[(3, 0)] = 1.0;
        assert_eq!(Se3::from_matrix4(&m), Err(MathError::BadBottomRow));
        assert!(Se3::from_tum([0.0; 3], [0.0; 4]).is_err());
    }
}
