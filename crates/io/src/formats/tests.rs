//! Reader tests: the real sequences in the shared data (7-Scenes redkitchen, SUN3D studyroom,
//! Replica office0, the TUM fr1/rpy head), generated TUM and ScanNet fixtures with hand-computed
//! expectations, and one test per kind of bad input (each error must name the file and the problem).
//! Not verified here: real ScanNet sequences (none exist on this machine).

use super::*;
use crate::resample::RemapTable;
use crate::testdata::ScratchDir;
use crate::testdata::shared_data_dir;
use crate::{Frame, Prefetcher};
use image::{ImageBuffer, Luma, Rgb};
use s3slam_math::Se3;
use std::path::PathBuf;
use std::sync::Arc;

/// A fresh, empty temporary folder unique to this test process and `name`, removed when dropped.
fn fresh_dir(name: &str) -> ScratchDir {
    ScratchDir::new(&format!("io-{name}"))
}

/// A sequence folder made by a fixture, inside the scratch folder that is removed with it.
struct Fixture {
    path: PathBuf,
    _scratch: ScratchDir,
}

impl std::ops::Deref for Fixture {
    type Target = Path;
    fn deref(&self) -> &Path {
        &self.path
    }
}

impl AsRef<Path> for Fixture {
    fn as_ref(&self) -> &Path {
        &self.path
    }
}

fn write_rgb(path: &Path, w: u32, h: u32, f: impl Fn(u32, u32) -> [u8; 3]) {
    std::fs::create_dir_all(path.parent().unwrap()).unwrap();
    ImageBuffer::<Rgb<u8>, Vec<u8>>::from_fn(w, h, |x, y| Rgb(f(x, y))).save(path).unwrap();
}

fn write_depth(path: &Path, w: u32, h: u32, f: impl Fn(u32, u32) -> u16) {
    std::fs::create_dir_all(path.parent().unwrap()).unwrap();
    ImageBuffer::<Luma<u16>, Vec<u16>>::from_fn(w, h, |x, y| Luma([f(x, y)])).save(path).unwrap();
}

fn write(path: &Path, text: &str) {
    std::fs::create_dir_all(path.parent().unwrap()).unwrap();
    std::fs::write(path, text).unwrap();
}

/// Row-major text of a pose, 4 lines of 4 numbers.
fn matrix_text(p: &Se3) -> String {
    let m = p.to_matrix4();
    (0..4).map(|r| format!("{} {} {} {}\n", m[(r, 0)], m[(r, 1)], m[(r, 2)], m[(r, 3)])).collect()
}

fn pose(k: usize) -> Se3 {
    Se3::exp(&s3slam_math::Tangent6::new(0.1 * k as f64, -0.2, 0.3, 0.05 * k as f64, 0.1, -0.02))
}

fn assert_err_mentions(e: IoError, needles: &[&str]) {
    let msg = e.to_string();
    for n in needles {
        assert!(msg.contains(n), "error `{msg}` lacks `{n}`");
    }
}

fn err_of<T>(r: Result<T, IoError>) -> IoError {
    match r {
        Ok(_) => panic!("expected an error"),
        Err(e) => e,
    }
}

fn assert_poses_close(a: &Se3, b: &Se3) {
    let d = (a.to_matrix4() - b.to_matrix4()).abs().max();
    assert!(d < 1e-9, "poses differ by {d}");
}

// ---------------------------------------------------------------- real data

#[test]
fn seven_scenes_redkitchen() {
    let dir = shared_data_dir().unwrap().join("7scenes-redkitchen");
    assert_eq!(detect_format(&dir).unwrap(), DatasetFormat::SevenScenes);
    let ds = open_dataset(&dir, None, &ReaderOptions::default()).unwrap();
    assert_eq!(ds.len(), 300);
    let cam = ds.camera();
    assert_eq!((cam.width, cam.height, cam.fx, cam.fy, cam.cx, cam.cy), (640, 480, 585.0, 585.0, 320.0, 240.0));
    let f = ds.frame(150).unwrap();
    assert_eq!((f.index, f.width, f.height, f.rgb.len(), f.depth_m.len()), (150, 640, 480, 640 * 480, 640 * 480));
    assert!((f.timestamp - 5.0).abs() < 1e-12);
    // Depth equals raw / 1000 with 0 and 65535 read as no measurement, checked on the raw PNG.
    let raw = image::open(dir.join("frame-000150.depth.png")).unwrap().into_luma16();
    for (d, r) in f.depth_m.iter().zip(raw.as_raw()) {
        let want = if *r == 0 || *r == u16::MAX { 0.0 } else { *r as f32 / 1000.0 };
        assert_eq!(*d, want);
    }
    let valid = f.num_valid_depth(10.0);
    assert!(valid > 640 * 480 / 2, "only {valid} valid depths");
    let gt = f.world_from_cam_gt.unwrap();
    let pose_path = dir.join("frame-000150.pose.txt");
    let m = super::common::parse_matrix_text(&std::fs::read_to_string(&pose_path).unwrap(), &pose_path, 16).unwrap();
    assert!((gt.translation.x - m[3]).abs() < 1e-12 && (gt.translation.z - m[11]).abs() < 1e-12);
    assert!(ds.notes().is_empty());
}

/// How strongly colour edges sit on depth edges: the mean Sobel magnitude of the grey image at depth
/// discontinuities (Sobel magnitude of depth > 0.8 m, i.e. a jump of about 20 cm, with all of the 5 × 5
/// neighbourhood measured), over its mean at every fully measured pixel; 30 px borders left out.
fn colour_on_depth_edges(rgb: &[[u8; 3]], depth_m: &[f32], w: usize, h: usize, keep: &[bool]) -> f64 {
    let grey: Vec<f64> = rgb.iter().map(|p| 0.299 * p[0] as f64 + 0.587 * p[1] as f64 + 0.114 * p[2] as f64).collect();
    let sobel = |img: &dyn Fn(usize) -> f64, i: usize| {
        let a = |dr: isize, dc: isize| img((i as isize + dr * w as isize + dc) as usize);
        let gx = a(-1, 1) + 2.0 * a(0, 1) + a(1, 1) - a(-1, -1) - 2.0 * a(0, -1) - a(1, -1);
        let gy = a(1, -1) + 2.0 * a(1, 0) + a(1, 1) - a(-1, -1) - 2.0 * a(-1, 0) - a(-1, 1);
        gx.hypot(gy)
    };
    let (mut edge, mut n_edge, mut all, mut n_all) = (0.0, 0usize, 0.0, 0usize);
    for r in 30..h - 30 {
        for c in 30..w - 30 {
            let i = r * w + c;
            if !keep[i] {
                continue;
            }
            let measured = (-2..=2isize)
                .all(|dr| (-2..=2isize).all(|dc| depth_m[(i as isize + dr * w as isize + dc) as usize] > 0.0));
            if !measured {
                continue;
            }
            let g = sobel(&|j| grey[j], i);
            all += g;
            n_all += 1;
            if sobel(&|j| depth_m[j] as f64, i) > 0.8 {
                edge += g;
                n_edge += 1;
            }
        }
    }
    assert!(n_edge > 100 && n_all > 10_000, "too few pixels ({n_edge} edge, {n_all} measured)");
    (edge / n_edge as f64) / (all / n_all as f64)
}

