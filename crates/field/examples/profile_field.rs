//! Runs one field pass in a loop on one thread, for `perf record`:
//! `profile_field [forward|tracking|mapping|all] [seconds] [side_m] [log2_table_size]`; prints samples
//! per wall-clock second and per CPU-second of the thread (the latter is insensitive to machine load).

use std::time::Instant;

use s3slam_field::bench::ray_samples;
use s3slam_field::{BackwardNeeds, Field, FieldConfig, FieldScratch};
use s3slam_math::{Aabb, Vec3};

fn main() -> Result<(), s3slam_field::FieldError> {
    let args: Vec<String> = std::env::args().collect();
    let pass = args.get(1).map_or("tracking", |s| s.as_str());
    let seconds: f64 = args.get(2).and_then(|s| s.parse().ok()).unwrap_or(5.0);
    let side: f64 = args.get(3).and_then(|s| s.parse().ok()).unwrap_or(12.0);
    let t: u32 = args.get(4).and_then(|s| s.parse().ok()).unwrap_or(18);
    let needs = match pass {
        "forward" => BackwardNeeds::NONE,
        "mapping" => BackwardNeeds::PARAMS,
        "all" => BackwardNeeds::ALL,
        _ => BackwardNeeds::POINTS,
    };
    let b = Aabb::cube(Vec3::zeros(), side);
    let field = Field::new(FieldConfig { log2_table_size: t, ..FieldConfig::default() }, b, 1)?;
    let pts = ray_samples(&b, 1024, 7);
    let mut sc = FieldScratch::new();
    let mut grads = field.new_grads();
    let chunk = 512;
    let mut dp = vec![[0.0f32; 3]; chunk];
    let (d_sdf, d_rgb) = (vec![1e-3f32; chunk], vec![[1e-3f32; 3]; chunk]);
    let t0 = Instant::now();
    let c0 = s3slam_field::bench::thread_cpu_seconds();
    let mut n = 0usize;
    while t0.elapsed().as_secs_f64() < seconds {
        for c in pts.chunks(chunk) {
            field.forward(c, &mut sc, needs);
            if needs != BackwardNeeds::NONE {
                let g = needs.params.then_some(&mut grads);
                let d = needs.points.then(|| &mut dp[..c.len()]);
                field.backward(&mut sc, &d_sdf[..c.len()], &d_rgb[..c.len()], g, d)?;
            }
        }
        n += pts.len();
        grads.clear();
    }
    let cpu_s = s3slam_field::bench::thread_cpu_seconds() - c0;
    println!(
        "{pass}: {:.0} samples/s wall, {:.0} samples per CPU-second",
        n as f64 / t0.elapsed().as_secs_f64(),
        n as f64 / cpu_s
    );
    Ok(())
}
