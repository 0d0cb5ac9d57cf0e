//! Benchmark of marching cubes (docs/model.md §Meshing): a 6 m cube at 2 cm over an analytic room SDF (walls,
//! a sphere, a box, a torus), on a rayon pool of `--threads N` (default 2), with and without the
//! keyframe-frustum bitmap. Prints wall times, SDF evaluations, mesh size and peak RSS.
//!
//! `cargo run --release -p s3slam-mesh --example bench_marching_cubes [-- --threads 2 --voxel 0.02]`

use s3slam_math::{Aabb, PinholeCamera, Se3, So3, Vec3};
use s3slam_mesh::{MeshingConfig, ObservedGrid, extract_mesh_with_stats};
use std::time::Instant;

/// Signed distance of the room scene: free space positive, walls and objects negative.
fn room_sdf(p: [f32; 3]) -> f32 {
    let [x, y, z] = p;
    let walls = 2.9 - x.abs().max(y.abs()).max(z.abs());
    let sphere = ((x - 1.0).powi(2) + y * y + (z + 1.0).powi(2)).sqrt() - 0.5;
    let q = [(x + 1.0).abs() - 0.6, (y - 0.4).abs() - 0.3, (z - 0.8).abs() - 0.4];
    let outside = q.iter().map(|c| c.max(0.0).powi(2)).sum::<f32>().sqrt();
    let cuboid = outside + q[0].max(q[1]).max(q[2]).min(0.0);
    let ring = ((x * x + z * z).sqrt() - 1.2).hypot(y + 1.5) - 0.2;
    walls.min(sphere).min(cuboid).min(ring)
}

/// CPU seconds (user + system) used by this process so far; less sensitive than wall time to other
/// jobs on shared cores.
fn cpu_s() -> f64 {
    std::fs::read_to_string("/proc/self/stat")
        .ok()
        .and_then(|s| {
            // Fields after the parenthesised command name; utime and stime are fields 14 and 15.
            let rest = s.rsplit_once(')')?.1;
            let f: Vec<&str> = rest.split_whitespace().collect();
            Some((f.get(11)?.parse::<f64>().ok()? + f.get(12)?.parse::<f64>().ok()?) / 100.0)
        })
        .unwrap_or(f64::NAN)
}

fn peak_rss_mib() -> f64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines().find(|l| l.starts_with("VmHWM:")).and_then(|l| l.split_whitespace().nth(1)?.parse::<f64>().ok())
        })
        .map_or(f64::NAN, |kib| kib / 1024.0)
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().collect();
    let arg = |name: &str, default: f64| {
        args.iter().position(|a| a == name).and_then(|i| args.get(i + 1)?.parse().ok()).unwrap_or(default)
    };
    let threads = arg("--threads", 2.0) as usize;
    let voxel = arg("--voxel", 0.02);
    let chunk = arg("--chunk", 32.0) as usize;
    let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build()?;
    let bounds = Aabb::cube(Vec3::zeros(), 6.0);
    let cfg = MeshingConfig { voxel_size_m: voxel, chunk_cells: chunk };
    let sdf = |pts: &[[f32; 3]], out: &mut [f32]| {
        for (o, p) in out.iter_mut().zip(pts) {
            *o = room_sdf(*p);
        }
    };
    let color = |pts: &[[f32; 3]], out: &mut [[u8; 3]]| {
        for (o, p) in out.iter_mut().zip(pts) {
            *o = p.map(|c| ((c + 3.0) * 42.0) as u8);
        }
    };
    println!("6 m cube, voxel {voxel} m, chunk {chunk}, {threads} threads");
    pool.install(|| -> Result<(), Box<dyn std::error::Error + Send + Sync>> {
        for with_color in [false, true] {
            let (t, c) = (Instant::now(), cpu_s());
            let (mesh, stats) = extract_mesh_with_stats(&bounds, &cfg, &sdf, None, with_color.then_some(&color as _))?;
            println!(
                "all cells{}: {:.3} s wall, {:.2} s CPU, cells {:?}, SDF evaluations {} in {} calls, {} vertices, {} faces",
                if with_color { " + colour" } else { "" },
                t.elapsed().as_secs_f64(),
                cpu_s() - c,
                stats.cells,
                stats.sdf_evaluations,
                stats.sdf_calls,
                mesh.num_vertices(),
                mesh.num_faces()
            );
        }
        // 60 keyframes on a circle of radius 1.5 m at mid height, looking outward, 640×480, 5 m.
        let cam = PinholeCamera::new(640, 480, 525.0, 525.0, 319.5, 239.5)?;
        let cameras: Vec<(PinholeCamera, Se3)> = (0..60)
            .map(|i| {
                let a = i as f64 / 60.0 * std::f64::consts::TAU;
                // Camera z (forward) outward along (cos a, 0, sin a), y down.
                let rot = So3::exp(&Vec3::new(0.0, -a + std::f64::consts::FRAC_PI_2, 0.0));
                (cam, Se3::new(rot, Vec3::new(1.5 * a.cos(), 0.0, 1.5 * a.sin())))
            })
            .collect();
        let t = Instant::now();
        let grid = ObservedGrid::from_frusta(&bounds, voxel, &cameras, 5.0)?;
        let build_s = t.elapsed().as_secs_f64();
        let observed = |p: [f32; 3]| grid.contains(p);
        let (t, c) = (Instant::now(), cpu_s());
        let (mesh, stats) = extract_mesh_with_stats(&bounds, &cfg, &sdf, Some(&observed), None)?;
        println!(
            "observed (60 keyframes): bitmap {:.3} s ({} of {} cells), extraction {:.3} s wall, {:.2} s CPU, SDF evaluations {}, {} faces",
            build_s,
            grid.count_observed(),
            grid.grid().num_cells(),
            t.elapsed().as_secs_f64(),
            cpu_s() - c,
            stats.sdf_evaluations,
            mesh.num_faces()
        );
        Ok(())
    }).map_err(|e| e as Box<dyn std::error::Error>)?;
    println!("peak RSS {:.0} MiB", peak_rss_mib());
    Ok(())
}