/// The real TUM fr1/rpy head: the fr1 camera applies, colour is undistorted, and depth (registered 1:1
/// to the raw colour grid by the driver) takes the same map. Evidence on the real files: colour edges
/// sit on depth edges better when both images are undistorted, or both raw, than when only colour is
/// (the reader's behaviour before depth was undistorted too). Measured over the 60 frames, where the
/// map moves pixels by 2 px or more: 1.72 (both undistorted), 1.67 (both raw), 1.45 (colour only).
#[test]
fn tum_fr1_rpy_head_undistorts_colour_and_depth_together() {
    let dir = shared_data_dir().unwrap().join("rgbd_dataset_freiburg1_rpy_head");
    let ds = open_dataset(&dir, None, &ReaderOptions::default()).unwrap();
    let raw = open_dataset(&dir, None, &ReaderOptions { undistort: false, ..Default::default() }).unwrap();
    assert_eq!(ds.len(), 60);
    assert!(ds.name().contains("fr1"), "{}", ds.name());
    let cam = ds.camera();
    assert_eq!((cam.fx, cam.fy, cam.cx, cam.cy), (517.3, 516.5, 318.6, 255.3));
    let (w, h) = (cam.width as usize, cam.height as usize);
    let (mut both, mut both_raw, mut colour_only) = (0.0, 0.0, 0.0);
    let frames: Vec<usize> = (0..60).collect();
    // Only where the map moves a pixel by 2 px or more: near the centre all three pairings agree.
    let map = RemapTable::undistort(&cam, &TumCamera::Fr1.distortion());
    let keep: Vec<bool> = (0..w * h)
        .map(|i| {
            let [u, v] = map.src_uv[i];
            (u - (i % w) as f32).hypot(v - (i / w) as f32) >= 2.0
        })
        .collect();
    for &i in &frames {
        let (f, r) = (ds.frame(i).unwrap(), raw.frame(i).unwrap());
        assert_ne!(f.rgb, r.rgb, "frame {i}: colour was not undistorted");
        assert_ne!(f.depth_m, r.depth_m, "frame {i}: depth was not undistorted");
        // Nearest neighbour: every undistorted depth is a raw depth, never a blend.
        let mut raw_values: Vec<u32> = r.depth_m.iter().map(|d| d.to_bits()).collect();
        raw_values.sort_unstable();
        assert!(f.depth_m.iter().all(|d| *d == 0.0 || raw_values.binary_search(&d.to_bits()).is_ok()));
        both += colour_on_depth_edges(&f.rgb, &f.depth_m, w, h, &keep);
        both_raw += colour_on_depth_edges(&r.rgb, &r.depth_m, w, h, &keep);
        colour_only += colour_on_depth_edges(&f.rgb, &r.depth_m, w, h, &keep);
    }
    let n = frames.len() as f64;
    let (both, both_raw, colour_only) = (both / n, both_raw / n, colour_only / n);
    assert!(both > 1.08 * colour_only, "undistorted pair {both:.3} vs colour only {colour_only:.3}");
    assert!(both_raw > 1.08 * colour_only, "raw pair {both_raw:.3} vs colour only {colour_only:.3}");
}

#[test]
fn sun3d_studyroom_keeps_frame_numbers_and_finds_the_intrinsics_one_level_up() {
    let dir = shared_data_dir().unwrap().join("sun3d-studyroom/seq-01");
    let ds = open_dataset(&dir, Some(DatasetFormat::SevenScenes), &ReaderOptions::default()).unwrap();
    assert_eq!(ds.len(), 5);
    let cam = ds.camera();
    assert_eq!((cam.width, cam.height, cam.fx, cam.cx, cam.cy), (640, 480, 570.342205, 320.0, 240.0));
    let stamps: Vec<f64> = (0..5).map(|i| ds.frame(i).unwrap().timestamp * 30.0).collect();
    for (s, want) in stamps.iter().zip([0.0, 1.0, 2.0, 116.0, 422.0]) {
        assert!((s - want).abs() < 1e-9, "{stamps:?}");
    }
    let f = ds.frame(3).unwrap();
    assert!(f.rgb.iter().any(|c| c != &f.rgb[0]));
    assert!(f.world_from_cam_gt.is_some());
}

#[test]
fn replica_office0_with_a_longer_trajectory() {
    let dir = shared_data_dir().unwrap().join("replica-office0/office0");
    assert_eq!(detect_format(&dir).unwrap(), DatasetFormat::Replica);
    let ds = open_dataset(&dir, None, &ReaderOptions::default()).unwrap();
    assert_eq!(ds.len(), 4);
    let notes = ds.notes();
    assert!(notes.iter().any(|n| n.contains("2000 poses for 4 images")), "{notes:?}");
    let cam = ds.camera();
    assert_eq!((cam.width, cam.height, cam.fx, cam.fy, cam.cx, cam.cy), (1200, 680, 600.0, 600.0, 599.5, 339.5));
    let f = ds.frame(3).unwrap();
    let raw = image::open(dir.join("results/depth000003.png")).unwrap().into_luma16();
    let k = 400 * 1200 + 500;
    assert_eq!(f.depth_m[k], raw.as_raw()[k] as f32 / 6553.5_f32);
    assert!(f.num_valid_depth(20.0) > 1200 * 680 * 9 / 10);
    // Frame 3 takes line 4 of traj.txt.
    let traj = crate::trajectory::read_replica_traj(&dir.join("traj.txt"), None).unwrap();
    assert_poses_close(&f.world_from_cam_gt.unwrap(), &traj.poses[3].world_from_cam);
    assert!((f.timestamp - 0.1).abs() < 1e-12);
}

