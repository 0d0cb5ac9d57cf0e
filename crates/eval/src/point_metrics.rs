//! Point-to-point reconstruction metrics between two surface sample sets (docs/model.md §Evaluation, the
//! NICE-SLAM / Co-SLAM definitions): Accuracy = mean distance from each reconstruction sample to
//! its nearest ground-truth sample, Completion = the same from ground truth to reconstruction,
//! Completion ratio = share of ground-truth samples closer than 5 cm to the reconstruction;
//! precision/recall/F-score at a threshold τ use the same two distance sets with `d < τ`.

use crate::EvalError;
use kiddo::{ImmutableKdTree, SquaredEuclidean};
use s3slam_math::Vec3;
use serde::{Deserialize, Serialize};

/// Completion-ratio threshold, metres.
pub const COMP_RATIO_THRESHOLD_M: f64 = 0.05;

/// Distance from every point of `from` to its nearest neighbour in `to`, in the order of `from`.
pub fn nearest_distances(from: &[Vec3], to: &[Vec3]) -> Result<Vec<f64>, EvalError> {
    if to.is_empty() || from.is_empty() {
        return Err(EvalError::Nothing("nearest-neighbour distances need two non-empty point sets".into()));
    }
    let points: Vec<[f64; 3]> = to.iter().map(|p| [p.x, p.y, p.z]).collect();
    let tree: ImmutableKdTree<f64, 3> = ImmutableKdTree::new_from_slice(&points)
        .map_err(|e| EvalError::Nothing(format!("kd-tree construction failed: {e}")))?;
    let queries: Vec<[f64; 3]> = from.iter().map(|p| [p.x, p.y, p.z]).collect();
    // Exact search: each result is indexed by its query, so the order is fixed.
    let found = tree.query_batch(&queries).nearest_one::<SquaredEuclidean<f64>>().execute();
    Ok(found.iter().map(|r| r.distance.sqrt()).collect())
}

/// Percentage of `d` strictly below `tau`.
fn pct_below(d: &[f64], tau: f64) -> f64 {
    100.0 * d.iter().filter(|&&x| x < tau).count() as f64 / d.len() as f64
}

/// Precision, recall and F-score (all in %) at one threshold.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct FScore {
    /// Threshold, metres.
    pub tau_m: f64,
    /// % of reconstruction samples within τ of the ground truth.
    pub precision_pct: f64,
    /// % of ground-truth samples within τ of the reconstruction.
    pub recall_pct: f64,
    /// Harmonic mean of precision and recall, % (0 when both are 0).
    pub fscore_pct: f64,
}

impl FScore {
    /// From the two distance sets.
    pub fn new(rec_to_gt: &[f64], gt_to_rec: &[f64], tau_m: f64) -> Self {
        let p = pct_below(rec_to_gt, tau_m);
        let r = pct_below(gt_to_rec, tau_m);
        let f = if p + r > 0.0 { 2.0 * p * r / (p + r) } else { 0.0 };
        Self { tau_m, precision_pct: p, recall_pct: r, fscore_pct: f }
    }
}

/// The point-set metrics, in the units of the published tables.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct PointMetrics {
    /// Accuracy: mean rec → gt distance, cm.
    pub acc_cm: f64,
    /// Completion: mean gt → rec distance, cm.
    pub comp_cm: f64,
    /// Completion ratio: % of gt samples within 5 cm of rec.
    pub comp_ratio_pct: f64,
    /// At 1 cm.
    pub f_1cm: FScore,
    /// At 5 cm.
    pub f_5cm: FScore,
}

/// All point metrics of reconstruction samples against ground-truth samples.
pub fn point_metrics(rec: &[Vec3], gt: &[Vec3]) -> Result<PointMetrics, EvalError> {
    let rec_to_gt = nearest_distances(rec, gt)?;
    let gt_to_rec = nearest_distances(gt, rec)?;
    let mean = |d: &[f64]| d.iter().sum::<f64>() / d.len() as f64;
    Ok(PointMetrics {
        acc_cm: 100.0 * mean(&rec_to_gt),
        comp_cm: 100.0 * mean(&gt_to_rec),
        comp_ratio_pct: pct_below(&gt_to_rec, COMP_RATIO_THRESHOLD_M),
        f_1cm: FScore::new(&rec_to_gt, &gt_to_rec, 0.01),
        f_5cm: FScore::new(&rec_to_gt, &gt_to_rec, 0.05),
    })
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn nearest_distances_match_brute_force() {
        let mut rng = s3slam_math::Rng::new(5);
        let mut pt = || Vec3::new(rng.uniform_f64(-1.0, 1.0), rng.uniform_f64(-1.0, 1.0), rng.uniform_f64(-1.0, 1.0));
        let a: Vec<Vec3> = (0..300).map(|_| pt()).collect();
        // Many points on one plane exercise the tree's handling of equal coordinates.
        let mut b: Vec<Vec3> = (0..500).map(|_| pt()).collect();
        b.iter_mut().take(250).for_each(|p| p.z = 0.25);
        let d = nearest_distances(&a, &b).unwrap();
        for (p, got) in a.iter().zip(&d) {
            let want = b.iter().map(|q| (p - q).norm()).fold(f64::INFINITY, f64::min);
            assert!((got - want).abs() < 1e-12);
        }
        assert!(nearest_distances(&a, &[]).is_err());
    }

    #[test]
    fn hand_computed_fscore() {
        // rec→gt: 0.005 0.02 (1 of 2 below 1 cm: 50 %); gt→rec: 0.001 0.002 0.03 0.04 (50 %).
        let f = FScore::new(&[0.005, 0.02], &[0.001, 0.002, 0.03, 0.04], 0.01);
        assert_eq!((f.precision_pct, f.recall_pct, f.fscore_pct), (50.0, 50.0, 50.0));
        // P = 100, R = 25: F = 2·100·25/125 = 40.
        let f = FScore::new(&[0.0], &[0.0, 0.5, 0.5, 0.5], 0.01);
        assert!((f.fscore_pct - 40.0).abs() < 1e-12);
        assert_eq!(FScore::new(&[1.0], &[1.0], 0.01).fscore_pct, 0.0);
    }

    #[test]
    fn four_points_by_hand() {
        // gt: (0,0,0), (1,0,0); rec: (0,0,0.02), (3,0,0).
        // rec→gt: 0.02, 2 → acc = 101 cm. gt→rec: 0.02, and for (1,0,0) the nearer rec point is
        // (0,0,0.02) at sqrt(1 + 0.0004) → comp = 50·(0.02 + sqrt(1.0004)) cm; ratio: 1 of 2 < 5 cm.
        let gt = [Vec3::zeros(), Vec3::x()];
        let rec = [Vec3::new(0.0, 0.0, 0.02), Vec3::new(3.0, 0.0, 0.0)];
        let m = point_metrics(&rec, &gt).unwrap();
        assert!((m.acc_cm - 101.0).abs() < 1e-9 && (m.comp_cm - 50.0 * (0.02 + 1.0004f64.sqrt())).abs() < 1e-9);
        assert_eq!(m.comp_ratio_pct, 50.0);
        assert_eq!((m.f_1cm.fscore_pct, m.f_5cm.precision_pct, m.f_5cm.recall_pct), (0.0, 50.0, 50.0));
    }
}
