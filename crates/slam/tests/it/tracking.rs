//! Tracking against a known scene: the renderer's analytic sphere room (exact SDF, smooth colour)
//! stands in for a converged map, and frames are ray cast from it in closed form. Starting from a
//! perturbed pose, the tracker (sampler → kernel pose gradients → pose Adam on the right increment)
//! must pull the pose back towards the truth. This checks the gradient convention end to end;
//! it does not measure tracking accuracy on real maps.

use s3slam_io::Frame;
use s3slam_math::{Aabb, PinholeCamera, Rng, Se3, So3, Tangent6, Vec3};
use s3slam_render::{AnalyticField, RenderConfig};
use s3slam_slam::neural::KernelModel;
use s3slam_slam::pose_adam::PoseAdamParams;
use s3slam_slam::tracker::{TrackMethod, TrackParams, Tracker};

const RADIUS: f64 = 2.0;

fn sphere_room() -> AnalyticField {
    let mut params = [0.0; 16];
    params[3] = RADIUS;
    let a = [4.5, 1.5, 0.0, 0.0, 3.6, -2.4, 2.1, 0.0, 3.0];
    params[4..13].copy_from_slice(&a);
    params[13..16].copy_from_slice(&[0.1, -0.2, 0.3]);
    AnalyticField { params, trunc_m: 0.1, room: true, bounds: Aabb::cube(Vec3::zeros(), 6.0) }
}

fn sigmoid(z: f64) -> f64 {
    1.0 / (1.0 + (-z).exp())
}

/// The view of the sphere room from `pose`: exact depth along z and the field's colour.
fn render_frame(field: &AnalyticField, cam: &PinholeCamera, pose: &Se3) -> Frame {
    let (w, h) = (cam.width, cam.height);
    let (mut rgb, mut depth_m) = (Vec::new(), Vec::new());
    let o = pose.translation;
    for row in 0..h {
        for col in 0..w {
            let d = pose.transform_vector(&cam.ray_dir(col as f64, row as f64));
            // |o + t·d| = R from inside: the positive root.
            let (a, b, c) = (d.dot(&d), 2.0 * d.dot(&o), o.dot(&o) - RADIUS * RADIUS);
            let t = (-b + (b * b - 4.0 * a * c).sqrt()) / (2.0 * a);
            let p = o + d * t;
            let k = &field.params;
            let colour: [u8; 3] = std::array::from_fn(|i| {
                let z = k[4 + 3 * i] * p.x + k[5 + 3 * i] * p.y + k[6 + 3 * i] * p.z + k[13 + i];
                (sigmoid(z) * 255.0).round() as u8
            });
            rgb.push(colour);
            depth_m.push(t as f32);
        }
    }
    Frame { index: 0, timestamp: 0.0, width: w, height: h, rgb, depth_m, world_from_cam_gt: Some(*pose) }
}

/// The analytic SDF is Euclidean and untruncated, while the SDF and free-space losses target the
/// truncated distance along the ray: at the true pose those two terms are not zero and their
/// minimum lies elsewhere. They are switched off here; depth and colour are exact at the truth.
fn test_render_config() -> RenderConfig {
    let mut c = RenderConfig { samples_per_ray: 32, ..RenderConfig::default() };
    c.loss_weights.free_space = 0.0;
    c.loss_weights.sdf = 0.0;
    c
}

fn pose_error(a: &Se3, b: &Se3) -> (f64, f64) {
    let d = a.inverse() * *b;
    (d.translation.norm(), d.rotation.angle())
}

#[test]
fn tracking_pulls_a_perturbed_pose_back_to_the_truth() {
    let field = sphere_room();
    let cam = PinholeCamera::new(80, 60, 60.0, 60.0, 39.5, 29.5).unwrap();
    let truth = Se3::new(So3::exp(&Vec3::new(0.3, -0.5, 0.2)), Vec3::new(0.4, -0.3, 0.2));
    let frame = render_frame(&field, &cam, &truth);
    let render = test_render_config();
    let mut model = KernelModel::with_field(field, render, 3).unwrap();
    let delta = Tangent6::new(0.03, -0.02, 0.02, 0.02, -0.02, 0.015);
    let init = truth * Se3::exp(&delta);
    let (t0, r0) = pose_error(&truth, &init);
    let adam = TrackMethod::Adam(PoseAdamParams::new(0.003, 0.003));
    let params = TrackParams { iters: 60, rays: 1024, border_px: 4, depth_max_m: 10.0, method: adam };
    let result = Tracker::new(cam).track(&mut model, &frame, init, None, &params, &mut Rng::new(9)).unwrap();
    let (t1, r1) = pose_error(&truth, &result.world_from_cam);
    assert!(result.best_loss < result.initial_loss);
    assert!(t1 < 0.3 * t0 && r1 < 0.3 * r0, "translation {t0:.4} -> {t1:.4} m, rotation {r0:.4} -> {r1:.4} rad");
}

