//! The writers' folders through the io crate's readers (format auto-detection included): frames,
//! depth (to the layout's quantisation), colour, camera and ground-truth poses come back.

#![allow(clippy::unwrap_used)] // test helpers outside #[test] functions

use s3slam_io::{Dataset, DatasetFormat, ReaderOptions, detect_format, open_dataset};
use s3slam_math::PinholeCamera;
use s3slam_synth::{Layout, SyntheticSequence, WriteOptions, default_trajectory, procedural_room, write_sequence};
use std::path::PathBuf;

struct TempDir(PathBuf);
impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

fn check(layout: Layout, format: DatasetFormat, depth_step_m: f32, colour_tol: f64) {
    let dir = TempDir(std::env::temp_dir().join(format!("s3slam-synth-rb-{}-{}", layout.name(), std::process::id())));
    let _ = std::fs::remove_dir_all(&dir.0);
    let cam = PinholeCamera { width: 64, height: 48, fx: 52.5, fy: 52.5, cx: 31.5, cy: 23.5 };
    let seq = SyntheticSequence::new("<procedural>", &procedural_room(3), cam, default_trajectory(4), None).unwrap();
    let opts =
        WriteOptions { tum_jitter_s: if layout == Layout::Tum { 0.005 } else { 0.0 }, ..WriteOptions::default() };
    write_sequence(&seq, &dir.0, layout, &opts).unwrap();
    assert_eq!(detect_format(&dir.0).unwrap(), format);
    let back = open_dataset(&dir.0, None, &ReaderOptions::default()).unwrap();
    assert_eq!(back.len(), 4, "{}", back.name());
    let c = back.camera();
    assert_eq!((c.width, c.height, c.fx, c.fy, c.cx, c.cy), (cam.width, cam.height, cam.fx, cam.fy, cam.cx, cam.cy));
    for i in 0..4 {
        let (want, got) = (seq.frame(i).unwrap(), back.frame(i).unwrap());
        for (a, b) in want.depth_m.iter().zip(&got.depth_m) {
            assert!((a - b).abs() <= 0.5 * depth_step_m + 1e-6, "{layout:?} frame {i}: depth {a} vs {b}");
        }
        let err = want
            .rgb
            .as_flattened()
            .iter()
            .zip(got.rgb.as_flattened())
            .map(|(a, b)| (*a as f64 - *b as f64).abs())
            .sum::<f64>()
            / (3 * want.rgb.len()) as f64;
        assert!(err <= colour_tol, "{layout:?} frame {i}: mean colour error {err}");
        let (p, q) = (want.world_from_cam_gt.unwrap(), got.world_from_cam_gt.unwrap());
        assert!((p.translation - q.translation).norm() < 1e-6, "{layout:?} frame {i}: pose");
        assert!((p.inverse() * q).rotation.angle() < 1e-6);
    }
}

#[test]
fn replica_folder_reads_back() {
    check(Layout::Replica, DatasetFormat::Replica, 1.0 / 6553.5, 6.0);
}

#[test]
fn tum_folder_reads_back() {
    check(Layout::Tum, DatasetFormat::Tum, 1.0 / 5000.0, 0.0);
}

#[test]
fn seven_scenes_folder_reads_back() {
    check(Layout::SevenScenes, DatasetFormat::SevenScenes, 1e-3, 0.0);
}