#[test]
fn prefetched_frames_equal_direct_reads_and_bench_reports() {
    let dir = shared_data_dir().unwrap().join("sun3d-studyroom/seq-01");
    let ds: Arc<dyn Dataset> = Arc::from(open_dataset(&dir, None, &ReaderOptions::default()).unwrap());
    let pre: Vec<Frame> = Prefetcher::all(ds.clone(), 2).unwrap().map(|r| r.unwrap()).collect();
    assert_eq!(pre.len(), 5);
    for (i, f) in pre.iter().enumerate() {
        assert_eq!(f, &ds.frame(i).unwrap());
    }
    let report = crate::bench_io(ds.as_ref(), 3);
    assert_eq!((report.frames, report.errors, report.width), (3, 0, 640));
    assert!(report.decode_ms_median > 0.0 && report.prefetched_fps > 0.0 && report.overlap_ms_per_frame > 0.0);
    assert!(serde_json::to_string(&report).unwrap().contains("\"decode_ms_median\""));
}

// ---------------------------------------------------------------- 7-Scenes fixtures and bad input

/// A 3-frame 7-Scenes folder of 8×6 images; depth (x, y) = 100·x + y + 1 mm, except 0 and 65535
/// at two pixels.
fn seven_scenes_fixture(name: &str) -> Fixture {
    let scratch = fresh_dir(name);
    let dir = scratch.to_path_buf();
    for k in 0..3 {
        write_rgb(&dir.join(format!("frame-{k:06}.color.png")), 8, 6, |x, y| [x as u8, y as u8, k as u8]);
        write_depth(&dir.join(format!("frame-{k:06}.depth.png")), 8, 6, |x, y| match (x, y) {
            (0, 0) => 0,
            (1, 0) => u16::MAX,
            _ => (100 * x + y + 1) as u16,
        });
        write(&dir.join(format!("frame-{k:06}.pose.txt")), &matrix_text(&pose(k)));
    }
    write(&dir.join("camera-intrinsics.txt"), "5 0 3.5\n0 6 2.5\n0 0 1\n");
    Fixture { path: dir, _scratch: scratch }
}

#[test]
fn seven_scenes_fixture_reads_exact_values() {
    let dir = seven_scenes_fixture("7s-good");
    let ds = open_dataset(&dir, None, &ReaderOptions { fps: 10.0, ..Default::default() }).unwrap();
    assert_eq!(ds.len(), 3);
    assert_eq!(ds.camera(), s3slam_math::PinholeCamera::new(8, 6, 5.0, 6.0, 3.5, 2.5).unwrap());
    let f = ds.frame(2).unwrap();
    assert_eq!((f.depth_at(0, 0), f.depth_at(1, 0)), (0.0, 0.0));
    assert_eq!(f.depth_at(3, 4), 0.305);
    assert_eq!(f.rgb_at(7, 5), [7, 5, 2]);
    assert!((f.timestamp - 0.2).abs() < 1e-12);
    assert_poses_close(&f.world_from_cam_gt.unwrap(), &pose(2));
    assert!(matches!(ds.frame(3), Err(IoError::FrameOutOfRange { index: 3, len: 3 })));
}

#[test]
fn missing_and_extra_frames_are_errors() {
    let dir = seven_scenes_fixture("7s-missing");
    std::fs::remove_file(dir.join("frame-000001.depth.png")).unwrap();
    assert_err_mentions(
        err_of(open_dataset(&dir, None, &ReaderOptions::default())),
        &["frame 1", "frame-000001.color.png", "depth"],
    );

    let dir = seven_scenes_fixture("7s-extra");
    write_depth(&dir.join("frame-000007.depth.png"), 8, 6, |_, _| 1000);
    assert_err_mentions(
        err_of(open_dataset(&dir, None, &ReaderOptions::default())),
        &["frame 7", "frame-000007.depth.png", "colour"],
    );

    let dir = seven_scenes_fixture("7s-no-pose");
    std::fs::remove_file(dir.join("frame-000002.pose.txt")).unwrap();
    assert_err_mentions(err_of(open_dataset(&dir, None, &ReaderOptions::default())), &["frame 2", "pose"]);

    let dir = seven_scenes_fixture("7s-no-k");
    std::fs::remove_file(dir.join("camera-intrinsics.txt")).unwrap();
    assert_err_mentions(
        err_of(open_dataset(&dir, None, &ReaderOptions::default())),
        &["7s-no-k", "camera-intrinsics.txt"],
    );
}

#[test]
fn corrupt_images_are_errors_naming_the_file() {
    let dir = seven_scenes_fixture("7s-corrupt");
    let depth = dir.join("frame-000001.depth.png");
    let mut bytes = std::fs::read(&depth).unwrap();
    bytes.truncate(bytes.len() / 2);
    std::fs::write(&depth, &bytes).unwrap();
    write(&dir.join("frame-000002.color.png"), "this is not an image");
    let ds = open_dataset(&dir, None, &ReaderOptions::default()).unwrap();
    assert!(ds.frame(0).is_ok());
    assert_err_mentions(err_of(ds.frame(1)), &["frame-000001.depth.png", "bad image"]);
    assert_err_mentions(err_of(ds.frame(2)), &["frame-000002.color.png", "not a PNG or JPEG"]);

    // A colour PNG where depth should be, and a truncated JPEG.
    let dir = seven_scenes_fixture("7s-kind");
    write_rgb(&dir.join("frame-000000.depth.png"), 8, 6, |_, _| [1, 2, 3]);
    let ds = open_dataset(&dir, None, &ReaderOptions::default()).unwrap();
    assert_err_mentions(err_of(ds.frame(0)), &["frame-000000.depth.png", "16-bit single-channel"]);
    std::fs::remove_file(dir.join("frame-000001.color.png")).unwrap();
    let jpg = dir.join("frame-000001.color.jpg");
    write_rgb(&jpg, 8, 6, |x, _| [x as u8 * 30, 0, 0]);
    let bytes = std::fs::read(&jpg).unwrap();
    std::fs::write(&jpg, &bytes[..bytes.len() / 3]).unwrap();
    let ds = open_dataset(&dir, None, &ReaderOptions::default()).unwrap();
    assert_err_mentions(err_of(ds.frame(1)), &["frame-000001.color.jpg", "bad image"]);
}

#[test]
fn colour_and_depth_of_different_sizes_is_an_error() {
    let dir = seven_scenes_fixture("7s-size");
    write_rgb(&dir.join("frame-000001.color.png"), 10, 6, |_, _| [0, 0, 0]);
    write_depth(&dir.join("frame-000002.depth.png"), 4, 3, |_, _| 1000);
    write_rgb(&dir.join("frame-000002.color.png"), 4, 3, |_, _| [0, 0, 0]);
    let ds = open_dataset(&dir, None, &ReaderOptions::default()).unwrap();
    assert_err_mentions(err_of(ds.frame(1)), &["frame-000001.color.png", "colour is 10x6", "8x6"]);
    // Registered with each other but not with the rest of the sequence.
    assert_err_mentions(err_of(ds.frame(2)), &["frame-000002.depth.png", "4x3", "camera is 8x6"]);
}