/// The glue (pixels → camera rays → kernel → pose gradient per pose) gives the gradient of the
/// loss it reports, by central differences on the right increment with the same ray samples.
#[test]
fn pose_gradient_through_the_glue_matches_finite_differences() {
    use s3slam_render::RayBatch;
    use s3slam_slam::model::{PassMode, SceneModel, SlotLoss};
    use s3slam_slam::sampler::sample_frame_pixels;
    let cam = PinholeCamera::new(80, 60, 60.0, 60.0, 39.5, 29.5).unwrap();
    let truth = Se3::new(So3::exp(&Vec3::new(0.3, -0.5, 0.2)), Vec3::new(0.4, -0.3, 0.2));
    let frame = render_frame(&sphere_room(), &cam, &truth);
    let render = RenderConfig { samples_per_ray: 32, ..RenderConfig::default() };
    let mut rays = RayBatch::default();
    sample_frame_pixels(&frame, &cam, 4, 1024, 0, &mut Rng::new(1), &mut rays);
    let pose = truth * Se3::exp(&Tangent6::new(0.03, -0.02, 0.02, 0.02, -0.02, 0.015));
    let eval = |p: Se3| {
        let mut m = KernelModel::with_field(sphere_room(), render, 3).unwrap();
        let mut g = [Tangent6::zeros()];
        let mut sl = [SlotLoss::default()];
        let l = m.forward_backward(&rays, &[p], PassMode::Tracking, &mut g, &mut sl).unwrap();
        (l.total, g[0])
    };
    let (_, g) = eval(pose);
    let h = 1e-4;
    for i in 0..6 {
        let mut d = Tangent6::zeros();
        d[i] = h;
        let (lp, _) = eval(pose * Se3::exp(&d));
        let (lm, _) = eval(pose * Se3::exp(&-d));
        let fd = (lp - lm) / (2.0 * h);
        assert!(
            (g[i] - fd).abs() < 2e-3 * g.norm(),
            "component {i}: analytic {:.5e}, finite difference {fd:.5e}",
            g[i]
        );
    }
}

/// The model's point query (one field forward, two point backwards) matches central differences
/// of its SDF and colour queries, and agrees with them on the values.
#[test]
fn point_gradient_query_matches_finite_differences() {
    use s3slam_slam::model::{PointSample, SceneQuery};
    let model = KernelModel::with_field(sphere_room(), test_render_config(), 3).unwrap();
    let points: Vec<[f32; 3]> = (0..700)
        .map(|i| {
            let a = i as f32 * 0.37;
            [1.2 * a.cos(), 0.9 * (1.3 * a).sin(), 0.5 + 0.001 * i as f32]
        })
        .collect();
    let mut out = vec![PointSample::default(); points.len()];
    model.query_point_grads(&points, &mut out).unwrap();
    let mut sdf = vec![0.0f32; points.len()];
    model.query_sdf_m(&points, &mut sdf).unwrap();
    let mut rgb = vec![[0.0f32; 3]; points.len()];
    model.query_rgb(&points, &mut rgb).unwrap();
    let h = 1e-3f32;
    let intensity = |p: [f32; 3]| {
        let mut c = [[0.0f32; 3]];
        model.query_rgb(&[p], &mut c).unwrap();
        (c[0][0] + c[0][1] + c[0][2]) / 3.0
    };
    for (i, p) in points.iter().enumerate() {
        assert!(out[i].inside);
        assert!((out[i].intensity - (rgb[i][0] + rgb[i][1] + rgb[i][2]) / 3.0).abs() < 1e-6);
        assert!((out[i].sdf_m - sdf[i]).abs() < 1e-6, "point {i}: {} vs {}", out[i].sdf_m, sdf[i]);
        for a in 0..3 {
            let (mut lo, mut hi) = (*p, *p);
            lo[a] -= h;
            hi[a] += h;
            let mut v = [0.0f32; 2];
            model.query_sdf_m(&[lo, hi], &mut v).unwrap();
            let fd = (v[1] - v[0]) / (2.0 * h);
            // f32 differences at 1 mm: about 1e-4 of absolute error.
            assert!(
                (fd - out[i].grad_world[a]).abs() < 2e-3,
                "point {i}, axis {a}: fd {fd} vs {}",
                out[i].grad_world[a]
            );
            let fd_i = (intensity(hi) - intensity(lo)) / (2.0 * h);
            let g_i = out[i].intensity_grad_world[a];
            assert!((fd_i - g_i).abs() < 2e-3, "point {i}, axis {a}: intensity fd {fd_i} vs {g_i}");
        }
    }
}
