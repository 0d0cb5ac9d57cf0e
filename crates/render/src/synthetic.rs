//! Synthetic RGB-D rays of the analytic sphere scene ([`AnalyticField`]): exact depth by ray–sphere
//! intersection and colour from the analytic colour field, for tests and benchmarks that need a
//! frame with known ground truth and no data files.

use crate::{AnalyticField, RayBatch};
use s3slam_math::{PinholeCamera, Rng, Se3, Vec3};

/// Depth along camera z of the first hit of pixel ray `dir_cam` (z = 1) with the field's sphere,
/// or 0 when it misses or the hit is behind the camera.
pub fn sphere_depth(field: &AnalyticField, world_from_cam: &Se3, dir_cam: &Vec3) -> f64 {
    let c = Vec3::new(field.params[0], field.params[1], field.params[2]);
    let r = field.params[3];
    let o = world_from_cam.translation;
    let d = world_from_cam.transform_vector(dir_cam);
    // |o + t d − c|² = r²  →  a t² + 2 b t + k = 0.
    let oc = o - c;
    let (a, b, k) = (d.dot(&d), d.dot(&oc), oc.dot(&oc) - r * r);
    let disc = b * b - a * k;
    if disc < 0.0 {
        return 0.0;
    }
    let sq = disc.sqrt();
    let (t0, t1) = ((-b - sq) / a, (-b + sq) / a);
    let t = if t0 > 1e-9 { t0 } else { t1 };
    if t > 1e-9 { t } else { 0.0 }
}

/// Colour of the analytic field at a world point, in [0, 1].
pub fn sphere_colour(field: &AnalyticField, p_world: &Vec3) -> [f32; 3] {
    std::array::from_fn(|k| {
        let z = field.params[4 + 3 * k] * p_world.x
            + field.params[5 + 3 * k] * p_world.y
            + field.params[6 + 3 * k] * p_world.z
            + field.params[13 + k];
        (1.0 / (1.0 + (-z).exp())) as f32
    })
}

/// Appends `n` rays through random pixels (uniform over the image, sub-pixel) of `camera` at
/// `world_from_cam`, with exact depth and colour of `field`'s sphere, tagged with `pose_index`.
pub fn push_sphere_rays(
    batch: &mut RayBatch,
    field: &AnalyticField,
    camera: &PinholeCamera,
    world_from_cam: &Se3,
    pose_index: u32,
    n: usize,
    rng: &mut Rng,
) {
    for _ in 0..n {
        let u = rng.uniform_f64(-0.5, camera.width as f64 - 0.5);
        let v = rng.uniform_f64(-0.5, camera.height as f64 - 0.5);
        let dir = camera.ray_dir(u, v);
        // Round the direction to f32 first so depth and colour match the ray the kernel sees.
        let dir32 = [dir.x as f32, dir.y as f32, 1.0f32];
        let dir = Vec3::new(dir32[0] as f64, dir32[1] as f64, 1.0);
        let depth = sphere_depth(field, world_from_cam, &dir);
        let rgb = sphere_colour(field, &world_from_cam.transform_point(&(dir * depth)));
        batch.push(dir32, depth as f32, rgb, pose_index);
    }
}

/// A spherical room of radius `radius_m` centred at `center`, tr = 0.1 m, with a smooth colour
/// gradient, inside a cube box of side `box_side_m` around the centre.
pub fn sphere_room(center: Vec3, radius_m: f64, box_side_m: f64) -> AnalyticField {
    let mut params = [0.0; crate::analytic::ANALYTIC_PARAMS];
    params[..3].copy_from_slice(center.as_slice());
    params[3] = radius_m;
    let a = [[0.9, -0.4, 0.3], [0.2, 0.7, -0.5], [-0.6, 0.3, 0.8]];
    for k in 0..3 {
        for j in 0..3 {
            params[4 + 3 * k + j] = a[k][j];
        }
    }
    params[13..16].copy_from_slice(&[0.1, -0.2, 0.3]);
    AnalyticField { params, trunc_m: 0.1, room: true, bounds: s3slam_math::Aabb::cube(center, box_side_m) }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn depth_hits_the_sphere() {
        let f = sphere_room(Vec3::new(1.0, 0.0, 0.0), 2.0, 6.0);
        let pose = Se3::new(s3slam_math::So3::exp(&Vec3::new(0.1, -0.2, 0.05)), Vec3::new(1.5, 0.3, -0.2));
        let dir = Vec3::new(0.2, -0.1, 1.0);
        let d = sphere_depth(&f, &pose, &dir);
        let p = pose.transform_point(&(dir * d));
        assert!(((p - Vec3::new(1.0, 0.0, 0.0)).norm() - 2.0).abs() < 1e-12);
        // From the centre the depth along z of the axis ray is the radius.
        let centre = Se3::new(s3slam_math::So3::identity(), Vec3::new(1.0, 0.0, 0.0));
        assert!((sphere_depth(&f, &centre, &Vec3::new(0.0, 0.0, 1.0)) - 2.0).abs() < 1e-12);
    }
}