#[test]
fn unparsable_and_non_finite_poses_are_errors() {
    let dir = seven_scenes_fixture("7s-pose-text");
    write(&dir.join("frame-000001.pose.txt"), "1 0 0 0\n0 1 0 zero\n0 0 1 0\n0 0 0 1\n");
    assert_err_mentions(
        err_of(open_dataset(&dir, None, &ReaderOptions::default())),
        &["frame-000001.pose.txt:2", "`zero`"],
    );

    for bad in ["nan", "inf", "-inf"] {
        let dir = seven_scenes_fixture(&format!("7s-pose-{bad}"));
        write(&dir.join("frame-000001.pose.txt"), &format!("1 0 0 {bad}\n0 1 0 0\n0 0 1 0\n0 0 0 1\n"));
        assert_err_mentions(
            err_of(open_dataset(&dir, None, &ReaderOptions::default())),
            &["frame-000001.pose.txt", "non-finite"],
        );
    }
    let dir = seven_scenes_fixture("7s-pose-shear");
    write(&dir.join("frame-000000.pose.txt"), "1 0.5 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n");
    assert_err_mentions(
        err_of(open_dataset(&dir, None, &ReaderOptions::default())),
        &["frame-000000.pose.txt", "rotation"],
    );
    let dir = seven_scenes_fixture("7s-pose-short");
    write(&dir.join("frame-000000.pose.txt"), "1 0 0 0\n0 1 0 0\n0 0 1 0\n");
    assert_err_mentions(
        err_of(open_dataset(&dir, None, &ReaderOptions::default())),
        &["frame-000000.pose.txt", "expected 16 numbers, found 12"],
    );
}

#[test]
fn missing_folder_and_unknown_layout_are_errors() {
    let missing = std::env::temp_dir().join("s3slam-io-definitely-missing-folder");
    assert_err_mentions(
        err_of(open_dataset(&missing, None, &ReaderOptions::default())),
        &["definitely-missing-folder"],
    );
    assert_err_mentions(
        err_of(open_dataset(&missing, Some(DatasetFormat::Tum), &ReaderOptions::default())),
        &["definitely-missing-folder"],
    );
    let dir = fresh_dir("unknown-layout");
    write(&dir.join("readme.txt"), "hello");
    assert_err_mentions(
        err_of(detect_format(&dir)),
        &["unknown-layout", "unknown dataset layout", "rgb.txt", "traj.txt"],
    );
    // Named explicitly, the reader says what it misses.
    assert_err_mentions(
        err_of(open_dataset(&dir, Some(DatasetFormat::SevenScenes), &ReaderOptions::default())),
        &["empty", "frame-"],
    );
    assert_err_mentions(
        err_of(open_dataset(&dir, Some(DatasetFormat::Replica), &ReaderOptions::default())),
        &["results"],
    );
    assert_err_mentions(
        err_of(open_dataset(&dir, Some(DatasetFormat::Scannet), &ReaderOptions::default())),
        &["color"],
    );
    assert_err_mentions(
        err_of(open_dataset(&dir, Some(DatasetFormat::Tum), &ReaderOptions::default())),
        &["TUM camera"],
    );
    // The parent of a sequence gets a hint towards the sequence.
    let parent = shared_data_dir().unwrap().join("replica-office0");
    assert_err_mentions(err_of(detect_format(&parent)), &["unknown dataset layout", "office0 looks like replica"]);
    let file = dir.join("readme.txt");
    assert_err_mentions(err_of(open_dataset(&file, None, &ReaderOptions::default())), &["readme.txt", "not a folder"]);
    // Two layouts at once.
    write(&dir.join("rgb.txt"), "");
    write(&dir.join("depth.txt"), "");
    write(&dir.join("traj.txt"), "");
    std::fs::create_dir_all(dir.join("results")).unwrap();
    assert_err_mentions(err_of(detect_format(&dir)), &["ambiguous", "tum and replica"]);
}

