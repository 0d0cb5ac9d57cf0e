//! Conversions from s3slam's types to what the Rerun logger sends, free of Rerun types so that
//! they are built and tested without it: stride-subsampled images with the camera that sees
//! exactly their pixels, depth as 16-bit millimetres, the pinhole matrix in Rerun's pixel
//! convention, and poses as translation + quaternion (docs/model.md §Conventions).

use s3slam_math::{PinholeCamera, Se3};

/// Depth values per metre in the logged depth images (millimetres, as TUM/7-Scenes/ScanNet store them).
pub const DEPTH_UNITS_PER_M: f32 = 1000.0;

/// The intrinsic matrix as Rerun's `Pinhole` takes it: column-major, with the principal point
/// shifted by half a pixel because Rerun puts the top-left pixel's centre at (0.5, 0.5) and
/// s3slam (docs/model.md §Conventions) at (0, 0).
pub fn rerun_image_from_camera(cam: &PinholeCamera) -> [[f32; 3]; 3] {
    [[cam.fx as f32, 0.0, 0.0], [0.0, cam.fy as f32, 0.0], [(cam.cx + 0.5) as f32, (cam.cy + 0.5) as f32, 1.0]]
}

/// The size of an image subsampled with `stride` (pixels 0, stride, 2·stride, ... of each axis).
pub fn subsampled_size(width: u32, height: u32, stride: u32) -> (u32, u32) {
    let s = stride.max(1);
    (width.div_ceil(s), height.div_ceil(s))
}

/// The camera that sees exactly the pixels kept by [`subsample`]: source pixel `u = s·u'`, so
/// `u' = (fx/s)·x/z + cx/s` (pixel centres at integer coordinates).
pub fn subsampled_camera(cam: &PinholeCamera, stride: u32) -> PinholeCamera {
    let s = stride.max(1) as f64;
    let (width, height) = subsampled_size(cam.width, cam.height, stride);
    PinholeCamera { width, height, fx: cam.fx / s, fy: cam.fy / s, cx: cam.cx / s, cy: cam.cy / s }
}

/// Every `stride`-th pixel of each row and column of a row-major `width × height` image
/// (nearest sampling: depth must not be averaged across holes and edges).
pub fn subsample<T: Copy>(pixels: &[T], width: u32, height: u32, stride: u32) -> Vec<T> {
    let s = stride.max(1) as usize;
    let (w, h) = (width as usize, height as usize);
    if s == 1 {
        return pixels.to_vec();
    }
    (0..h).step_by(s).flat_map(|r| (0..w).step_by(s).map(move |c| pixels[r * w + c])).collect()
}

/// Metric depth as 16-bit millimetres, rounded; 0 (no measurement) for zero, negative,
/// non-finite and out-of-range (≥ 65.5355 m) values.
pub fn depth_to_mm(depth_m: &[f32]) -> Vec<u16> {
    depth_m
        .iter()
        .map(|&d| {
            let mm = (d * DEPTH_UNITS_PER_M).round();
            if d.is_finite() && mm >= 1.0 && mm <= u16::MAX as f32 { mm as u16 } else { 0 }
        })
        .collect()
}

/// Interleaved RGB bytes.
pub fn rgb_bytes(rgb: &[[u8; 3]]) -> Vec<u8> {
    rgb.as_flattened().to_vec()
}

/// A pose as Rerun's `Transform3D` takes it: translation and quaternion `[x, y, z, w]`.
pub fn translation_quaternion(world_from_cam: &Se3) -> ([f32; 3], [f32; 4]) {
    let (t, q) = world_from_cam.to_tum();
    (t.map(|v| v as f32), q.map(|v| v as f32))
}

/// The camera centre in the world.
pub fn position(world_from_cam: &Se3) -> [f32; 3] {
    let t = world_from_cam.translation;
    [t.x as f32, t.y as f32, t.z as f32]
}

#[cfg(test)]
mod tests {
    use super::*;
    use s3slam_math::Vec3;

    fn cam() -> PinholeCamera {
        PinholeCamera { width: 7, height: 5, fx: 10.0, fy: 12.0, cx: 3.0, cy: 2.0 }
    }

    #[test]
    fn subsampling_keeps_every_stride_th_pixel_and_its_camera_projects_onto_them() {
        // Pixel value = 10·row + col, so the kept ones are readable by hand.
        let img: Vec<u32> = (0..5).flat_map(|r| (0..7).map(move |c| 10 * r + c)).collect();
        assert_eq!(subsample(&img, 7, 5, 2), vec![0, 2, 4, 6, 20, 22, 24, 26, 40, 42, 44, 46]);
        assert_eq!(subsample(&img, 7, 5, 3), vec![0, 3, 6, 30, 33, 36]);
        assert_eq!(subsample(&img, 7, 5, 1), img);
        assert_eq!(subsampled_size(7, 5, 2), (4, 3));
        assert_eq!(subsampled_size(7, 5, 3), (3, 2));

        // A point that projects onto source pixel (4, 2) projects onto subsampled pixel (2, 1).
        let c = cam();
        let p_cam = c.backproject(4.0, 2.0, 1.7);
        let small = subsampled_camera(&c, 2);
        assert_eq!((small.width, small.height), (4, 3));
        let (u, v) = small.project(&p_cam).unwrap();
        assert!((u - 2.0).abs() < 1e-12 && (v - 1.0).abs() < 1e-12, "({u}, {v})");
        // And through the Rerun matrix, half a pixel further (corner-origin pixel coordinates).
        let k = rerun_image_from_camera(&small);
        let x = [p_cam.x as f32, p_cam.y as f32, p_cam.z as f32];
        let uv = [0, 1].map(|r| (k[0][r] * x[0] + k[1][r] * x[1] + k[2][r] * x[2]) / x[2]);
        assert!((uv[0] - 2.5).abs() < 1e-5 && (uv[1] - 1.5).abs() < 1e-5, "{uv:?}");
    }

    #[test]
    fn depth_becomes_rounded_millimetres_and_bad_values_become_zero() {
        let d = [0.0, 1.2344, 1.2346, -1.0, f32::NAN, f32::INFINITY, 65.535, 65.6, 0.0004];
        assert_eq!(depth_to_mm(&d), vec![0, 1234, 1235, 0, 0, 0, 65535, 0, 0]);
    }

    #[test]
    fn poses_give_translation_and_xyzw_quaternion() {
        // 90° about z: q = (0, 0, sin 45°, cos 45°).
        let pose = Se3::from_tum([1.0, -2.0, 0.5], [0.0, 0.0, 0.5f64.sqrt(), 0.5f64.sqrt()]).unwrap();
        let (t, q) = translation_quaternion(&pose);
        assert_eq!(t, [1.0, -2.0, 0.5]);
        let h = 0.5f32.sqrt();
        assert!(q.iter().zip([0.0, 0.0, h, h]).all(|(a, b)| (a - b).abs() < 1e-6), "{q:?}");
        assert_eq!(position(&Se3::new(pose.rotation, Vec3::new(3.0, 4.0, 5.0))), [3.0, 4.0, 5.0]);
        assert_eq!(rgb_bytes(&[[1, 2, 3], [4, 5, 6]]), vec![1, 2, 3, 4, 5, 6]);
    }
}
