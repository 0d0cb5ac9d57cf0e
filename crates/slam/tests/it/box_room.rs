//! A tiny analytic RGB-D sequence for the end-to-end tests: a box-shaped room with two box
//! obstacles, ray cast in closed form (so frames cost microseconds), with a smooth colour texture
//! so that both the depth and the colour losses constrain the pose. Camera path: the synthesiser's
//! default path (it stays inside this room).

use s3slam_io::{Dataset, Frame, IoError};
use s3slam_math::{PinholeCamera, Trajectory, Vec3};

/// An axis-aligned box as (min, max).
pub type Cuboid = ([f64; 3], [f64; 3]);

/// Walls and the boxes standing inside them.
pub struct Layout {
    pub walls: Cuboid,
    pub obstacles: &'static [Cuboid],
}

/// The room: 5 × 4 m with two boxes.
pub const ROOM: Layout = Layout {
    walls: ([-2.5, -2.0, 0.0], [2.5, 2.0, 2.6]),
    obstacles: &[([0.6, -1.6, 0.0], [1.4, -0.9, 0.9]), ([-1.6, 0.7, 0.0], [-0.8, 1.5, 1.4])],
};

/// The room stretched along +x into an 11.5 m corridor, with cupboards of several sizes along its +y
/// wall, so that depth alone pins a view's position along the corridor.
pub const CORRIDOR: Layout = Layout {
    walls: ([-2.5, -2.0, 0.0], [9.0, 2.0, 2.6]),
    obstacles: &[
        ([0.6, -1.6, 0.0], [1.4, -0.9, 0.9]),
        ([-1.6, 0.7, 0.0], [-0.8, 1.5, 1.4]),
        ([0.3, 1.4, 0.0], [0.9, 2.0, 1.8]),
        ([1.8, 1.2, 0.0], [2.9, 2.0, 0.8]),
        ([3.6, 1.5, 0.0], [4.1, 2.0, 2.1]),
        ([5.0, 1.1, 0.0], [6.2, 2.0, 1.1]),
        ([6.9, 1.4, 0.0], [7.4, 2.0, 1.6]),
    ],
};

/// The sequence.
pub struct BoxRoom {
    pub camera: PinholeCamera,
    pub trajectory: Trajectory,
    /// [`ROOM`] or [`CORRIDOR`].
    pub room: Layout,
}

/// Ray parameter where `o + t·d` leaves the box from inside.
fn exit_t(o: &Vec3, d: &Vec3, (lo, hi): Cuboid) -> f64 {
    (0..3)
        .map(|a| {
            if d[a] > 0.0 {
                (hi[a] - o[a]) / d[a]
            } else if d[a] < 0.0 {
                (lo[a] - o[a]) / d[a]
            } else {
                f64::INFINITY
            }
        })
        .fold(f64::INFINITY, f64::min)
}

/// Ray parameter where `o + t·d` enters the box from outside (slab method), if it does.
fn enter_t(o: &Vec3, d: &Vec3, (lo, hi): Cuboid) -> Option<f64> {
    let (mut t0, mut t1) = (0.0f64, f64::INFINITY);
    for a in 0..3 {
        let inv = 1.0 / d[a];
        let (ta, tb) = ((lo[a] - o[a]) * inv, (hi[a] - o[a]) * inv);
        t0 = t0.max(ta.min(tb));
        t1 = t1.min(ta.max(tb));
    }
    (t0 <= t1 && t0 > 0.0).then_some(t0)
}

fn texture(p: &Vec3) -> [u8; 3] {
    let c = |v: f64| ((0.5 + 0.4 * v.sin()) * 255.0) as u8;
    [c(3.0 * p.x + 2.0 * p.y + 1.0), c(2.5 * p.y + 4.0 * p.z), c(3.5 * p.z - 3.0 * p.x + 2.0)]
}

impl Dataset for BoxRoom {
    fn name(&self) -> String {
        "analytic box room".into()
    }
    fn len(&self) -> usize {
        self.trajectory.len()
    }
    fn camera(&self) -> PinholeCamera {
        self.camera
    }
    fn frame(&self, index: usize) -> Result<Frame, IoError> {
        let sp = self.trajectory.poses.get(index).ok_or(IoError::FrameOutOfRange { index, len: self.len() })?;
        let pose = sp.world_from_cam;
        let (w, h) = (self.camera.width, self.camera.height);
        let n = (w * h) as usize;
        let (mut rgb, mut depth_m) = (Vec::with_capacity(n), Vec::with_capacity(n));
        for row in 0..h {
            for col in 0..w {
                // Direction with camera z = 1, so t is depth along z.
                let d = pose.transform_vector(&self.camera.ray_dir(col as f64, row as f64));
                let o = pose.translation;
                let obstacles = self.room.obstacles.iter().filter_map(|b| enter_t(&o, &d, *b));
                let t = obstacles.fold(exit_t(&o, &d, self.room.walls), f64::min);
                rgb.push(texture(&(o + d * t)));
                depth_m.push(t as f32);
            }
        }
        Ok(Frame { index, timestamp: sp.timestamp, width: w, height: h, rgb, depth_m, world_from_cam_gt: Some(pose) })
    }
}
