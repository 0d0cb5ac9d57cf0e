//! Absolute trajectory error (Sturm et al. 2012, the TUM benchmark's `evaluate_ate.py`): the
//! estimated positions are aligned to the ground truth by the least-squares rigid transform
//! (Horn, without scale unless asked), and the error of each matched pose is the distance between
//! its aligned estimated position and its ground-truth position. Only positions enter ATE.

use crate::{ErrorStats, EvalError};
use s3slam_math::{Se3, Vec3, align_rigid};
use serde::{Deserialize, Serialize};

/// ATE statistics in metres and the alignment that produced them.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct AteReport {
    /// Root mean square of the position errors (the headline number).
    pub rmse_m: f64,
    /// Mean error.
    pub mean_m: f64,
    /// Median error.
    pub median_m: f64,
    /// Population standard deviation.
    pub std_m: f64,
    /// Smallest error.
    pub min_m: f64,
    /// Largest error.
    pub max_m: f64,
    /// Number of matched poses the statistics are over.
    pub n_matched: usize,
    /// Scale of the alignment (1 unless scale alignment was requested).
    pub scale: f64,
    /// The alignment `gt_from_est` as a row-major 4×4 matrix (rotation and translation; the
    /// scale, if any, is applied to the estimate's positions before it).
    pub gt_from_est: [[f64; 4]; 4],
}

/// ATE of matched pose lists (`gt[i]` and `est[i]` at the same time). Needs at least 3 pairs.
/// Also returns the per-pose errors in metres, in input order.
pub fn compute_ate(gt: &[Se3], est: &[Se3], with_scale: bool) -> Result<(AteReport, Vec<f64>), EvalError> {
    if gt.len() != est.len() {
        return Err(EvalError::SizeMismatch {
            what: "matched ground-truth and estimated poses".into(),
            a: gt.len(),
            b: est.len(),
        });
    }
    let p_gt: Vec<Vec3> = gt.iter().map(|p| p.translation).collect();
    let p_est: Vec<Vec3> = est.iter().map(|p| p.translation).collect();
    let align = align_rigid(&p_est, &p_gt, with_scale)
        .map_err(|e| EvalError::math("ATE alignment of the matched positions", e))?;
    let errors: Vec<f64> = p_est.iter().zip(&p_gt).map(|(e, g)| (align.apply(e) - g).norm()).collect();
    let s = ErrorStats::from_errors(&errors, "ATE")?;
    let m = align.target_from_source.to_matrix4();
    let gt_from_est = std::array::from_fn(|r| std::array::from_fn(|c| m[(r, c)]));
    let report = AteReport {
        rmse_m: s.rmse,
        mean_m: s.mean,
        median_m: s.median,
        std_m: s.std,
        min_m: s.min,
        max_m: s.max,
        n_matched: s.n,
        scale: align.scale,
        gt_from_est,
    };
    Ok((report, errors))
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use s3slam_math::{So3, Tangent6};

    fn at(x: f64, y: f64, z: f64) -> Se3 {
        Se3::new(So3::identity(), Vec3::new(x, y, z))
    }

    fn square() -> Vec<Se3> {
        vec![at(0.0, 0.0, 0.0), at(1.0, 0.0, 0.0), at(1.0, 1.0, 0.0), at(0.0, 1.0, 0.0)]
    }

    #[test]
    fn constant_offset_and_rotated_copy_align_to_zero() {
        let gt = square();
        // Every estimate shifted by (0.3, −2, 5): the alignment absorbs it.
        let shifted: Vec<Se3> =
            gt.iter().map(|p| Se3::new(p.rotation, p.translation + Vec3::new(0.3, -2.0, 5.0))).collect();
        let (r, _) = compute_ate(&gt, &shifted, false).unwrap();
        assert!(r.rmse_m < 1e-12 && r.max_m < 1e-12);
        // A rigidly moved copy (rotation and translation of the whole trajectory) aligns to zero too.
        let t = Se3::exp(&Tangent6::new(1.0, -2.0, 0.5, 0.4, -1.1, 2.0));
        let moved: Vec<Se3> = gt.iter().map(|p| t * *p).collect();
        let (r, _) = compute_ate(&gt, &moved, false).unwrap();
        assert!(r.rmse_m < 1e-12, "{}", r.rmse_m);
        // The alignment returned is the inverse of the applied motion.
        let a = Se3::from_row_major(&std::array::from_fn(|k| r.gt_from_est[k / 4][k % 4])).unwrap();
        assert!(((a * t).log()).norm() < 1e-9);
        assert_eq!(r.scale, 1.0);
    }

    #[test]
    fn single_outlier_gives_hand_computed_errors() {
        // Square plus its centre; the estimate moves the centre by d = 0.5 along z.
        // The best rigid fit keeps the planar square but shifts everything by d/5 along z:
        // (the rotation stays identity by symmetry). Errors: the four corners d/5 = 0.1,
        // the centre 4d/5 = 0.4. RMSE = sqrt((4·0.01 + 0.16)/5) = sqrt(0.04) = 0.2;
        // mean = (0.4 + 0.4)/5 = 0.16; median 0.1; max 0.4; min 0.1;
        // std = sqrt(Σ(e−0.16)²/5) = sqrt((4·0.0036 + 0.0576)/5) = sqrt(0.0144) = 0.12.
        let mut gt = square();
        gt.push(at(0.5, 0.5, 0.0));
        let mut est = gt.clone();
        est[4] = at(0.5, 0.5, 0.5);
        let (r, errors) = compute_ate(&gt, &est, false).unwrap();
        assert!((r.rmse_m - 0.2).abs() < 1e-12, "{}", r.rmse_m);
        assert!((r.mean_m - 0.16).abs() < 1e-12);
        assert!((r.median_m - 0.1).abs() < 1e-12);
        assert!((r.std_m - 0.12).abs() < 1e-12);
        assert!((r.max_m - 0.4).abs() < 1e-12 && (r.min_m - 0.1).abs() < 1e-12);
        assert!((errors[4] - 0.4).abs() < 1e-12);
        assert_eq!(r.n_matched, 5);
    }

    #[test]
    fn scale_alignment_only_when_asked() {
        // An estimate at half scale: rigid alignment leaves an error, similarity removes it.
        let gt = vec![at(0.0, 0.0, 0.0), at(2.0, 0.0, 0.0), at(2.0, 2.0, 0.0), at(0.0, 2.0, 1.0)];
        let est: Vec<Se3> =
            gt.iter().map(|p| at(p.translation.x * 0.5, p.translation.y * 0.5, p.translation.z * 0.5)).collect();
        let (rigid, _) = compute_ate(&gt, &est, false).unwrap();
        let (sim, _) = compute_ate(&gt, &est, true).unwrap();
        assert!(rigid.rmse_m > 0.5);
        assert!(sim.rmse_m < 1e-12 && (sim.scale - 2.0).abs() < 1e-12);
    }

    #[test]
    fn too_few_or_mismatched_pairs() {
        let gt = square();
        assert!(matches!(compute_ate(&gt[..2], &gt[..2], false), Err(EvalError::Math { .. })));
        assert!(matches!(compute_ate(&gt, &gt[..3], false), Err(EvalError::SizeMismatch { .. })));
    }
}
