//! Writes any `Dataset` to disk in the folder layouts the readers understand
//! (docs/formats.md §Dataset layouts and `shared/data/README.md`): Replica (NICE-SLAM), TUM RGB-D and
//! 7-Scenes.
//!
//! Frames are renumbered from 0 in stream order. Depth that the layout's 16-bit encoding cannot
//! hold (beyond 10 m for Replica's ×6553.5, 65.5 m for millimetres) is written as 0 = no depth,
//! never clamped to a wrong value, and counted in the summary. Frames are produced and encoded
//! in parallel; each output file depends only on its frame, so the result is deterministic.

use crate::SynthError;
use image::codecs::jpeg::JpegEncoder;
use image::{ExtendedColorType, ImageBuffer, ImageFormat, Luma, Rgb};
use rayon::prelude::*;
use s3slam_io::{Dataset, Frame};
use s3slam_math::{PinholeCamera, Rng, Se3};
use std::fmt::Write as _;
use std::fs;
use std::io::BufWriter;
use std::path::{Path, PathBuf};

/// Depth scale of Replica PNGs (value / 6553.5 = metres).
pub const REPLICA_DEPTH_SCALE: f64 = 6553.5;
/// Depth scale of TUM PNGs (value / 5000 = metres).
pub const TUM_DEPTH_SCALE: f64 = 5000.0;
/// Depth scale of 7-Scenes PNGs (millimetres).
pub const SEVEN_SCENES_DEPTH_SCALE: f64 = 1000.0;

/// An on-disk layout.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Layout {
    /// NICE-SLAM's Replica: `results/frame%06d.jpg`, `results/depth%06d.png` (×6553.5),
    /// `traj.txt` (16 row-major floats per frame), plus `cam_params.json`.
    Replica,
    /// TUM RGB-D: `rgb/<t>.png`, `depth/<t>.png` (×5000), `rgb.txt`, `depth.txt`,
    /// `groundtruth.txt` (`t tx ty tz qx qy qz qw`), plus `cam_params.json` (TUM has no
    /// intrinsics file; readers fall back to it for non-Freiburg folders).
    Tum,
    /// 7-Scenes: `frame-%06d.color.png`, `frame-%06d.depth.png` (mm), `frame-%06d.pose.txt`
    /// (4×4 camera-to-world), `camera-intrinsics.txt` (3×3 K).
    SevenScenes,
}

impl Layout {
    /// Lower-case name, as the CLI spells it.
    pub fn name(&self) -> &'static str {
        match self {
            Layout::Replica => "replica",
            Layout::Tum => "tum",
            Layout::SevenScenes => "7scenes",
        }
    }

    /// Parses `replica`, `tum`, `7scenes` (also `seven-scenes`, `sevenscenes`).
    pub fn from_name(name: &str) -> Option<Self> {
        match name.to_ascii_lowercase().as_str() {
            "replica" => Some(Layout::Replica),
            "tum" => Some(Layout::Tum),
            "7scenes" | "seven-scenes" | "sevenscenes" | "7-scenes" => Some(Layout::SevenScenes),
            _ => None,
        }
    }
}

/// Encoding options.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct WriteOptions {
    /// JPEG quality of Replica colour frames (default 95).
    pub jpeg_quality: u8,
    /// TUM only: colour and depth timestamps are each moved by an independent uniform offset in
    /// ±`tum_jitter_s` from the frame time (ground truth keeps the exact time), so association
    /// can be tested (default 0). Must stay below half a frame interval.
    pub tum_jitter_s: f64,
    /// Seed of the jitter (default 0).
    pub jitter_seed: u64,
}

impl Default for WriteOptions {
    fn default() -> Self {
        Self { jpeg_quality: 95, tum_jitter_s: 0.0, jitter_seed: 0 }
    }
}

/// What was written.
#[derive(Clone, Debug, PartialEq)]
pub struct WriteSummary {
    /// The output folder.
    pub out_dir: PathBuf,
    /// Frames written.
    pub frames: usize,
    /// Pixels whose depth was too large for the layout's encoding and were written as 0.
    pub depth_out_of_range: usize,
}

