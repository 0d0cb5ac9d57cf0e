//! The default camera path through the procedural room and the camera presets (part 4).
//!
//! The path is a fixed function of time (30 Hz frames): a Lissajous drift in the free centre
//! of the room at eye height, a steady yaw that sweeps the walls, and gentle pitch and roll.
//! Its speeds stay within a hand-held sensor's: below 0.4 m/s and 25 °/s (tested), i.e. under
//! 1.4 cm and 0.85° between frames.

use s3slam_math::{Mat3, PinholeCamera, Se3, So3, Trajectory, Vec3};
use std::f64::consts::TAU;

/// Frame rate of synthetic sequences, in Hz.
pub const FPS: f64 = 30.0;

/// Camera presets by name: `small` (320×240, f = 262.5: the demo default, fast on 2 cores),
/// `kinect` (640×480, f = 525, the TUM/7-Scenes-like sensor) and `replica` (1200×680,
/// f = 600, cx = 599.5, cy = 339.5, as NICE-SLAM's Replica renders).
pub fn camera_preset(name: &str) -> Option<PinholeCamera> {
    let (w, h, f, cx, cy) = match name {
        "small" => (320, 240, 262.5, 159.5, 119.5),
        "kinect" => (640, 480, 525.0, 319.5, 239.5),
        "replica" => (1200, 680, 600.0, 599.5, 339.5),
        _ => return None,
    };
    Some(PinholeCamera { width: w, height: h, fx: f, fy: f, cx, cy })
}

/// The default camera of synthetic sequences: the `small` preset (320×240, f = 262.5).
pub fn default_camera() -> PinholeCamera {
    PinholeCamera { width: 320, height: 240, fx: 262.5, fy: 262.5, cx: 159.5, cy: 119.5 }
}

/// Camera orientation in a z-up world: heading `yaw` about +z (0 looks along +x), `pitch`
/// (positive looks up) and `roll` about the optical axis, all in radians. The camera frame is
/// OpenCV's (x right, y down, z forward).
pub fn look_rotation(yaw: f64, pitch: f64, roll: f64) -> So3 {
    // Camera axes for yaw = pitch = 0: right = −y, down = −z, forward = +x (as columns).
    let level = Mat3::new(0.0, 0.0, 1.0, -1.0, 0.0, 0.0, 0.0, -1.0, 0.0);
    So3::exp(&Vec3::new(0.0, 0.0, yaw))
        * So3::exp(&Vec3::new(0.0, -pitch, 0.0))
        * So3::from_matrix_unchecked(&level)
        * So3::exp(&Vec3::new(0.0, 0.0, roll))
}

/// The default pose at time `t_s` seconds.
pub fn default_pose(t_s: f64) -> Se3 {
    let position = Vec3::new(
        0.8 * (TAU * t_s / 24.0).sin(),
        0.45 * (TAU * t_s / 17.0 + 0.7).sin(),
        1.45 + 0.1 * (TAU * t_s / 11.0).sin(),
    );
    let yaw = 0.3 + 12f64.to_radians() * t_s + 0.25 * (TAU * t_s / 9.0).sin();
    let pitch = -0.15 + 0.12 * (TAU * t_s / 13.0).sin();
    let roll = 0.03 * (TAU * t_s / 7.0).sin();
    Se3::new(look_rotation(yaw, pitch, roll), position)
}

/// A fast look-around on top of any trajectory, as a hand-held sensor swung by roll/pitch/yaw
/// (TUM fr1/rpy turns at up to about 1 rad/s): yaw and pitch sweeps about the camera's own axes,
/// sinusoids from zero at the first pose. The defaults peak at 2π·0.4·0.5 = 1.26 rad/s in yaw and
/// 2π·0.7·0.25 = 1.10 rad/s in pitch. Positions are unchanged. No motion blur is modelled.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RotationSweep {
    /// Yaw amplitude (about the camera's y axis, image "down"), radians.
    pub yaw_amplitude_rad: f64,
    /// Yaw frequency, Hz.
    pub yaw_hz: f64,
    /// Pitch amplitude (about the camera's x axis), radians.
    pub pitch_amplitude_rad: f64,
    /// Pitch frequency, Hz.
    pub pitch_hz: f64,
}

impl Default for RotationSweep {
    fn default() -> Self {
        Self { yaw_amplitude_rad: 0.5, yaw_hz: 0.4, pitch_amplitude_rad: 0.25, pitch_hz: 0.7 }
    }
}

impl RotationSweep {
    /// The camera-frame rotation added at `t_s` seconds after the first pose.
    pub fn offset(&self, t_s: f64) -> So3 {
        let yaw = self.yaw_amplitude_rad * (TAU * self.yaw_hz * t_s).sin();
        let pitch = self.pitch_amplitude_rad * (TAU * self.pitch_hz * t_s).sin();
        So3::exp(&Vec3::new(0.0, yaw, 0.0)) * So3::exp(&Vec3::new(pitch, 0.0, 0.0))
    }

