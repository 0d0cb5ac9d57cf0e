//! One RGB-D frame as every stage sees it: colour, metric depth, timestamp, optional ground truth.

use s3slam_math::{PinholeCamera, Se3};

/// An RGB-D frame, with colour registered to depth and both of size `width × height`.
#[derive(Clone, Debug, PartialEq)]
pub struct Frame {
    /// Position in the stream (0-based).
    pub index: usize,
    /// Seconds on the dataset's clock (index / fps where the dataset has none).
    pub timestamp: f64,
    /// Image width in pixels.
    pub width: u32,
    /// Image height in pixels.
    pub height: u32,
    /// Row-major 8-bit RGB, `width × height` entries.
    pub rgb: Vec<[u8; 3]>,
    /// Row-major depth along the camera z axis in metres; 0 means no measurement.
    pub depth_m: Vec<f32>,
    /// Ground-truth pose when the dataset has one for this frame (ScanNet's -inf poses give `None`).
    pub world_from_cam_gt: Option<Se3>,
}

impl Frame {
    /// Depth at pixel (col, row); 0 for no measurement.
    pub fn depth_at(&self, col: u32, row: u32) -> f32 {
        self.depth_m[(row * self.width + col) as usize]
    }

    /// Colour at pixel (col, row).
    pub fn rgb_at(&self, col: u32, row: u32) -> [u8; 3] {
        self.rgb[(row * self.width + col) as usize]
    }

    /// Checks that the frame's size and buffers agree with `camera` (a reader bug or a mixed folder
    /// otherwise); the message says what was found.
    pub fn check_size(&self, camera: &PinholeCamera) -> Result<(), String> {
        let n = camera.num_pixels();
        if self.width != camera.width || self.height != camera.height || self.rgb.len() != n || self.depth_m.len() != n
        {
            return Err(format!(
                "{}x{} image ({} colour, {} depth values) does not match the {}x{} camera",
                self.width,
                self.height,
                self.rgb.len(),
                self.depth_m.len(),
                camera.width,
                camera.height
            ));
        }
        Ok(())
    }

    /// Number of pixels with depth > 0, finite and below `depth_max_m` (the depth validity rule of
    /// docs/model.md §Losses).
    pub fn num_valid_depth(&self, depth_max_m: f32) -> usize {
        self.depth_m.iter().filter(|&&d| is_valid_depth(d, depth_max_m)).count()
    }
}

/// The depth validity rule of docs/model.md §Losses: > 0, finite, and below `depth_max_m`.
pub fn is_valid_depth(depth_m: f32, depth_max_m: f32) -> bool {
    depth_m > 0.0 && depth_m.is_finite() && depth_m < depth_max_m
}
