//! Renders Replica office0's decimated mesh at pose 0 and compares with the dataset's depth
//! (the check of `tests/office0_depth.rs`), for both pixel-centre conventions; then times `--frames N`
//! renders at 1200×680, and with `--write DIR` writes them through `synth_from_mesh` as a Replica
//! folder and reads it back. Run:
//! `cargo run --release -p s3slam-synth --example office0_check -- --frames 300 --write /tmp/office0-synth`.

use s3slam_io::{Dataset, testdata::shared_data_dir};
use s3slam_math::PinholeCamera;
use s3slam_synth::{Layout, SynthOptions, SyntheticSequence, camera_preset, load_trajectory, synth_from_mesh};
use std::time::Instant;

fn median_abs_diff(a: &[f32], b: &[f32]) -> (f64, usize) {
    let mut d: Vec<f64> =
        a.iter().zip(b).filter(|(x, y)| **x > 0.0 && **y > 0.0).map(|(x, y)| (x - y).abs() as f64).collect();
    d.sort_by(|x, y| x.total_cmp(y));
    (d.get(d.len() / 2).copied().unwrap_or(f64::NAN), d.len())
}

/// CPU seconds used by this process so far (Linux `/proc/self/stat`, 100 Hz ticks), to tell
/// our own cost from other load on a shared machine.
fn process_cpu_s() -> f64 {
    let stat = std::fs::read_to_string("/proc/self/stat").unwrap_or_default();
    let after_name = stat.rsplit(')').next().unwrap_or("");
    // Fields 14 and 15 of the line (utime, stime) are the 12th and 13th after the name.
    let field = |k: usize| after_name.split_whitespace().nth(k).and_then(|x| x.parse::<f64>().ok());
    field(11).zip(field(12)).map_or(f64::NAN, |(u, s)| (u + s) / 100.0)
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let arg = |name: &str| std::env::args().skip_while(|a| a != name).nth(1);
    let frames: usize = arg("--frames").map_or(Ok(0), |s| s.parse())?;
    let write_dir = arg("--write");
    let root = shared_data_dir()?.join("replica-office0");
    let t0 = Instant::now();
    let mesh = s3slam_io::read_ply(&root.join("office0_mesh.ply"))?;
    let traj = load_trajectory(&root.join("office0/traj.txt"))?;
    println!(
        "mesh: {} vertices, {} faces, read in {:.3} s",
        mesh.num_vertices(),
        mesh.num_faces(),
        t0.elapsed().as_secs_f64()
    );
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
        let mut d: Vec<f64> = f
            .depth_m
            .iter()
            .zip(&gt)
            .filter(|(x, y)| **x > 0.0 && **y > 0.0)
            .map(|(x, y)| (x - y).abs() as f64)
            .collect();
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
        let cpu0 = process_cpu_s();
        let mut valid = 0usize;
        for i in 0..frames {
            valid += seq.frame(i)?.num_valid_depth(100.0);
        }
        let s = t.elapsed().as_secs_f64();
        let cpu = process_cpu_s() - cpu0;
        println!(
            "rendered {frames} frames 1200x680 in {s:.2} s wall, {cpu:.2} s CPU: {:.1} ms/frame, {:.2} Mrays/s, {} threads ({} valid px/frame)",
            1000.0 * s / frames as f64,
            frames as f64 * cam.num_pixels() as f64 / s / 1e6,
            rayon::current_num_threads(),
            valid / frames
        );
    }
    if let (Some(dir), true) = (write_dir, frames > 0) {
        let mut opts = SynthOptions::new(Layout::Replica, &dir);
        opts.mesh = Some(root.join("office0_mesh.ply"));
        opts.trajectory = Some(root.join("office0/traj.txt"));
        opts.num_frames = Some(frames);
        opts.camera = cam;
        let t = Instant::now();
        let cpu0 = process_cpu_s();
        let summary = synth_from_mesh(&opts, &|_| {})?;
        let s = t.elapsed().as_secs_f64();
        let cpu = process_cpu_s() - cpu0;
        println!(
            "synth_from_mesh: {} frames rendered + encoded in {s:.2} s wall, {cpu:.2} s CPU ({:.1} ms/frame wall) -> {}",
            summary.frames,
            1000.0 * s / frames as f64,
            dir
        );
        let back = s3slam_io::open_dataset(std::path::Path::new(&dir), None, &s3slam_io::ReaderOptions::default())?;
        let last = back.frame(back.len() - 1)?;
        println!(
            "read back: {} ({} frames, last has {} valid depth px)",
            back.name(),
            back.len(),
            last.num_valid_depth(100.0)
        );
    }
    Ok(())
}
