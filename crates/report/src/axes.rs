//! Which world directions the trajectory plots show: "up" is estimated from the
//! camera orientations, since RGB-D sequences are filmed with the camera roughly level (the
//! OpenCV camera's +y, image down, points along gravity on average). When up lies within 30° of a
//! world axis, the plots use world axes and say which ("x", "−y"); otherwise they use up and the
//! trajectory's main horizontal direction (PCA) and say so.

use s3slam_math::{Mat3, Se3, Vec3};

/// A right-handed plotting basis with the labels the plots print.
#[derive(Clone, Debug, PartialEq)]
pub struct ViewAxes {
    /// Horizontal axis of the top-down view (plot x).
    pub right: Vec3,
    /// Second horizontal axis (plot y of the top-down view); `right × forward = up`.
    pub forward: Vec3,
    /// Up (plot y of the side view).
    pub up: Vec3,
    /// Labels of the three axes, e.g. "x", "z", "−y".
    pub labels: [String; 3],
    /// How up was chosen, for the captions.
    pub how: String,
}

/// Largest angle between the estimated up and a world axis for the world axis to be used.
const SNAP_DEG: f64 = 30.0;

const AXIS_NAMES: [&str; 3] = ["x", "y", "z"];

impl ViewAxes {
    /// Coordinates of `p` on (right, forward, up).
    pub fn project(&self, p: &Vec3) -> [f64; 3] {
        [self.right.dot(p), self.forward.dot(p), self.up.dot(p)]
    }

    /// The side view's horizontal axis: whichever horizontal axis the points spread more along
    /// (0 = right, 1 = forward).
    pub fn side_axis(&self, points: &[Vec3]) -> usize {
        let spread = |a: &Vec3| {
            let v: Vec<f64> = points.iter().map(|p| a.dot(p)).collect();
            let lo = v.iter().copied().fold(f64::INFINITY, f64::min);
            let hi = v.iter().copied().fold(f64::NEG_INFINITY, f64::max);
            hi - lo
        };
        if spread(&self.forward) > spread(&self.right) { 1 } else { 0 }
    }
}

/// Mean of the camera "up" directions (−y of each camera in the world), normalised; `None` when
/// they cancel out (no consistent orientation).
fn mean_camera_up(poses: &[Se3]) -> Option<Vec3> {
    let sum: Vec3 = poses.iter().map(|p| -p.rotation.rotate(&Vec3::new(0.0, 1.0, 0.0))).sum();
    (sum.norm() > 0.3 * poses.len() as f64).then(|| sum.normalize())
}

/// Unit eigenvectors of the positions' covariance, by increasing eigenvalue.
fn principal_axes(points: &[Vec3]) -> [Vec3; 3] {
    let n = points.len().max(1) as f64;
    let mean: Vec3 = points.iter().sum::<Vec3>() / n;
    let cov: Mat3 = points.iter().map(|p| (p - mean) * (p - mean).transpose()).sum::<Mat3>() / n;
    let eig = cov.symmetric_eigen();
    let mut order = [0usize, 1, 2];
    order.sort_by(|&a, &b| eig.eigenvalues[a].total_cmp(&eig.eigenvalues[b]));
    order.map(|k| eig.eigenvectors.column(k).into_owned())
}

