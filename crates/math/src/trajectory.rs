//! Timestamped camera trajectories (`world_from_cam` per frame), the value that flows from the
//! tracker to evaluation (docs/model.md §Data flow).

use crate::Se3;

/// One pose with its timestamp in seconds.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StampedPose {
    /// Seconds (dataset clock; frame index / fps where the dataset has no clock).
    pub timestamp: f64,
    /// The camera's pose in the world.
    pub world_from_cam: Se3,
}

/// A trajectory ordered by time.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Trajectory {
    /// The poses, in the order they were given (readers keep file order).
    pub poses: Vec<StampedPose>,
}

impl Trajectory {
    /// From poses.
    pub fn new(poses: Vec<StampedPose>) -> Self {
        Self { poses }
    }

    /// Number of poses.
    pub fn len(&self) -> usize {
        self.poses.len()
    }

    /// True if there are no poses.
    pub fn is_empty(&self) -> bool {
        self.poses.is_empty()
    }

    /// Adds a pose at the end.
    pub fn push(&mut self, timestamp: f64, world_from_cam: Se3) {
        self.poses.push(StampedPose { timestamp, world_from_cam });
    }

    /// Timestamps.
    pub fn timestamps(&self) -> Vec<f64> {
        self.poses.iter().map(|p| p.timestamp).collect()
    }

    /// Total path length in metres.
    pub fn path_length_m(&self) -> f64 {
        self.poses.windows(2).map(|w| (w[1].world_from_cam.translation - w[0].world_from_cam.translation).norm()).sum()
    }
}