fn create_dir(path: &Path) -> Result<(), SynthError> {
    fs::create_dir_all(path).map_err(|e| SynthError::write(path, e))
}

fn write_text(path: &Path, text: &str) -> Result<(), SynthError> {
    fs::write(path, text).map_err(|e| SynthError::write(path, e))
}

/// 16-bit depth PNG with `value = round(depth · scale)`; returns the out-of-range count.
fn write_depth_png(path: &Path, frame: &Frame, scale: f64) -> Result<usize, SynthError> {
    let mut out_of_range = 0;
    let raw: Vec<u16> = frame
        .depth_m
        .iter()
        .map(|&d| {
            let v = (d as f64 * scale).round();
            // NaN and non-positive depth are "no measurement".
            if v.is_nan() || v <= 0.0 {
                0
            } else if v >= 65535.0 {
                // 65535 is "invalid" in 7-Scenes; never write it as a depth.
                out_of_range += 1;
                0
            } else {
                v as u16
            }
        })
        .collect();
    let img = ImageBuffer::<Luma<u16>, _>::from_raw(frame.width, frame.height, raw)
        .ok_or_else(|| SynthError::write(path, "depth buffer does not match the frame size"))?;
    img.save_with_format(path, ImageFormat::Png).map_err(|e| SynthError::write(path, e))?;
    Ok(out_of_range)
}

fn rgb_bytes(frame: &Frame) -> Vec<u8> {
    frame.rgb.as_flattened().to_vec()
}

fn write_png_rgb(path: &Path, frame: &Frame) -> Result<(), SynthError> {
    let img = ImageBuffer::<Rgb<u8>, _>::from_raw(frame.width, frame.height, rgb_bytes(frame))
        .ok_or_else(|| SynthError::write(path, "colour buffer does not match the frame size"))?;
    img.save_with_format(path, ImageFormat::Png).map_err(|e| SynthError::write(path, e))
}

fn write_jpeg(path: &Path, frame: &Frame, quality: u8) -> Result<(), SynthError> {
    let file = fs::File::create(path).map_err(|e| SynthError::write(path, e))?;
    let mut enc = JpegEncoder::new_with_quality(BufWriter::new(file), quality);
    enc.encode(&rgb_bytes(frame), frame.width, frame.height, ExtendedColorType::Rgb8)
        .map_err(|e| SynthError::write(path, e))
}

/// A 4×4 matrix as text, row-major: four lines (7-Scenes) or one line (Replica).
fn matrix_text(pose: &Se3, one_line: bool) -> String {
    let m = pose.to_matrix4();
    let mut s = String::new();
    for r in 0..4 {
        let row: Vec<String> = (0..4).map(|c| format!("{:.18e}", m[(r, c)])).collect();
        s.push_str(&row.join(" "));
        s.push(if one_line && r < 3 { ' ' } else { '\n' });
    }
    s
}

/// `cam_params.json` in the schema of the Replica data's file (`{"camera": {w, h, fx, fy,
/// cx, cy, scale}}`).
fn cam_params_json(cam: &PinholeCamera, scale: f64) -> String {
    format!(
        "{{\n    \"camera\": {{\n        \"w\": {},\n        \"h\": {},\n        \"fx\": {:?},\n        \"fy\": {:?},\n        \"cx\": {:?},\n        \"cy\": {:?},\n        \"scale\": {:?}\n    }}\n}}\n",
        cam.width, cam.height, cam.fx, cam.fy, cam.cx, cam.cy, scale
    )
}

/// Per-frame output of the parallel pass: pose, timestamps actually written, out-of-range count.
struct Written {
    pose: Option<Se3>,
    timestamp: f64,
    rgb_time: f64,
    depth_time: f64,
    out_of_range: usize,
}

/// Writes every frame of `dataset` to `out_dir` in `layout` (folders are created).
pub fn write_sequence(
    dataset: &dyn Dataset,
    out_dir: &Path,
    layout: Layout,
    options: &WriteOptions,
) -> Result<WriteSummary, SynthError> {
    write_sequence_with_progress(dataset, out_dir, layout, options, &|_| {})
}

