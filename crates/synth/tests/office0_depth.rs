//! The renderer check: Replica office0's decimated mesh, ray cast at pose 0
//! of `traj.txt` with the Replica camera, against the dataset's own `depth000000.png`.
//!
//! Measured (see NOTES.md): median |Δ| = 1.36 mm with the project's pixel convention (centres at
//! integer coordinates, cx = 599.5), and 0.18 mm with centres at +0.5 (effective cx = 599.0,
//! cy = 339.0), which is how Replica's renderer placed its rays. The residual is the mesh
//! decimation (25k vertices); the PNG's 1/6553.5 m steps add < 0.1 mm. Bounds leave 2× margin.

#![allow(clippy::unwrap_used)] // test helpers outside #[test] functions

use s3slam_io::Dataset;
use s3slam_io::testdata::shared_data_dir;
use s3slam_math::PinholeCamera;
use s3slam_synth::{SyntheticSequence, camera_preset, load_trajectory};

fn median_abs_diff_m(a: &[f32], b: &[f32]) -> (f64, usize) {
    let mut d: Vec<f64> =
        a.iter().zip(b).filter(|(x, y)| **x > 0.0 && **y > 0.0).map(|(x, y)| (x - y).abs() as f64).collect();
    d.sort_by(|x, y| x.total_cmp(y));
    (d[d.len() / 2], d.len())
}

#[test]
fn office0_mesh_reproduces_the_dataset_depth_at_pose_0() {
    let root = shared_data_dir().unwrap().join("replica-office0");
    let mesh = s3slam_io::read_ply(&root.join("office0_mesh.ply")).unwrap();
    let traj = load_trajectory(&root.join("office0/traj.txt")).unwrap();
    assert_eq!(traj.len(), 2000);
    let png = image::open(root.join("office0/results/depth000000.png")).unwrap().into_luma16();
    let gt_m: Vec<f32> = png.as_raw().iter().map(|&v| (v as f64 / 6553.5) as f32).collect();
    let cam = camera_preset("replica").unwrap();
    assert_eq!((png.width(), png.height()), (cam.width, cam.height));
    let first = Some(traj.poses[0]);
    let render = |c: PinholeCamera| {
        let seq = SyntheticSequence::new(
            "office0",
            &mesh,
            c,
            s3slam_math::Trajectory::new(first.into_iter().collect()),
            None,
        )
        .unwrap();
        seq.frame(0).unwrap().depth_m
    };
    let (nominal, n) = median_abs_diff_m(&render(cam), &gt_m);
    let (shifted, _) = median_abs_diff_m(&render(PinholeCamera { cx: cam.cx - 0.5, cy: cam.cy - 0.5, ..cam }), &gt_m);
    println!(
        "office0 pose 0: median |depth diff| {:.2} mm (centres at integers), {:.2} mm (centres at +0.5), {n} px",
        nominal * 1e3,
        shifted * 1e3
    );
    assert!(n > cam.num_pixels() * 95 / 100, "only {n} pixels valid in both");
    assert!(nominal < 0.003, "median {nominal} m");
    assert!(shifted < 0.0005, "median {shifted} m");
    assert!(shifted < nominal / 3.0, "the half-pixel shift is what Replica's renderer did");
}
