//! Relative pose error (Sturm et al. 2012, eq. 1): for a pair of matched times (i, j),
//! `E = (Q_i⁻¹ Q_j)⁻¹ (P_i⁻¹ P_j)` with Q the ground truth and P the estimate; the translation
//! error is |trans(E)| in metres and the rotation error is the angle of E in degrees. The pairs
//! run over the matched (time-associated) poses, every start index i, with j either i + Δ frames
//! or the first pose at least Δ metres further along the ground-truth path. RPE needs no
//! alignment: it is invariant to a rigid motion of either trajectory.

use crate::{ErrorStats, EvalError};
use s3slam_math::Se3;
use serde::{Deserialize, Serialize};

/// The step over which relative motion is compared.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RpeDelta {
    /// j = i + n, in matched poses (the default, n = 1: drift per frame).
    Frames(usize),
    /// j = the first matched pose whose ground-truth path length from i is at least this many
    /// metres (drift per metre travelled).
    Metres(f64),
}

impl Default for RpeDelta {
    fn default() -> Self {
        Self::Frames(1)
    }
}

impl std::fmt::Display for RpeDelta {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::Frames(1) => write!(f, "1 frame"),
            Self::Frames(n) => write!(f, "{n} frames"),
            Self::Metres(d) => write!(f, "{d} m"),
        }
    }
}

/// RPE statistics: translation in metres, rotation in degrees.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RpeReport {
    /// The step used.
    pub delta: RpeDelta,
    /// Number of pose pairs.
    pub n_pairs: usize,
    /// Translation error statistics, metres (RMSE is the headline).
    pub trans_m: ErrorStats,
    /// Rotation error statistics, degrees.
    pub rot_deg: ErrorStats,
}

/// The (i, j) index pairs for `delta` over `n` matched poses with ground-truth positions `gt`.
fn pairs(gt: &[Se3], delta: RpeDelta) -> Result<Vec<(usize, usize)>, EvalError> {
    let n = gt.len();
    match delta {
        RpeDelta::Frames(0) => Err(EvalError::BadOption("RPE frame delta must be at least 1".into())),
        RpeDelta::Frames(d) => Ok((0..n.saturating_sub(d)).map(|i| (i, i + d)).collect()),
        RpeDelta::Metres(d) if !(d.is_finite() && d > 0.0) => {
            Err(EvalError::BadOption(format!("RPE distance delta must be positive, got {d}")))
        }
        RpeDelta::Metres(d) => {
            // Cumulative path length; j(i) is non-decreasing in i, so one forward scan suffices.
            let mut cum = vec![0.0; n];
            for k in 1..n {
                cum[k] = cum[k - 1] + (gt[k].translation - gt[k - 1].translation).norm();
            }
            let mut out = Vec::new();
            let mut j = 0;
            for i in 0..n {
                j = j.max(i + 1);
                while j < n && cum[j] - cum[i] < d {
                    j += 1;
                }
                if j >= n {
                    break;
                }
                out.push((i, j));
            }
            Ok(out)
        }
    }
}