/// [`write_sequence`], calling `on_frame(index)` after each frame is written (from worker
/// threads, in any order), for progress bars.
pub fn write_sequence_with_progress(
    dataset: &dyn Dataset,
    out_dir: &Path,
    layout: Layout,
    options: &WriteOptions,
    on_frame: &(dyn Fn(usize) + Sync),
) -> Result<WriteSummary, SynthError> {
    let cam = dataset.camera();
    let n = dataset.len();
    if n == 0 {
        return Err(SynthError::BadOptions(format!("{}: no frames to write", dataset.name())));
    }
    let frame_dt = 1.0 / crate::FPS;
    if !(options.tum_jitter_s.is_finite() && options.tum_jitter_s >= 0.0 && options.tum_jitter_s < 0.5 * frame_dt) {
        return Err(SynthError::BadOptions(format!(
            "TUM timestamp jitter {} s must be in [0, {:.4}) s",
            options.tum_jitter_s,
            0.5 * frame_dt
        )));
    }
    if !(1..=100).contains(&options.jpeg_quality) {
        return Err(SynthError::BadOptions(format!("JPEG quality {} outside 1..=100", options.jpeg_quality)));
    }
    create_dir(out_dir)?;
    let image_dir = match layout {
        Layout::Replica => out_dir.join("results"),
        Layout::Tum | Layout::SevenScenes => out_dir.to_path_buf(),
    };
    create_dir(&image_dir)?;
    if layout == Layout::Tum {
        create_dir(&out_dir.join("rgb"))?;
        create_dir(&out_dir.join("depth"))?;
    }
    let jitter = Rng::new(options.jitter_seed);

    let written: Vec<Written> = (0..n)
        .into_par_iter()
        .map(|i| -> Result<Written, SynthError> {
            let frame = dataset.frame(i)?;
            if (frame.width, frame.height) != (cam.width, cam.height) {
                return Err(SynthError::BadOptions(format!(
                    "{}: frame {i} is {}x{}, the camera {}x{}",
                    dataset.name(),
                    frame.width,
                    frame.height,
                    cam.width,
                    cam.height
                )));
            }
            let pose = frame.world_from_cam_gt;
            if pose.is_none() && layout != Layout::Tum {
                return Err(SynthError::MissingPose { index: i, layout: layout.name() });
            }
            let mut w = Written {
                pose,
                timestamp: frame.timestamp,
                rgb_time: frame.timestamp,
                depth_time: frame.timestamp,
                out_of_range: 0,
            };
            match layout {
                Layout::Replica => {
                    write_jpeg(&image_dir.join(format!("frame{i:06}.jpg")), &frame, options.jpeg_quality)?;
                    w.out_of_range =
                        write_depth_png(&image_dir.join(format!("depth{i:06}.png")), &frame, REPLICA_DEPTH_SCALE)?;
                }
                Layout::Tum => {
                    let mut rng = jitter.fork(i as u64);
                    let j = options.tum_jitter_s;
                    w.rgb_time = frame.timestamp + rng.uniform_f64(-j, j);
                    w.depth_time = frame.timestamp + rng.uniform_f64(-j, j);
                    write_png_rgb(&out_dir.join(format!("rgb/{:.6}.png", w.rgb_time)), &frame)?;
                    w.out_of_range = write_depth_png(
                        &out_dir.join(format!("depth/{:.6}.png", w.depth_time)),
                        &frame,
                        TUM_DEPTH_SCALE,
                    )?;
                }
                Layout::SevenScenes => {
                    write_png_rgb(&image_dir.join(format!("frame-{i:06}.color.png")), &frame)?;
                    w.out_of_range = write_depth_png(
                        &image_dir.join(format!("frame-{i:06}.depth.png")),
                        &frame,
                        SEVEN_SCENES_DEPTH_SCALE,
                    )?;
                    if let Some(p) = &pose {
                        write_text(&image_dir.join(format!("frame-{i:06}.pose.txt")), &matrix_text(p, false))?;
                    }
                }
            }
            on_frame(i);
            Ok(w)
        })
        .collect::<Result<_, _>>()?;

    match layout {
        Layout::Replica => {
            let mut traj = String::new();
            for w in &written {
                // Checked above: every Replica frame has a pose.
                if let Some(p) = &w.pose {
                    traj.push_str(&matrix_text(p, true));
                }
            }
            write_text(&out_dir.join("traj.txt"), &traj)?;
            write_text(&out_dir.join("cam_params.json"), &cam_params_json(&cam, REPLICA_DEPTH_SCALE))?;
        }
        Layout::Tum => {
            if let Some(k) = written.windows(2).position(|w| w[1].timestamp <= w[0].timestamp) {
                return Err(SynthError::BadOptions(format!(
                    "{}: TUM needs increasing timestamps, frame {} has {} after {}",
                    dataset.name(),
                    k + 1,
                    written[k + 1].timestamp,
                    written[k].timestamp
                )));
            }
            let name = dataset.name();
            let (mut rgb, mut depth, mut gt) = (
                format!("# color images\n# file: '{name}'\n# timestamp filename\n"),
                format!("# depth maps\n# file: '{name}'\n# timestamp filename\n"),
                format!("# ground truth trajectory\n# file: '{name}'\n# timestamp tx ty tz qx qy qz qw\n"),
            );
            for w in &written {
                // Infallible: writing into a String.
                let _ = writeln!(rgb, "{:.6} rgb/{:.6}.png", w.rgb_time, w.rgb_time);
                let _ = writeln!(depth, "{:.6} depth/{:.6}.png", w.depth_time, w.depth_time);
                if let Some(p) = &w.pose {
                    let (t, q) = p.to_tum();
                    let _ = writeln!(
                        gt,
                        "{:.6} {:.9} {:.9} {:.9} {:.9} {:.9} {:.9} {:.9}",
                        w.timestamp, t[0], t[1], t[2], q[0], q[1], q[2], q[3]
                    );
                }
            }
            write_text(&out_dir.join("rgb.txt"), &rgb)?;
            write_text(&out_dir.join("depth.txt"), &depth)?;
            write_text(&out_dir.join("groundtruth.txt"), &gt)?;
            write_text(&out_dir.join("cam_params.json"), &cam_params_json(&cam, TUM_DEPTH_SCALE))?;
        }
        Layout::SevenScenes => {
            let k = format!(
                "{:.18e} {:.18e} {:.18e}\n{:.18e} {:.18e} {:.18e}\n{:.18e} {:.18e} {:.18e}\n",
                cam.fx, 0.0, cam.cx, 0.0, cam.fy, cam.cy, 0.0, 0.0, 1.0
            );
            write_text(&out_dir.join("camera-intrinsics.txt"), &k)?;
        }
    }
    Ok(WriteSummary {
        out_dir: out_dir.to_path_buf(),
        frames: n,
        depth_out_of_range: written.iter().map(|w| w.out_of_range).sum(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{SyntheticSequence, default_trajectory, procedural_room};
    use s3slam_math::PinholeCamera;

    /// A fresh folder under the system temp dir, removed on drop.
    struct TempDir(PathBuf);
    impl TempDir {
        fn new(tag: &str) -> Self {
            let p = std::env::temp_dir().join(format!("s3slam-synth-{tag}-{}", std::process::id()));
            let _ = fs::remove_dir_all(&p);
            Self(p)
        }
    }
    impl Drop for TempDir {
        fn drop(&mut self) {
            let _ = fs::remove_dir_all(&self.0);
        }
    }

    fn tiny() -> SyntheticSequence {
        let cam = PinholeCamera { width: 40, height: 30, fx: 30.0, fy: 30.0, cx: 19.5, cy: 14.5 };
        SyntheticSequence::new("<procedural>", &procedural_room(0), cam, default_trajectory(3), None).unwrap()
    }

    fn read_depth(path: &Path, scale: f64) -> Vec<f32> {
        let img = image::open(path).unwrap().into_luma16();
        img.as_raw().iter().map(|&v| (v as f64 / scale) as f32).collect()
    }

    fn assert_depth_close(a: &[f32], b: &[f32], step: f64) {
        assert_eq!(a.len(), b.len());
        for (x, y) in a.iter().zip(b) {
            assert!(((x - y).abs() as f64) <= 0.5 * step + 1e-6, "{x} vs {y}");
        }
    }

    #[test]
    fn replica_layout_round_trips() {
        let seq = tiny();
        let dir = TempDir::new("replica");
        let s = write_sequence(&seq, &dir.0, Layout::Replica, &WriteOptions::default()).unwrap();
        assert_eq!((s.frames, s.depth_out_of_range), (3, 0));
        let f2 = seq.frame(2).unwrap();
        let depth = read_depth(&dir.0.join("results/depth000002.png"), REPLICA_DEPTH_SCALE);
        assert_depth_close(&depth, &f2.depth_m, 1.0 / REPLICA_DEPTH_SCALE);
        let jpg = image::open(dir.0.join("results/frame000002.jpg")).unwrap().into_rgb8();
        let mean_err =
            jpg.as_raw().iter().zip(f2.rgb.as_flattened()).map(|(a, b)| (*a as f64 - *b as f64).abs()).sum::<f64>()
                / jpg.as_raw().len() as f64;
        assert!(mean_err < 6.0, "JPEG q95 mean error {mean_err}");
        let traj = fs::read_to_string(dir.0.join("traj.txt")).unwrap();
        let lines: Vec<&str> = traj.lines().collect();
        assert_eq!(lines.len(), 3);
        let v: Vec<f64> = lines[2].split_whitespace().map(|t| t.parse().unwrap()).collect();
        let pose = Se3::from_row_major(&v.try_into().unwrap()).unwrap();
        let gt = f2.world_from_cam_gt.unwrap();
        assert!((pose.to_matrix4() - gt.to_matrix4()).abs().max() < 1e-15);
        let json = fs::read_to_string(dir.0.join("cam_params.json")).unwrap();
        for key in ["\"w\": 40", "\"h\": 30", "\"fx\": 30.0", "\"cx\": 19.5", "\"cy\": 14.5", "\"scale\": 6553.5"] {
            assert!(json.contains(key), "{key} missing in {json}");
        }
    }

    #[test]
    fn tum_layout_round_trips_with_jitter() {
        let seq = tiny();
        let dir = TempDir::new("tum");
        let opts = WriteOptions { tum_jitter_s: 0.01, jitter_seed: 5, ..WriteOptions::default() };
        write_sequence(&seq, &dir.0, Layout::Tum, &opts).unwrap();
        let rgb_list = fs::read_to_string(dir.0.join("rgb.txt")).unwrap();
        let depth_list = fs::read_to_string(dir.0.join("depth.txt")).unwrap();
        let gt = fs::read_to_string(dir.0.join("groundtruth.txt")).unwrap();
        let rows = |s: &str| s.lines().filter(|l| !l.starts_with('#')).map(|l| l.to_string()).collect::<Vec<_>>();
        let (r, d, g) = (rows(&rgb_list), rows(&depth_list), rows(&gt));
        assert_eq!((r.len(), d.len(), g.len()), (3, 3, 3));
        for k in 0..3 {
            let t_true = k as f64 / 30.0;
            let rt: f64 = r[k].split(' ').next().unwrap().parse().unwrap();
            let dt: f64 = d[k].split(' ').next().unwrap().parse().unwrap();
            assert!((rt - t_true).abs() <= 0.01 + 1e-6 && (dt - t_true).abs() <= 0.01 + 1e-6);
            assert_ne!(rt, dt, "independent jitter");
            let file = d[k].split(' ').nth(1).unwrap();
            let depth = read_depth(&dir.0.join(file), TUM_DEPTH_SCALE);
            assert_depth_close(&depth, &seq.frame(k).unwrap().depth_m, 1.0 / TUM_DEPTH_SCALE);
            assert!(dir.0.join(r[k].split(' ').nth(1).unwrap()).is_file());
            let v: Vec<f64> = g[k].split(' ').map(|t| t.parse().unwrap()).collect();
            assert!((v[0] - t_true).abs() < 1e-6);
            let pose = Se3::from_tum([v[1], v[2], v[3]], [v[4], v[5], v[6], v[7]]).unwrap();
            let want = seq.frame(k).unwrap().world_from_cam_gt.unwrap();
            assert!((pose.translation - want.translation).norm() < 1e-8);
            assert!((pose.inverse() * want).rotation.angle() < 1e-8);
        }
        // PNG colour is lossless.
        let png = image::open(dir.0.join(r[1].split(' ').nth(1).unwrap())).unwrap().into_rgb8();
        assert_eq!(png.as_raw().as_slice(), seq.frame(1).unwrap().rgb.as_flattened());
    }

    #[test]
    fn seven_scenes_layout_round_trips() {
        let seq = tiny();
        let dir = TempDir::new("7scenes");
        write_sequence(&seq, &dir.0, Layout::SevenScenes, &WriteOptions::default()).unwrap();
        let f = seq.frame(1).unwrap();
        let depth = read_depth(&dir.0.join("frame-000001.depth.png"), SEVEN_SCENES_DEPTH_SCALE);
        assert_depth_close(&depth, &f.depth_m, 1e-3);
        let pose_txt = fs::read_to_string(dir.0.join("frame-000001.pose.txt")).unwrap();
        assert_eq!(pose_txt.lines().count(), 4);
        let v: Vec<f64> = pose_txt.split_whitespace().map(|t| t.parse().unwrap()).collect();
        let pose = Se3::from_row_major(&v.try_into().unwrap()).unwrap();
        assert!((pose.to_matrix4() - f.world_from_cam_gt.unwrap().to_matrix4()).abs().max() < 1e-15);
        let k: Vec<f64> = fs::read_to_string(dir.0.join("camera-intrinsics.txt"))
            .unwrap()
            .split_whitespace()
            .map(|t| t.parse().unwrap())
            .collect();
        assert_eq!(k, vec![30.0, 0.0, 19.5, 0.0, 30.0, 14.5, 0.0, 0.0, 1.0]);
        let png = image::open(dir.0.join("frame-000001.color.png")).unwrap().into_rgb8();
        assert_eq!(png.as_raw().as_slice(), f.rgb.as_flattened());
    }

    #[test]
    fn unencodable_depth_becomes_zero_and_is_counted() {
        let frame = Frame {
            index: 0,
            timestamp: 0.0,
            width: 3,
            height: 1,
            rgb: vec![[0; 3]; 3],
            depth_m: vec![2.0, 12.0, 0.0],
            world_from_cam_gt: None,
        };
        let dir = TempDir::new("range");
        fs::create_dir_all(&dir.0).unwrap();
        let path = dir.0.join("d.png");
        assert_eq!(write_depth_png(&path, &frame, REPLICA_DEPTH_SCALE).unwrap(), 1);
        assert_eq!(read_depth(&path, REPLICA_DEPTH_SCALE), vec![2.0, 0.0, 0.0]);
    }

    #[test]
    fn bad_options_are_errors() {
        let seq = tiny();
        let dir = TempDir::new("bad");
        let jitter = WriteOptions { tum_jitter_s: 0.02, ..WriteOptions::default() };
        assert!(matches!(write_sequence(&seq, &dir.0, Layout::Tum, &jitter), Err(SynthError::BadOptions(_))));
        let q = WriteOptions { jpeg_quality: 0, ..WriteOptions::default() };
        assert!(write_sequence(&seq, &dir.0, Layout::Replica, &q).is_err());
        // An output path below a regular file cannot be created; the error names it.
        fs::create_dir_all(&dir.0).unwrap();
        fs::write(dir.0.join("file"), "x").unwrap();
        let err = write_sequence(&seq, &dir.0.join("file/sub"), Layout::Replica, &WriteOptions::default()).unwrap_err();
        assert!(err.to_string().contains("file/sub"), "{err}");
        assert_eq!(Layout::from_name("7-Scenes"), Some(Layout::SevenScenes));
        assert_eq!(Layout::from_name("scannet"), None);
    }
}
