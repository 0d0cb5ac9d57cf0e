//! Timestamp association of two trajectories, with the semantics of the TUM benchmark's
//! `associate.py`: every pair with |t_gt − (t_est + offset)| < max_difference is a candidate;
//! candidates are taken greedily in order of increasing difference (ties by the gt stamp, then the
//! est stamp), each pose used at most once; the result is sorted by time.

use crate::EvalError;
use s3slam_io::formats::tum;
use s3slam_math::Trajectory;

/// Most candidate pairs per ground-truth pose before the clocks are called implausible: at
/// 30 Hz a 0.02 s window holds one or two; the pairing's memory grows with the product otherwise.
pub const MAX_CANDIDATES_PER_POSE: usize = 256;

/// The TUM benchmark's default association window, in seconds.
pub const DEFAULT_MAX_DIFF_S: f64 = 0.02;

/// Checks that timestamps are finite and unique and that every pose is finite.
fn check_stamps(traj: &Trajectory, what: &str) -> Result<(), EvalError> {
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
    Ok(())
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
    // Validation only (finite, unique stamps); the pairing itself is the readers' `associate`, so
    // the evaluation and the TUM reader cannot disagree on a pair.
    check_stamps(gt, "ground truth")?;
    check_stamps(est, "estimate")?;
    let gt_t: Vec<f64> = gt.poses.iter().map(|p| p.timestamp).collect();
    let est_t: Vec<f64> = est.poses.iter().map(|p| p.timestamp + offset_s).collect();
    let candidates = tum::count_candidates(&gt_t, &est_t, max_diff_s);
    if candidates > MAX_CANDIDATES_PER_POSE.saturating_mul(gt_t.len()) {
        return Err(EvalError::BadOption(format!(
            "{candidates} candidate pairs within {max_diff_s} s for {} ground-truth poses (more than \
             {MAX_CANDIDATES_PER_POSE} each): are both clocks in seconds, and is the window sensible?",
            gt_t.len()
        )));
    }
    Ok(tum::associate(&gt_t, &est_t, max_diff_s))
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
    fn pairs_at_the_rounded_window_edge_and_refuses_absurd_clocks() {
        // 0.030 − 0.010 is 0.0199… in f64 (associate.py pairs them) although 0.010 + 0.02 rounds to 0.03.
        assert_eq!(associate(&traj(&[0.010]), &traj(&[0.030]), 0.02, 0.0).unwrap(), vec![(0, 0)]);
        // 1000 estimate poses 1 µs apart all fall in the window of each of 1000 gt poses.
        let dense: Vec<f64> = (0..1000).map(|i| 1.0 + i as f64 * 1e-6).collect();
        let gt_dense: Vec<f64> = (0..1000).map(|i| 1.0 + i as f64 * 1e-6 + 5e-7).collect();
        assert!(matches!(associate(&traj(&gt_dense), &traj(&dense), 0.02, 0.0), Err(EvalError::BadOption(_))));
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