/// RPE of matched pose lists (`gt[k]` and `est[k]` at the same time, in time order).
pub fn compute_rpe(gt: &[Se3], est: &[Se3], delta: RpeDelta) -> Result<RpeReport, EvalError> {
    if gt.len() != est.len() {
        return Err(EvalError::SizeMismatch {
            what: "matched ground-truth and estimated poses".into(),
            a: gt.len(),
            b: est.len(),
        });
    }
    let pairs = pairs(gt, delta)?;
    if pairs.is_empty() {
        return Err(EvalError::Nothing(format!("no RPE pairs with delta {delta} over {} matched poses", gt.len())));
    }
    let (mut trans, mut rot) = (Vec::with_capacity(pairs.len()), Vec::with_capacity(pairs.len()));
    for &(i, j) in &pairs {
        let motion_gt = gt[i].inverse() * gt[j];
        let motion_est = est[i].inverse() * est[j];
        let e = motion_gt.inverse() * motion_est;
        trans.push(e.translation.norm());
        rot.push(e.rotation.angle().to_degrees());
    }
    Ok(RpeReport {
        delta,
        n_pairs: pairs.len(),
        trans_m: ErrorStats::from_errors(&trans, "RPE translation")?,
        rot_deg: ErrorStats::from_errors(&rot, "RPE rotation")?,
    })
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use s3slam_math::{So3, Tangent6, Vec3};

    /// A straight walk along x with 0.1 m steps.
    fn line(n: usize) -> Vec<Se3> {
        (0..n).map(|k| Se3::new(So3::identity(), Vec3::new(0.1 * k as f64, 0.0, 0.0))).collect()
    }

    #[test]
    fn known_per_step_translation_error() {
        // The estimate steps 0.11 m instead of 0.1: every 1-frame pair errs by exactly 0.01 m,
        // every 3-frame pair by 0.03 m; no rotation error.
        let gt = line(6);
        let est: Vec<Se3> = (0..6).map(|k| Se3::new(So3::identity(), Vec3::new(0.11 * k as f64, 0.0, 0.0))).collect();
        let r = compute_rpe(&gt, &est, RpeDelta::Frames(1)).unwrap();
        assert_eq!(r.n_pairs, 5);
        assert!((r.trans_m.rmse - 0.01).abs() < 1e-12 && (r.trans_m.max - 0.01).abs() < 1e-12);
        assert!(r.rot_deg.max < 1e-9);
        let r3 = compute_rpe(&gt, &est, RpeDelta::Frames(3)).unwrap();
        assert_eq!(r3.n_pairs, 3);
        assert!((r3.trans_m.rmse - 0.03).abs() < 1e-12);
    }

    #[test]
    fn known_per_step_rotation_error() {
        // The estimate yaws by 1° more per step than the ground truth (which does not turn) while
        // walking the same positions. Relative rotation error per 1-frame pair: 1°. The relative
        // translation of the estimate is R(k°)ᵀ·(0.1, 0, 0) in its own frame; E's translation is
        // that minus (0.1, 0, 0): |E_t| = 0.1·|R(−k°)x − x| = 0.2·sin(k°/2) for the pair (k, k+1).
        let gt = line(4);
        let est: Vec<Se3> = (0..4)
            .map(|k| {
                Se3::new(So3::exp(&Vec3::new(0.0, 0.0, (k as f64).to_radians())), Vec3::new(0.1 * k as f64, 0.0, 0.0))
            })
            .collect();
        let r = compute_rpe(&gt, &est, RpeDelta::Frames(1)).unwrap();
        assert!((r.rot_deg.rmse - 1.0).abs() < 1e-9 && (r.rot_deg.min - 1.0).abs() < 1e-9);
        let want: Vec<f64> = (0..3).map(|k| 0.2 * ((k as f64).to_radians() / 2.0).sin()).collect();
        let rmse = (want.iter().map(|e| e * e).sum::<f64>() / 3.0).sqrt();
        assert!((r.trans_m.rmse - rmse).abs() < 1e-12, "{} vs {rmse}", r.trans_m.rmse);
    }

    #[test]
    fn invariant_to_a_rigid_motion_of_the_estimate() {
        let gt: Vec<Se3> = (0..10)
            .map(|k| Se3::exp(&Tangent6::new(0.1 * k as f64, 0.02 * k as f64, 0.0, 0.0, 0.05 * k as f64, 0.01)))
            .collect();
        let noisy: Vec<Se3> =
            gt.iter().enumerate().map(|(k, p)| *p * Se3::exp(&(Tangent6::repeat(0.003) * (k % 3) as f64))).collect();
        let t = Se3::exp(&Tangent6::new(3.0, -1.0, 2.0, 0.5, 1.0, -0.3));
        let moved: Vec<Se3> = noisy.iter().map(|p| t * *p).collect();
        let a = compute_rpe(&gt, &noisy, RpeDelta::Frames(1)).unwrap();
        let b = compute_rpe(&gt, &moved, RpeDelta::Frames(1)).unwrap();
        assert!((a.trans_m.rmse - b.trans_m.rmse).abs() < 1e-12 && (a.rot_deg.rmse - b.rot_deg.rmse).abs() < 1e-9);
        assert!(a.trans_m.rmse > 1e-3);
        // Identical trajectories: zero.
        assert!(compute_rpe(&gt, &gt, RpeDelta::Frames(2)).unwrap().trans_m.max < 1e-12);
    }

    #[test]
    fn metre_delta_pairs_by_ground_truth_path() {
        // 0.1 m steps: 0.25 m is first reached 3 steps on; 11 poses give pairs (0,3) … (7,10).
        let gt = line(11);
        let p = pairs(&gt, RpeDelta::Metres(0.25)).unwrap();
        assert_eq!(p.first(), Some(&(0, 3)));
        assert_eq!(p.last(), Some(&(7, 10)));
        assert_eq!(p.len(), 8);
        let est: Vec<Se3> = (0..11).map(|k| Se3::new(So3::identity(), Vec3::new(0.11 * k as f64, 0.0, 0.0))).collect();
        let r = compute_rpe(&gt, &est, RpeDelta::Metres(0.25)).unwrap();
        assert!((r.trans_m.rmse - 0.03).abs() < 1e-12);
        assert!(matches!(compute_rpe(&gt, &est, RpeDelta::Metres(5.0)), Err(EvalError::Nothing(_))));
        assert!(compute_rpe(&gt, &est, RpeDelta::Metres(-1.0)).is_err());
        assert!(compute_rpe(&gt, &est, RpeDelta::Frames(0)).is_err());
    }
}
