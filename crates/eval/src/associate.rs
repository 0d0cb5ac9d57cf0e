//! Timestamp association of two trajectories, with the semantics of the TUM benchmark's
//! `associate.py`: every pair with |t_gt − (t_est + offset)| < max_difference is a candidate;
//! candidates are taken greedily in order of increasing difference (ties by the gt stamp, then the
//! est stamp), each pose used at most once; the result is sorted by time.

use crate::EvalError;
use s3slam_math::Trajectory;

/// The TUM benchmark's default association window, in seconds.
pub const DEFAULT_MAX_DIFF_S: f64 = 0.02;

/// Checks that timestamps are finite and unique, and returns (timestamp, index) sorted by time.
fn sorted_stamps(traj: &Trajectory, what: &str) -> Result<Vec<(f64, usize)>, EvalError> {
    let bad = |msg: String| EvalError::BadTrajectory { what: what.to_string(), msg };
    if traj.is_empty() {
        return Err(bad("no poses".into()));
    }
    if let Some(i) = traj.poses.iter().position(|p| !p.timestamp.is_finite()) {
        return Err(bad(format!("pose {i} has a non-finite timestamp")));
    }
    if let Some(i) = traj.poses.iter().position(|p| !p.world_from_cam.is_finite()) {
        return Err(bad(format!("pose {i} is not finite")));
    }
    let mut s: Vec<(f64, usize)> = traj.poses.iter().enumerate().map(|(i, p)| (p.timestamp, i)).collect();
    s.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
    if let Some(w) = s.windows(2).find(|w| w[0].0 == w[1].0) {
        return Err(bad(format!("duplicate timestamp {} (poses {} and {})", w[0].0, w[0].1, w[1].1)));
    }
    Ok(s)
}

/// Matches ground-truth and estimated poses by timestamp. Returns (gt index, est index) pairs,
/// sorted by gt timestamp. `offset_s` is added to the estimate's timestamps.
pub fn associate(
    gt: &Trajectory,
    est: &Trajectory,
    max_diff_s: f64,
    offset_s: f64,
) -> Result<Vec<(usize, usize)>, EvalError> {
    if !(max_diff_s.is_finite() && max_diff_s > 0.0) {
        return Err(EvalError::BadOption(format!("association window must be positive, got {max_diff_s}")));
    }
    if !offset_s.is_finite() {
        return Err(EvalError::BadOption(format!("time offset must be finite, got {offset_s}")));
    }
    let gs = sorted_stamps(gt, "ground truth")?;
    let es = sorted_stamps(est, "estimate")?;
    // Candidates (difference, t_gt, t_est, gt index, est index) from a window search per est pose.
    let mut cand: Vec<(f64, f64, f64, usize, usize)> = Vec::new();
    for &(te, ei) in &es {
        let target = te + offset_s;
        let start = gs.partition_point(|&(tg, _)| tg <= target - max_diff_s);
        for &(tg, gi) in gs[start..].iter().take_while(|&&(tg, _)| tg < target + max_diff_s) {
            let diff = (tg - (te + offset_s)).abs();
            if diff < max_diff_s {
                cand.push((diff, tg, te, gi, ei));
            }
        }
    }
    cand.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.total_cmp(&b.1)).then(a.2.total_cmp(&b.2)));
    let mut gt_used = vec![false; gt.len()];
    let mut est_used = vec![false; est.len()];
    let mut pairs: Vec<(f64, f64, usize, usize)> = Vec::new();
    for (_, tg, te, gi, ei) in cand {
        if !gt_used[gi] && !est_used[ei] {
            gt_used[gi] = true;
            est_used[ei] = true;
            pairs.push((tg, te, gi, ei));
        }
    }
    pairs.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.total_cmp(&b.1)));
    Ok(pairs.into_iter().map(|(_, _, gi, ei)| (gi, ei)).collect())
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use s3slam_math::Se3;

    fn traj(stamps: &[f64]) -> Trajectory {
        let mut t = Trajectory::default();
        for &s in stamps {
            t.push(s, Se3::identity());
        }
        t
    }

    #[test]
    fn hand_computed_matches() {
        // gt at 0.00 0.01 0.02 0.03 0.10; est at 0.005 0.012 0.024 0.2.
        // Candidates below 0.02: est 0.012 ↔ gt 0.01 (0.002) is the closest, taken first; then
        // 0.024 ↔ 0.02 (0.004); 0.005 ↔ 0.00 and 0.005 ↔ 0.01 tie at 0.005: the smaller gt stamp
        // wins (0.00). est 0.2 has no gt within 0.02. gt 0.03 and 0.10 stay unmatched.
        let gt = traj(&[0.00, 0.01, 0.02, 0.03, 0.10]);
        let est = traj(&[0.005, 0.012, 0.024, 0.2]);
        let m = associate(&gt, &est, 0.02, 0.0).unwrap();
        assert_eq!(m, vec![(0, 0), (1, 1), (2, 2)]);
        // Unique matching: two est poses near one gt pose, only the closer one gets it.
        let m = associate(&traj(&[1.0]), &traj(&[1.004, 0.999]), 0.02, 0.0).unwrap();
        assert_eq!(m, vec![(0, 1)]);
        // The window is strict, and the offset shifts the estimate's clock.
        assert!(associate(&traj(&[1.0]), &traj(&[1.02]), 0.02, 0.0).unwrap().is_empty());
        assert_eq!(associate(&traj(&[1.0]), &traj(&[1.5]), 0.02, -0.5).unwrap(), vec![(0, 0)]);
        // Result order follows the gt clock even when the files are not sorted.
        let m = associate(&traj(&[2.0, 1.0]), &traj(&[1.0, 2.0]), 0.02, 0.0).unwrap();
        assert_eq!(m, vec![(1, 0), (0, 1)]);
    }

    #[test]
    fn rejects_unusable_input() {
        assert!(matches!(
            associate(&traj(&[1.0, 1.0]), &traj(&[1.0]), 0.02, 0.0),
            Err(EvalError::BadTrajectory { .. })
        ));
        assert!(associate(&traj(&[f64::NAN]), &traj(&[1.0]), 0.02, 0.0).is_err());
        assert!(associate(&traj(&[]), &traj(&[1.0]), 0.02, 0.0).is_err());
        assert!(associate(&traj(&[1.0]), &traj(&[1.0]), 0.0, 0.0).is_err());
        assert!(associate(&traj(&[1.0]), &traj(&[1.0]), 0.02, f64::INFINITY).is_err());
    }
}