    /// `trajectory` with the sweep applied: `world_from_cam · offset(t − t₀)` per pose.
    pub fn apply(&self, trajectory: &Trajectory) -> Trajectory {
        let t0 = trajectory.poses.first().map_or(0.0, |p| p.timestamp);
        let mut out = Trajectory::default();
        for p in &trajectory.poses {
            let pose = p.world_from_cam;
            out.push(p.timestamp, Se3::new(pose.rotation * self.offset(p.timestamp - t0), pose.translation));
        }
        out
    }
}

/// `n_frames` poses of the default path at 30 Hz, timestamps `i / 30` s. A full turn of the
/// room takes about 900 frames; 300 frames sweep about 120°.
pub fn default_trajectory(n_frames: usize) -> Trajectory {
    sample_path(n_frames, default_pose)
}

/// `n_frames` poses of a path given as a function of time, at 30 Hz (timestamps `i / 30` s).
pub fn sample_path(n_frames: usize, pose_at: impl Fn(f64) -> Se3) -> Trajectory {
    let mut traj = Trajectory::default();
    for i in 0..n_frames {
        let t = i as f64 / FPS;
        traj.push(t, pose_at(t));
    }
    traj
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn look_rotation_axes() {
        let r = look_rotation(0.0, 0.0, 0.0);
        assert!((r.rotate(&Vec3::z()) - Vec3::x()).norm() < 1e-12, "forward");
        assert!((r.rotate(&Vec3::y()) + Vec3::z()).norm() < 1e-12, "down");
        let r = look_rotation(std::f64::consts::FRAC_PI_2, 0.3, 0.0);
        let f = r.rotate(&Vec3::z());
        assert!((f - Vec3::new(0.0, 0.3f64.cos(), 0.3f64.sin())).norm() < 1e-12, "{f:?}");
        assert!((r.matrix().determinant() - 1.0).abs() < 1e-12);
    }

    #[test]
    fn the_rotation_sweep_turns_faster_than_a_radian_per_second_and_keeps_positions() {
        let base = default_trajectory(120);
        let swept = RotationSweep::default().apply(&base);
        assert_eq!(swept.len(), base.len());
        assert_eq!(swept.poses[0].world_from_cam, base.poses[0].world_from_cam, "no offset at the start");
        let mut w_max = 0.0f64;
        for (w, b) in swept.poses.windows(2).zip(&base.poses) {
            let rel = w[0].world_from_cam.inverse() * w[1].world_from_cam;
            w_max = w_max.max(rel.rotation.angle() * FPS);
            assert_eq!(w[0].world_from_cam.translation, b.world_from_cam.translation);
        }
        // Yaw and pitch peak at 1.26 and 1.10 rad/s; the base path adds a little.
        assert!(w_max > 1.2 && w_max < 1.9, "peak angular rate {w_max} rad/s");
        // The largest excursion from the base orientation stays near the amplitudes (0.5, 0.25 rad).
        let dev = swept
            .poses
            .iter()
            .zip(&base.poses)
            .map(|(s, b)| (b.world_from_cam.inverse() * s.world_from_cam).rotation.angle());
        let max_dev = dev.fold(0.0f64, f64::max);
        assert!(max_dev > 0.45 && max_dev < 0.56, "{max_dev}");
    }

    #[test]
    fn default_trajectory_speeds_are_realistic() {
        let traj = default_trajectory(1800);
        assert_eq!(traj.len(), 1800);
        let (mut v_max, mut w_max) = (0.0f64, 0.0f64);
        for w in traj.poses.windows(2) {
            let rel = w[0].world_from_cam.inverse() * w[1].world_from_cam;
            let dt = w[1].timestamp - w[0].timestamp;
            v_max = v_max.max(rel.translation.norm() / dt);
            w_max = w_max.max(rel.rotation.angle().to_degrees() / dt);
        }
        assert!(v_max < 0.4 && v_max > 0.1, "max speed {v_max} m/s");
        assert!(w_max < 25.0 && w_max > 5.0, "max angular speed {w_max} deg/s");
        // It stays in the free region of the room and sweeps at least a full turn in 60 s.
        for p in &traj.poses {
            let t = p.world_from_cam.translation;
            assert!(t.x.abs() < 0.9 && t.y.abs() < 0.5 && t.z > 1.3 && t.z < 1.6);
        }
        let f0 = traj.poses[0].world_from_cam.transform_vector(&Vec3::z());
        let f1 = traj.poses[450].world_from_cam.transform_vector(&Vec3::z());
        assert!(f0.dot(&f1) < 0.0, "after 15 s the camera looks the other way");
    }
}
