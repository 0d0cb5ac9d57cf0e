//! Prints the ray-kernel benchmark as JSON:
//! `cargo run --release -p s3slam-render --example bench_kernel [iterations] [train_iterations] [parallel_groups] [chunk_rays]`.

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let mut cfg = s3slam_render::BenchConfig::default();
    let arg = |i: usize| args.get(i).map(|s| s.parse::<usize>()).transpose();
    if let Some(n) = arg(0)? {
        cfg.iterations = n;
    }
    if let Some(n) = arg(1)? {
        cfg.train_iterations = n;
    }
    if let Some(n) = arg(2)? {
        cfg.render.parallel_groups = n;
    }
    if let Some(n) = arg(3)? {
        cfg.render.chunk_rays = n;
    }
    let report = s3slam_render::bench_iteration(&cfg)?;
    println!("{}", serde_json::to_string_pretty(&report)?);
    Ok(())
}