/// Chooses the plotting basis for camera `poses` (ground truth when available).
pub fn choose_axes(poses: &[Se3]) -> ViewAxes {
    let points: Vec<Vec3> = poses.iter().map(|p| p.translation).collect();
    let (up, mut how) = match mean_camera_up(poses) {
        Some(up) => (up, "up from the mean camera orientation".to_string()),
        None => {
            // The normal of the plane the trajectory spreads in, pointing to the positive side of
            // its largest component (no orientation hint is left).
            let n = principal_axes(&points)[0];
            let k = n.iamax();
            (if n[k] < 0.0 { -n } else { n }, "up normal to the trajectory's plane (PCA)".to_string())
        }
    };
    let k = up.iamax();
    if up[k].abs() >= SNAP_DEG.to_radians().cos() {
        let sign = up[k].signum();
        let axis = |i: usize| Vec3::from_fn(|r, _| if r == i { 1.0 } else { 0.0 });
        let up_axis = axis(k) * sign;
        let (mut a, mut b) = ((k + 1) % 3, (k + 2) % 3);
        if a > b {
            std::mem::swap(&mut a, &mut b);
        }
        if axis(a).cross(&axis(b)).dot(&up_axis) < 0.0 {
            std::mem::swap(&mut a, &mut b);
        }
        let up_label = format!("{}{}", if sign < 0.0 { "−" } else { "" }, AXIS_NAMES[k]);
        how.push_str(&format!(": {up_label} is up"));
        return ViewAxes {
            right: axis(a),
            forward: axis(b),
            up: up_axis,
            labels: [AXIS_NAMES[a].to_string(), AXIS_NAMES[b].to_string(), up_label],
            how,
        };
    }
    // Tilted world: the main horizontal direction of the trajectory, then up × it.
    let flat: Vec<Vec3> = points.iter().map(|p| p - up * up.dot(p)).collect();
    let mut h1 = principal_axes(&flat)[2];
    h1 = (h1 - up * up.dot(&h1)).try_normalize(1e-12).unwrap_or_else(|| up.cross(&Vec3::x()).normalize());
    let h2 = up.cross(&h1);
    how.push_str(", h1 along the trajectory's main horizontal direction (PCA)");
    ViewAxes { right: h1, forward: h2, up, labels: ["h1".into(), "h2".into(), "up".into()], how }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use s3slam_math::So3;

    /// A camera looking along +x in a z-up world: right = −y, down = −z, forward = +x.
    fn level_z_up(t: Vec3) -> Se3 {
        let m = Mat3::new(0.0, 0.0, 1.0, -1.0, 0.0, 0.0, 0.0, -1.0, 0.0);
        Se3::new(So3::from_matrix(&m).unwrap(), t)
    }

    #[test]
    fn z_up_world_plots_x_y_and_z() {
        let poses: Vec<Se3> = (0..10).map(|i| level_z_up(Vec3::new(i as f64, 0.5 * i as f64, 1.5))).collect();
        let a = choose_axes(&poses);
        assert_eq!(a.labels, ["x".to_string(), "y".to_string(), "z".to_string()]);
        assert_eq!(a.up, Vec3::z());
        assert!(a.how.contains("z is up"));
        let p = a.project(&Vec3::new(1.0, 2.0, 3.0));
        assert_eq!(p, [1.0, 2.0, 3.0]);
        // The points spread more along x than y.
        assert_eq!(a.side_axis(&poses.iter().map(|p| p.translation).collect::<Vec<_>>()), 0);
    }

    /// Identity cameras (7-Scenes' first frame, a y-down world): up is −y, and the top-down view
    /// keeps the right-handedness: x × z = −y.
    #[test]
    fn y_down_world_plots_x_z_with_minus_y_up() {
        let poses: Vec<Se3> = (0..10).map(|i| Se3::new(So3::identity(), Vec3::new(i as f64, 0.0, 0.0))).collect();
        let a = choose_axes(&poses);
        assert_eq!(a.labels, ["x".to_string(), "z".to_string(), "−y".to_string()]);
        assert_eq!(a.right.cross(&a.forward), a.up);
        assert_eq!(a.up, -Vec3::y());
    }

    /// Cameras tilted 45° about x: no world axis is within 30° of up, so the basis is up, the
    /// trajectory's direction and their cross product.
    #[test]
    fn tilted_world_uses_pca() {
        let tilt = So3::exp(&Vec3::new(std::f64::consts::FRAC_PI_4, 0.0, 0.0));
        let poses: Vec<Se3> = (0..10).map(|i| Se3::new(tilt, Vec3::new(i as f64, 0.0, 0.0))).collect();
        let a = choose_axes(&poses);
        assert_eq!(a.labels[0], "h1");
        assert!((a.right.dot(&Vec3::x()).abs() - 1.0).abs() < 1e-9, "{:?}", a.right);
        assert!((a.right.cross(&a.forward) - a.up).norm() < 1e-9);
        let want_up = -tilt.rotate(&Vec3::y());
        assert!((a.up - want_up).norm() < 1e-9);
    }
}