#[test]
fn format_names_parse_and_print() {
    for f in DatasetFormat::ALL {
        assert_eq!(f.name().parse::<DatasetFormat>().unwrap(), f);
        assert_eq!(f.to_string(), f.name());
    }
    assert_eq!("3DMatch".parse::<DatasetFormat>().unwrap(), DatasetFormat::SevenScenes);
    assert!("kitti".parse::<DatasetFormat>().unwrap_err().contains("tum, replica, scannet or 7scenes"));
    let opts: ReaderOptions = serde_json::from_str(r#"{"tum_camera": "fr2", "scannet_crop_px": 4}"#).unwrap();
    assert_eq!(opts, ReaderOptions { tum_camera: Some(TumCamera::Fr2), scannet_crop_px: 4, ..Default::default() });
    assert!(serde_json::from_str::<ReaderOptions>(r#"{"tum_cam": "fr2"}"#).is_err());
}

// ---------------------------------------------------------------- Replica fixtures

fn replica_fixture(name: &str, n_images: usize, n_poses: usize) -> Fixture {
    let scratch = fresh_dir(name);
    let dir = scratch.join("seq");
    for k in 0..n_images {
        write_rgb(&dir.join(format!("results/frame{k:06}.jpg")), 12, 8, |_, _| [200, 100, 50]);
        write_depth(&dir.join(format!("results/depth{k:06}.png")), 12, 8, |x, _| 6553 + x as u16);
    }
    let traj: String = (0..n_poses)
        .map(|k| {
            let m = pose(k).to_matrix4();
            (0..16).map(|i| format!("{} ", m[(i / 4, i % 4)])).collect::<String>() + "\n"
        })
        .collect();
    write(&dir.join("traj.txt"), &traj);
    write(
        &dir.join("../cam_params.json"),
        r#"{"camera": {"w": 12, "h": 8, "fx": 6.0, "fy": 6.5, "cx": 5.5, "cy": 3.5, "scale": 6553.5}}"#,
    );
    Fixture { path: dir, _scratch: scratch }
}

#[test]
fn replica_fixture_pairs_images_with_trajectory_lines() {
    let dir = replica_fixture("rep-good", 3, 3);
    let ds = open_dataset(&dir, None, &ReaderOptions::default()).unwrap();
    assert_eq!((ds.len(), ds.camera().fy), (3, 6.5));
    assert!(ds.notes().is_empty(), "{:?}", ds.notes());
    let f = ds.frame(2).unwrap();
    assert_eq!(f.depth_at(2, 3), 6555.0 / 6553.5);
    assert_poses_close(&f.world_from_cam_gt.unwrap(), &pose(2));
    // JPEG is lossy: the flat colour comes back within a few levels.
    assert!(f.rgb.iter().all(|c| c.iter().zip([200u8, 100, 50]).all(|(a, b)| a.abs_diff(b) <= 3)));

    let dir = replica_fixture("rep-long", 2, 5);
    let ds = open_dataset(&dir, None, &ReaderOptions::default()).unwrap();
    assert!(ds.notes()[0].contains("5 poses for 2 images"), "{:?}", ds.notes());

    std::fs::remove_file(dir.join("../cam_params.json")).unwrap();
    let ds = open_dataset(&dir, None, &ReaderOptions::default());
    // The published camera is 1200x680, so the 12x8 fixture no longer fits it.
    assert_err_mentions(err_of(ds), &["depth000000.png", "12x8", "1200x680"]);
}

#[test]
fn replica_bad_input() {
    let dir = replica_fixture("rep-short", 4, 3);
    assert_err_mentions(
        err_of(open_dataset(&dir, None, &ReaderOptions::default())),
        &["traj.txt", "frame 3", "only 3 lines"],
    );

    let dir = replica_fixture("rep-empty", 2, 0);
    assert_err_mentions(err_of(open_dataset(&dir, None, &ReaderOptions::default())), &["traj.txt", "empty"]);

    let dir = replica_fixture("rep-bad-line", 2, 3);
    let text = std::fs::read_to_string(dir.join("traj.txt")).unwrap().replacen("1 ", "1x ", 1);
    write(&dir.join("traj.txt"), &text);
    assert_err_mentions(err_of(open_dataset(&dir, None, &ReaderOptions::default())), &["traj.txt:", "not a number"]);

    let dir = replica_fixture("rep-nan", 2, 3);
    let mut lines: Vec<String> =
        std::fs::read_to_string(dir.join("traj.txt")).unwrap().lines().map(String::from).collect();
    lines[1] = lines[1].replacen(' ', " nan ", 1).split_whitespace().take(16).collect::<Vec<_>>().join(" ");
    write(&dir.join("traj.txt"), &(lines.join("\n") + "\n"));
    assert_err_mentions(err_of(open_dataset(&dir, None, &ReaderOptions::default())), &["traj.txt:2", "NaN"]);

    let dir = replica_fixture("rep-no-depth", 3, 3);
    std::fs::remove_file(dir.join("results/depth000001.png")).unwrap();
    assert_err_mentions(err_of(open_dataset(&dir, None, &ReaderOptions::default())), &["frame000001.jpg", "no depth"]);

    let dir = replica_fixture("rep-bad-json", 1, 1);
    write(&dir.join("../cam_params.json"), r#"{"camera": {"w": 12}}"#);
    assert_err_mentions(
        err_of(open_dataset(&dir, None, &ReaderOptions::default())),
        &["cam_params.json", "missing field"],
    );

    let dir = replica_fixture("rep-corrupt", 2, 2);
    std::fs::write(dir.join("results/frame000001.jpg"), b"\xFF\xD8\xFF\xE0garbage").unwrap();
    let ds = open_dataset(&dir, None, &ReaderOptions::default()).unwrap();
    assert_err_mentions(err_of(ds.frame(1)), &["frame000001.jpg", "bad image"]);
}

// ---------------------------------------------------------------- TUM fixtures

/// TUM fixture in a folder named like an fr1 sequence. Depth image j has the constant value
/// 5000·(j + 1), i.e. j + 1 metres, so a frame shows which depth it was paired with.
fn tum_fixture(name: &str, rgb_t: &[f64], depth_t: &[f64], gt_t: &[f64]) -> Fixture {
    let scratch = fresh_dir(name);
    let dir = scratch.join("rgbd_dataset_freiburg1_fixture");
    let mut rgb = String::from("# color images\n# file: 'fixture'\n# timestamp filename\n");
    for (i, t) in rgb_t.iter().enumerate() {
        let file = format!("rgb/{t:.6}.png");
        write_rgb(&dir.join(&file), 640, 480, |_, _| [90, 120, 150 + i as u8]);
        rgb.push_str(&format!("{t:.6} {file}\n"));
    }
    let mut depth = String::from("# depth maps\n# timestamp filename\n");
    for (j, t) in depth_t.iter().enumerate() {
        let file = format!("depth/{t:.6}.png");
        write_depth(&dir.join(&file), 640, 480, |_, _| 5000 * (j as u16 + 1));
        depth.push_str(&format!("{t:.6} {file}\n"));
    }
    write(&dir.join("rgb.txt"), &rgb);
    write(&dir.join("depth.txt"), &depth);
    let mut gt = String::from("# ground truth trajectory\n# timestamp tx ty tz qx qy qz qw\n");
    for (k, t) in gt_t.iter().enumerate() {
        let (tr, q) = pose(k).to_tum();
        gt.push_str(&format!("{t:.4} {} {} {} {} {} {} {}\n", tr[0], tr[1], tr[2], q[0], q[1], q[2], q[3]));
    }
    write(&dir.join("groundtruth.txt"), &gt);
    Fixture { path: dir, _scratch: scratch }
}

#[test]
fn tum_fixture_association_matches_hand_computed_pairs() {
    // Jittered 30 Hz colour and depth. Hand association (< 0.02 s, greedy, unique):
    //   rgb 10.000 – depth 10.012 (0.012)   rgb 10.033 – depth 10.031 (0.002, wins depth 10.031)
    //   rgb 10.040 would also want 10.031 (0.009) but it is taken; 10.052 is 0.012 away → paired
    //   rgb 10.100 – depth 10.125 is 0.025: no pair; rgb 10.140 – depth 10.125 (0.015)
    let rgb_t = [10.000, 10.033, 10.040, 10.100, 10.140];
    let depth_t = [10.012, 10.031, 10.052, 10.125];
    // Ground truth at 10.00 and 10.16 only: rgb 10.100 is 0.06 from 10.16 but has no depth;
    // 10.040 is 0.04 from 10.00 (and 0.12 from 10.16) → pose 0; 10.140 → pose 1 (0.02).
    let gt_t = [10.00, 10.16];
    let dir = tum_fixture("tum-assoc", &rgb_t, &depth_t, &gt_t);
    assert_eq!(detect_format(&dir).unwrap(), DatasetFormat::Tum);
    let ds = open_dataset(&dir, None, &ReaderOptions::default()).unwrap();
    assert!(ds.name().contains("fr1"));
    let frames: Vec<Frame> = (0..ds.len()).map(|i| ds.frame(i).unwrap()).collect();
    let got: Vec<(f64, f32)> = frames.iter().map(|f| (f.timestamp, f.depth_at(320, 240))).collect();
    assert_eq!(got, vec![(10.000, 1.0), (10.033, 2.0), (10.040, 3.0), (10.140, 4.0)]);
    let poses: Vec<Option<Se3>> = frames.iter().map(|f| f.world_from_cam_gt).collect();
    assert_poses_close(&poses[0].unwrap(), &pose(0));
    assert_poses_close(&poses[2].unwrap(), &pose(0));
    assert_poses_close(&poses[3].unwrap(), &pose(1));
    // rgb 10.033 is 0.033 from gt 10.00 (< 0.08): pose 0 as well.
    assert_poses_close(&poses[1].unwrap(), &pose(0));
    assert!(ds.notes().iter().any(|n| n.contains("1 of 5 colour frames have no depth")), "{:?}", ds.notes());
}

#[test]
fn tum_frames_far_from_ground_truth_have_no_pose() {
    let dir = tum_fixture("tum-nopose", &[1.0, 2.0], &[1.005, 2.005], &[1.05, 3.0]);
    let ds = open_dataset(&dir, None, &ReaderOptions::default()).unwrap();
    assert!(ds.frame(0).unwrap().world_from_cam_gt.is_some());
    assert!(ds.frame(1).unwrap().world_from_cam_gt.is_none());
    assert!(ds.notes().iter().any(|n| n.contains("1 of 2 frames have no pose")), "{:?}", ds.notes());
}

#[test]
fn tum_colour_is_undistorted_with_the_fr1_coefficients() {
    let dir = tum_fixture("tum-undistort", &[1.0], &[1.001], &[1.0]);
    let ds = open_dataset(&dir, None, &ReaderOptions::default()).unwrap();
    let cam = ds.camera();
    assert_eq!((cam.fx, cam.fy, cam.cx, cam.cy), (517.3, 516.5, 318.6, 255.3));
    let f = ds.frame(0).unwrap();
    // Flat input: the centre keeps its colour; the top-left corner's ray lands 24 px outside the
    // distorted image (hand: x = −0.616, y = −0.494, radial 1.075 → u ≈ −24), so it turns black.
    assert_eq!(f.rgb_at(320, 240), [90, 120, 150]);
    assert_eq!(f.rgb_at(0, 0), [0, 0, 0]);
    // Depth takes the same map: the centre keeps its 1 m, the corner has no measurement.
    assert_eq!((f.depth_at(320, 240), f.depth_at(0, 0)), (1.0, 0.0));
    let plain = open_dataset(&dir, None, &ReaderOptions { undistort: false, ..Default::default() }).unwrap();
    let pf = plain.frame(0).unwrap();
    assert_eq!((pf.rgb_at(0, 0), pf.depth_at(0, 0)), ([90, 120, 150], 1.0));
    // fr3 images are already undistorted: no black border.
    let fr3 = ReaderOptions { tum_camera: Some(TumCamera::Fr3), ..Default::default() };
    let ds3 = open_dataset(&dir, None, &fr3).unwrap();
    assert_eq!((ds3.camera().fx, ds3.frame(0).unwrap().rgb_at(0, 0)), (535.4, [90, 120, 150]));
}

#[test]
fn tum_layout_with_cam_params_uses_that_camera_without_undistortion() {
    // The synthesiser's TUM output: any size, a cam_params.json, no Freiburg name.
    let scratch = fresh_dir("tum-synth");
    let dir = scratch.join("sequence");
    write_rgb(&dir.join("rgb/1.000000.png"), 32, 24, |_, _| [7, 8, 9]);
    write_depth(&dir.join("depth/1.000000.png"), 32, 24, |x, _| 5000 + x as u16);
    write(&dir.join("rgb.txt"), "1.000000 rgb/1.000000.png\n");
    write(&dir.join("depth.txt"), "1.000000 depth/1.000000.png\n");
    write(&dir.join("groundtruth.txt"), "1.0 0 0 0 0 0 0 1\n");
    write(
        &dir.join("cam_params.json"),
        r#"{"camera": {"w": 32, "h": 24, "fx": 20.0, "fy": 21.0, "cx": 15.5, "cy": 11.5, "scale": 5000.0}}"#,
    );
    let ds = open_dataset(&dir, None, &ReaderOptions::default()).unwrap();
    assert_eq!(ds.camera(), s3slam_math::PinholeCamera::new(32, 24, 20.0, 21.0, 15.5, 11.5).unwrap());
    let f = ds.frame(0).unwrap();
    assert_eq!((f.rgb_at(0, 0), f.depth_at(3, 0)), ([7, 8, 9], 5003.0 / 5000.0));
    assert_poses_close(&f.world_from_cam_gt.unwrap(), &Se3::identity());
    // The explicit option still wins (and then the 32x24 images do not fit the Kinect).
    let fr1 = ReaderOptions { tum_camera: Some(TumCamera::Fr1), ..Default::default() };
    assert_err_mentions(err_of(open_dataset(&dir, None, &fr1)), &["fr1 calibration is for 640x480", "32x24"]);
}

#[test]
fn tum_bad_input() {
    let dir = tum_fixture("tum-missing-file", &[1.0, 2.0], &[1.0, 2.0], &[1.0]);
    std::fs::remove_file(dir.join("depth/2.000000.png")).unwrap();
    assert_err_mentions(
        err_of(open_dataset(&dir, None, &ReaderOptions::default())),
        &["depth.txt", "line 4", "2.000000.png", "does not exist"],
    );

    let dir = tum_fixture("tum-gt-line", &[1.0], &[1.0], &[1.0, 2.0]);
    let gt = std::fs::read_to_string(dir.join("groundtruth.txt")).unwrap().replace("2.0000 ", "2.0000 abc ");
    write(&dir.join("groundtruth.txt"), &gt);
    assert_err_mentions(err_of(open_dataset(&dir, None, &ReaderOptions::default())), &["groundtruth.txt:4"]);

    let dir = tum_fixture("tum-gt-inf", &[1.0], &[1.0], &[1.0]);
    write(&dir.join("groundtruth.txt"), "1.0 0 0 inf 0 0 0 1\n");
    assert_err_mentions(
        err_of(open_dataset(&dir, None, &ReaderOptions::default())),
        &["groundtruth.txt:1", "bad pose"],
    );

    let dir = tum_fixture("tum-gt-empty", &[1.0], &[1.0], &[]);
    assert_err_mentions(err_of(open_dataset(&dir, None, &ReaderOptions::default())), &["groundtruth.txt", "empty"]);

    let dir = tum_fixture("tum-no-pairs", &[1.0], &[1.5], &[1.0]);
    assert_err_mentions(err_of(open_dataset(&dir, None, &ReaderOptions::default())), &["no colour/depth pair"]);

    let dir = tum_fixture("tum-bad-ts", &[1.0], &[1.0], &[1.0]);
    write(&dir.join("rgb.txt"), "one rgb/1.000000.png\n");
    assert_err_mentions(err_of(open_dataset(&dir, None, &ReaderOptions::default())), &["rgb.txt:1", "timestamp `one`"]);

    let dir = tum_fixture("tum-empty-list", &[1.0], &[1.0], &[1.0]);
    write(&dir.join("rgb.txt"), "# nothing\n");
    assert_err_mentions(err_of(open_dataset(&dir, None, &ReaderOptions::default())), &["rgb.txt", "no images listed"]);

    let dir = tum_fixture("tum-size", &[1.0], &[1.0], &[1.0]);
    write_rgb(&dir.join("rgb/1.000000.png"), 320, 240, |_, _| [0, 0, 0]);
    let ds = open_dataset(&dir, None, &ReaderOptions::default()).unwrap();
    assert_err_mentions(err_of(ds.frame(0)), &["1.000000.png", "320x240", "640x480"]);

    // No camera in the folder name and none in the options.
    let scratch = fresh_dir("tum-unnamed");
    let plain = scratch.join("sequence");
    std::fs::rename(tum_fixture("tum-unnamed-src", &[1.0], &[1.0], &[1.0]), &plain).unwrap();
    assert_err_mentions(
        err_of(open_dataset(&plain, None, &ReaderOptions::default())),
        &["sequence", "TUM camera", "tum_camera"],
    );
    let named = ReaderOptions { tum_camera: Some(TumCamera::Fr2), ..Default::default() };
    assert_eq!(open_dataset(&plain, None, &named).unwrap().camera().fx, 520.9);
}

// ---------------------------------------------------------------- ScanNet fixtures

/// ScanNet fixture: frames 0, 1, 2, 10 (so lexicographic and numeric order differ). Colour is
/// 2× the 40×30 depth size, in 2×2 blocks of one value, so the area resize is exact. Depth at
/// (x, y) is 10·x + y + 100·n mm. Frame 2's pose is all −inf.
fn scannet_fixture(name: &str) -> Fixture {
    let scratch = fresh_dir(name);
    let dir = scratch.to_path_buf();
    for n in [0u16, 1, 2, 10] {
        write_rgb(&dir.join(format!("color/{n}.png")), 80, 60, |x, y| [(x / 2) as u8, (y / 2) as u8, n as u8]);
        write_depth(&dir.join(format!("depth/{n}.png")), 40, 30, |x, y| 10 * x as u16 + y as u16 + 100 * n);
        let text = if n == 2 { "-inf -inf -inf -inf\n".repeat(4) } else { matrix_text(&pose(n as usize)) };
        write(&dir.join(format!("pose/{n}.txt")), &text);
    }
    write(&dir.join("intrinsic/intrinsic_depth.txt"), "30 0 19.5 0\n0 31 14.5 0\n0 0 1 0\n0 0 0 1\n");
    write(&dir.join("intrinsic/intrinsic_color.txt"), "60 0 39.5 0\n0 62 29.5 0\n0 0 1 0\n0 0 0 1\n");
    Fixture { path: dir, _scratch: scratch }
}

#[test]
fn scannet_fixture_sorts_resizes_crops_and_keeps_lost_poses() {
    let dir = scannet_fixture("scannet-good");
    assert_eq!(detect_format(&dir).unwrap(), DatasetFormat::Scannet);
    let ds = open_dataset(&dir, None, &ReaderOptions::default()).unwrap();
    assert_eq!(ds.len(), 4);
    let cam = ds.camera();
    assert_eq!((cam.width, cam.height, cam.fx, cam.fy, cam.cx, cam.cy), (20, 10, 30.0, 31.0, 9.5, 4.5));
    let frames: Vec<Frame> = (0..4).map(|i| ds.frame(i).unwrap()).collect();
    let order: Vec<f64> = frames.iter().map(|f| (f.timestamp * 30.0).round()).collect();
    assert_eq!(order, vec![0.0, 1.0, 2.0, 10.0]);
    let f = &frames[3];
    // Cropped pixel (0, 0) is original (10, 10): depth 10·10 + 10 + 1000 mm; colour block (10, 10).
    assert_eq!(f.depth_at(0, 0), 1.11);
    assert_eq!(f.depth_at(19, 9), (10.0 * 29.0 + 19.0 + 1000.0) / 1000.0);
    assert_eq!(f.rgb_at(0, 0), [10, 10, 10]);
    assert_eq!(f.rgb_at(19, 9), [29, 19, 10]);
    assert_eq!(f.rgb.len(), 200);
    assert!(frames[2].world_from_cam_gt.is_none());
    assert_poses_close(&frames[3].world_from_cam_gt.unwrap(), &pose(10));
    assert!(ds.notes().iter().any(|n| n.contains("1 of 4 poses are -inf")), "{:?}", ds.notes());

    // Without intrinsic_depth.txt the colour intrinsics are rescaled to the depth size:
    // fx 60·0.5 = 30, cx (39.5 + 0.5)·0.5 − 0.5 = 19.5, then the crop.
    std::fs::remove_file(dir.join("intrinsic/intrinsic_depth.txt")).unwrap();
    let ds = open_dataset(&dir, None, &ReaderOptions { scannet_crop_px: 0, ..Default::default() }).unwrap();
    let cam = ds.camera();
    assert_eq!((cam.width, cam.fx, cam.fy, cam.cx, cam.cy), (40, 30.0, 31.0, 19.5, 14.5));
}

#[test]
fn scannet_bad_input() {
    let dir = scannet_fixture("scannet-missing");
    std::fs::remove_file(dir.join("depth/10.png")).unwrap();
    assert_err_mentions(err_of(open_dataset(&dir, None, &ReaderOptions::default())), &["10.png", "no depth"]);

    let dir = scannet_fixture("scannet-extra");
    write_depth(&dir.join("depth/11.png"), 40, 30, |_, _| 0);
    assert_err_mentions(err_of(open_dataset(&dir, None, &ReaderOptions::default())), &["11.png", "no colour"]);

    let dir = scannet_fixture("scannet-no-pose");
    std::fs::remove_file(dir.join("pose/1.txt")).unwrap();
    assert_err_mentions(err_of(open_dataset(&dir, None, &ReaderOptions::default())), &["1.png", "no pose file 1.txt"]);

    for (bad, what) in [("nan", "non-finite"), ("inf", "non-finite")] {
        let dir = scannet_fixture(&format!("scannet-{bad}"));
        write(&dir.join("pose/1.txt"), &format!("1 0 0 0\n0 1 0 {bad}\n0 0 1 0\n0 0 0 1\n"));
        assert_err_mentions(err_of(open_dataset(&dir, None, &ReaderOptions::default())), &["pose/1.txt", what]);
    }
    let dir = scannet_fixture("scannet-no-k");
    std::fs::remove_dir_all(dir.join("intrinsic")).unwrap();
    assert_err_mentions(err_of(open_dataset(&dir, None, &ReaderOptions::default())), &["intrinsic", "neither"]);

    let dir = scannet_fixture("scannet-crop");
    let opts = ReaderOptions { scannet_crop_px: 15, ..Default::default() };
    assert_err_mentions(err_of(open_dataset(&dir, None, &opts)), &["15 px crop", "40x30"]);

    let dir = scannet_fixture("scannet-corrupt");
    std::fs::write(dir.join("depth/1.png"), b"\x89PNG\r\n\x1a\nbroken").unwrap();
    let ds = open_dataset(&dir, None, &ReaderOptions::default()).unwrap();
    assert_err_mentions(err_of(ds.frame(1)), &["depth/1.png", "bad image"]);
}

#[test]
fn intrinsics_entries_the_pinhole_model_ignores_must_be_exact() {
    let p = Path::new("<k>");
    let good = seven_scenes::parse_intrinsics("585 0 320\n0 585 240\n0 0 1\n", p, 640, 480).unwrap();
    assert_eq!((good.fx, good.fy, good.cx, good.cy), (585.0, 585.0, 320.0, 240.0));
    // A NaN or a non-zero skew used to be dropped without a word.
    for (k, want) in [
        ("585 nan 320\n0 585 240\n0 0 1\n", "non-finite value NaN"),
        ("585 0.5 320\n0 585 240\n0 0 1\n", "skew"),
        ("585 0 320\n1 585 240\n0 0 1\n", "skew"),
        ("585 0 320\n0 585 240\n0 0 2\n", "bottom row"),
        ("585 0 320\n0 585 240\n0 0 1\n7\n", "more"),
        ("585 0 320\n0 585 240\n0 0\n", "found 8"),
    ] {
        assert_err_mentions(err_of(seven_scenes::parse_intrinsics(k, p, 640, 480)), &["<k>", want]);
    }
    let k4 = "30 0 19.5 0\n0 31 14.5 0\n0 0 1 0\n0 0 0 1\n";
    let c = scannet::parse_intrinsics(k4, p, 40, 30).unwrap();
    assert_eq!((c.fx, c.fy, c.cx, c.cy, c.width), (30.0, 31.0, 19.5, 14.5, 40));
    for bad in
        [k4.replace("19.5 0\n", "19.5 nan\n"), k4.replace("0 0 0 1", "0 0 0 2"), k4.replace("1 0\n0 0", "1 3\n0 0")]
    {
        assert_err_mentions(err_of(scannet::parse_intrinsics(&bad, p, 40, 30)), &["<k>", "ScanNet intrinsics"]);
    }
}

#[test]
fn tum_lists_parse_and_refuse_timestamps_too_dense_to_pair() {
    let p = Path::new("<rgb.txt>");
    let list = parse_image_list("# c\n\n1.5 rgb/a.png\n 2 rgb/b.png \n", p).unwrap();
    assert_eq!(list.len(), 2);
    assert_eq!((list[1].timestamp, list[1].file.as_str(), list[1].line), (2.0, "rgb/b.png", 4));
    assert_err_mentions(err_of(parse_image_list("1 a.png b\n", p)), &["<rgb.txt>:1", "3 fields"]);
    assert_err_mentions(err_of(parse_image_list("nan a.png\n", p)), &["<rgb.txt>:1", "not a finite"]);
    assert_err_mentions(err_of(parse_image_list("# nothing\n", p)), &["<rgb.txt>", "no images"]);
    // 30 Hz colour and depth, 5 ms apart: one candidate each, paired one to one.
    let rgb: Vec<f64> = (0..300).map(|k| k as f64 / 30.0).collect();
    let depth: Vec<f64> = rgb.iter().map(|t| t + 0.005).collect();
    assert_eq!(tum::associate_lists(&rgb, &depth, p).unwrap().len(), 300);
    // 2000 timestamps a microsecond apart: 4 million candidates, which associating would
    // hold in memory at once; refused with a message instead.
    let dense: Vec<f64> = (0..2000).map(|k| k as f64 * 1e-6).collect();
    assert_err_mentions(err_of(tum::associate_lists(&dense, &dense, p)), &["<rgb.txt>", "too dense", "4000000"]);
}

#[test]
fn image_bytes_are_checked_before_decoding() {
    let p = Path::new("<img>");
    let mut png = std::io::Cursor::new(Vec::new());
    image::DynamicImage::ImageLuma16(ImageBuffer::from_fn(3, 2, |x, y| Luma([x as u16 * 1000 + y as u16])))
        .write_to(&mut png, image::ImageFormat::Png)
        .unwrap();
    let png = png.into_inner();
    assert_eq!(image_size_of(&png, p).unwrap(), (3, 2));
    let codec = DepthCodec { scale: 1000.0, max_is_invalid: true };
    let d = decode_depth(&png, p, codec).unwrap();
    assert_eq!(d.data, vec![0.0, 1.0, 2.0, 0.001, 1.001, 2.001]);
    let rgb = decode_colour(&png, p).unwrap();
    assert_eq!((rgb.width, rgb.height, rgb.data.len()), (3, 2, 6));
    // The width field of the IHDR chunk (bytes 16..20) claims 2^30 pixels, with a correct CRC:
    // refused from the header, and by the decoder's limits.
    let mut huge = png.clone();
    huge[16..20].copy_from_slice(&(1u32 << 30).to_be_bytes());
    let crc = png_crc(&huge[12..29]);
    huge[29..33].copy_from_slice(&crc.to_be_bytes());
    for e in [err_of(image_size_of(&huge, p)), err_of(decode_depth(&huge, p, codec))] {
        assert_err_mentions(e, &["<img>", "larger than 8192x8192 px"]);
    }
    assert_err_mentions(err_of(decode_colour(b"GIF89a....", p)), &["<img>", "PNG or JPEG expected"]);
    assert_err_mentions(err_of(decode_colour(b"hello", p)), &["<img>", "not a PNG or JPEG"]);
    assert_err_mentions(err_of(decode_depth(&png, p, DepthCodec { scale: 0.0, ..codec })), &["<img>", "depth scale"]);
}

/// CRC-32 as PNG chunks use it (polynomial 0xEDB88320, bitwise).
fn png_crc(bytes: &[u8]) -> u32 {
    let mut crc = !0u32;
    for &b in bytes {
        crc ^= b as u32;
        for _ in 0..8 {
            crc = if crc & 1 == 1 { (crc >> 1) ^ 0xEDB8_8320 } else { crc >> 1 };
        }
    }
    !crc
}
