//! Renders Replica office0's decimated mesh at pose 0 and compares with the dataset's depth
//! (the check of issue 2, part 4), for both pixel-centre conventions; then times `--frames N`
//! renders at 1200×680. Run: `cargo run --release -p s3slam-synth --example office0_check -- --frames 30`.

use s3slam_io::{Dataset, testdata::shared_data_dir};
use s3slam_math::PinholeCamera;
use s3slam_synth::{SyntheticSequence, camera_preset, load_trajectory};
use std::time::Instant;

fn median_abs_diff(a: &[f32], b: &[f32]) -> (f64, usize) {
    let mut d: Vec<f64> = a.iter().zip(b).filter(|(x, y)| **x > 0.0 && **y > 0.0).map(|(x, y)| (x - y).abs() as f64).collect();
    d.sort_by(|x, y| x.total_cmp(y));
    (d.get(d.len() / 2).copied().unwrap_or(f64::NAN), d.len())
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let frames: usize = std::env::args().skip_while(|a| a != "--frames").nth(1).map_or(Ok(0), |s| s.parse())?;
    let root = shared_data_dir().join("replica-office0");
    let t0 = Instant::now();
    let mesh = s3slam_io::read_ply(&root.join("office0_mesh.ply"))?;
    let traj = load_trajectory(&root.join("office0/traj.txt"))?;
    println!("mesh: {} vertices, {} faces, read in {:.3} s", mesh.num_vertices(), mesh.num_faces(), t0.elapsed().as_secs_f64());
    let img = image::open(root.join("office0/results/depth000000.png"))?.into_luma16();
    let gt: Vec<f32> = img.as_raw().iter().map(|&v| (v as f64 / 6553.5) as f32).collect();
    let cam = camera_preset("replica").ok_or("no preset")?;
    for (label, c) in [
        ("centres at integers (cx = 599.5)", cam),
        ("centres at +0.5 (cx = 599.0)", PinholeCamera { cx: cam.cx - 0.5, cy: cam.cy - 0.5, ..cam }),
        ("centres at -0.5 (cx = 600.0)", PinholeCamera { cx: cam.cx + 0.5, cy: cam.cy + 0.5, ..cam }),
    ] {
        let t = Instant::now();
        let seq = SyntheticSequence::new("office0", &mesh, c, traj.clone(), None)?;
        let build = t.elapsed().as_secs_f64();
        let t = Instant::now();
        let f = seq.frame(0)?;
        let render = t.elapsed().as_secs_f64();
        let (med, n) = median_abs_diff(&f.depth_m, &gt);
        let mut d: Vec<f64> = f.depth_m.iter().zip(&gt).filter(|(x, y)| **x > 0.0 && **y > 0.0).map(|(x, y)| (x - y).abs() as f64).collect();
        d.sort_by(|x, y| x.total_cmp(y));
        let p90 = d[d.len() * 9 / 10];
        let within_1cm = d.iter().filter(|&&x| x < 0.01).count() as f64 / d.len() as f64;
        let only_render = f.depth_m.iter().zip(&gt).filter(|(x, y)| **x > 0.0 && **y == 0.0).count();
        let only_gt = f.depth_m.iter().zip(&gt).filter(|(x, y)| **x == 0.0 && **y > 0.0).count();
        println!(
            "{label}: median |Δ| = {:.2} mm, p90 = {:.2} mm, <1 cm: {:.1} %, over {n} px (render-only {only_render}, gt-only {only_gt}); BVH {build:.3} s, frame {render:.3} s",
            med * 1000.0,
            p90 * 1000.0,
            within_1cm * 100.0
        );
    }
    if frames > 0 {
        let seq = SyntheticSequence::new("office0", &mesh, cam, traj, None)?;
        let t = Instant::now();
        let mut valid = 0usize;
        for i in 0..frames {
            valid += seq.frame(i)?.num_valid_depth(100.0);
        }
        let s = t.elapsed().as_secs_f64();
        println!(
            "rendered {frames} frames 1200x680 in {s:.2} s: {:.1} ms/frame, {:.2} Mrays/s, {} threads ({} valid px/frame)",
            1000.0 * s / frames as f64,
            frames as f64 * cam.num_pixels() as f64 / s / 1e6,
            rayon::current_num_threads(),
            valid / frames
        );
    }
    Ok(())
}
