//! Trains the tri-plane field on one synthetic RGB-D frame (the analytic spherical room) with
//! β = tr and β = tr², then renders the frame from the field and reports depth error and PSNR:
//! `cargo run --release -p s3slam-render --example beta_study [iterations] [out_dir]`.

use s3slam_eval::image_metrics::psnr_f32 as psnr;
use s3slam_field::{Field, FieldConfig, FieldOptimizer};
use s3slam_math::{Aabb, PinholeCamera, Rng, Se3, So3, Vec3};
use s3slam_render::synthetic::{push_sphere_rays, sphere_colour, sphere_depth, sphere_room};
use s3slam_render::{BatchKernel, ImageRenderConfig, Mode, RayBatch, RenderConfig, render_image};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let iterations: usize = args.first().map(|s| s.parse()).transpose()?.unwrap_or(200);
    let out_dir = args.get(1).map(std::path::PathBuf::from);
    let centre = Vec3::zeros();
    let scene = sphere_room(centre, 2.5, 6.0);
    let train_cam = PinholeCamera::new(640, 480, 525.0, 525.0, 319.5, 239.5)?;
    let view_cam = PinholeCamera::new(160, 120, 131.25, 131.25, 79.5, 59.5)?;
    let pose = Se3::new(So3::exp(&Vec3::new(0.2, -0.4, 0.1)), Vec3::new(0.4, -0.2, 0.3));
    // Ground truth of the view.
    let mut gt_depth = Vec::new();
    let mut gt_rgb = Vec::new();
    for row in 0..view_cam.height {
        for col in 0..view_cam.width {
            let d = view_cam.ray_dir(col as f64, row as f64);
            let z = sphere_depth(&scene, &pose, &d);
            gt_depth.push(z);
            gt_rgb.push(sphere_colour(&scene, &pose.transform_point(&(d * z))));
        }
    }
    for (name, beta) in [("tr^2", 0.01), ("tr", 0.1)] {
        let cfg = RenderConfig { beta_m: beta, far_m: 6.0, ..RenderConfig::default() };
        let mut field = Field::new(FieldConfig::default(), Aabb::cube(centre, 6.0), 1)?;
        let mut opt = FieldOptimizer::new(&field);
        let mut kernel = BatchKernel::<f32, Field>::new(cfg)?;
        let mut grads = field.new_grads();
        let mut batch = RayBatch::with_capacity(2048);
        let mut rng = Rng::new(7);
        let t0 = std::time::Instant::now();
        let mut last = 0.0;
        for it in 0..iterations {
            batch.clear();
            push_sphere_rays(&mut batch, &scene, &train_cam, &pose, 0, 2048, &mut rng);
            grads.clear();
            let r = kernel.run(
                &field,
                &batch,
                &[pose],
                &rng.fork(it as u64),
                Mode::Mapping { field_grads: &mut grads, pose_grads: None },
            )?;
            opt.step(&mut field, &grads)?;
            last = r.total;
        }
        let train_s = t0.elapsed().as_secs_f64();
        let t1 = std::time::Instant::now();
        let view = render_image(&field, &view_cam, &pose, &cfg, &ImageRenderConfig::default())?;
        let render_s = t1.elapsed().as_secs_f64();
        let (mut l1, mut n, mut missing) = (0.0, 0usize, 0usize);
        for (r, g) in view.depth_m.iter().zip(&gt_depth) {
            if *r > 0.0 {
                l1 += (*r as f64 - g).abs();
                n += 1;
            } else {
                missing += 1;
            }
        }
        let p = psnr(&view.rgb, &gt_rgb)?;
        println!(
            "beta = {name} ({beta} m): {iterations} iters in {train_s:.1} s, final loss {last:.4}; view {}x{} rendered in {render_s:.2} s: depth L1 {:.2} mm over {n} px ({missing} without surface), PSNR {p:.2} dB",
            view.width,
            view.height,
            1e3 * l1 / n.max(1) as f64
        );
        if let Some(dir) = &out_dir {
            std::fs::create_dir_all(dir)?;
            let tag = if beta < 0.05 { "tr2" } else { "tr" };
            view.write_rgb_png(&dir.join(format!("rgb_beta_{tag}.png")))?;
            view.write_depth_png(&dir.join(format!("depth_beta_{tag}.png")), 1000.0)?;
        }
    }
    Ok(())
}
