//! Prints the procedural room's size and the cost of rendering it: BVH build, and frames of the
//! default trajectory at the `small` (320×240) and `kinect` (640×480) presets, with and without
//! depth noise. Run: `cargo run --release -p s3slam-synth --example room_render`.

use s3slam_io::Dataset;
use s3slam_synth::{DepthNoise, SyntheticSequence, camera_preset, default_trajectory, procedural_room};
use std::time::Instant;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let t = Instant::now();
    let mesh = procedural_room(0);
    println!(
        "room: {} vertices, {} faces, built in {:.3} s",
        mesh.num_vertices(),
        mesh.num_faces(),
        t.elapsed().as_secs_f64()
    );
    for preset in ["small", "kinect"] {
        let cam = camera_preset(preset).ok_or("preset")?;
        for noise in [None, Some(DepthNoise::default())] {
            let t = Instant::now();
            let seq = SyntheticSequence::new("room", &mesh, cam, default_trajectory(60), noise)?;
            let build = t.elapsed().as_secs_f64();
            let t = Instant::now();
            for i in 0..seq.len() {
                seq.frame(i)?;
            }
            let per_frame = t.elapsed().as_secs_f64() / seq.len() as f64;
            println!(
                "{preset} {}x{} noise {}: BVH {build:.3} s, {:.1} ms/frame ({} threads)",
                cam.width,
                cam.height,
                noise.is_some(),
                per_frame * 1e3,
                rayon::current_num_threads()
            );
        }
    }
    Ok(())
}
