//! Rendered versus input images for a few keyframes: the saved field is rendered
//! (docs/model.md §Sampling and rendering, `render_image`) at each keyframe's refined pose, at a reduced
//! resolution (an integer factor, so the input is reduced by exact block means), and set beside the input
//! colour and depth; PSNR and depth L1 (the eval crate's definitions) are measured on the same pixels.

use crate::ReportError;
use crate::plots::{DrawResult, draw_rgb, font, save_png, viridis};
use plotters::prelude::*;
use s3slam_eval::{DepthL1Pixels, depth_l1, psnr};
use s3slam_io::{Dataset, Frame};
use s3slam_math::PinholeCamera;
use s3slam_render::{ImageRenderConfig, render_image};
use s3slam_slam::SavedRun;
use serde::{Deserialize, Serialize};
use std::path::Path;

/// One keyframe of the mosaic and its image metrics.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ViewMetrics {
    /// Keyframe number (order in `keyframes.txt`).
    pub keyframe: usize,
    /// Frame index in the stream.
    pub frame: usize,
    /// Rendered width, pixels.
    pub width: u32,
    /// Rendered height, pixels.
    pub height: u32,
    /// PSNR of the rendered colour against the input, dB (`None`: no input frame).
    pub psnr_db: Option<f64>,
    /// Mean |input − rendered| depth over pixels with input depth, metres.
    pub depth_l1_m: Option<f64>,
}

/// Keyframe numbers spread evenly over `n` keyframes, `count` of them (fewer if `n` is smaller).
pub fn pick_keyframes(n: usize, count: usize) -> Vec<usize> {
    match (n, count) {
        (0, _) | (_, 0) => Vec::new(),
        (n, 1) => vec![n / 2],
        (n, c) if c >= n => (0..n).collect(),
        (n, c) => (0..c).map(|i| (i * (n - 1) + (c - 1) / 2) / (c - 1)).collect(),
    }
}

/// The integer reduction factor that brings `width` to at most `max_width`.
pub fn reduction_factor(width: u32, max_width: u32) -> u32 {
    width.div_ceil(max_width.max(1)).max(1)
}

/// The camera of an image reduced by the integer factor `f` (block `f × f` → one pixel; pixel
/// centres at integer coordinates: u' = (u + 0.5)/f − 0.5).
pub fn reduced_camera(cam: &PinholeCamera, f: u32) -> PinholeCamera {
    let s = f as f64;
    PinholeCamera {
        width: cam.width / f,
        height: cam.height / f,
        fx: cam.fx / s,
        fy: cam.fy / s,
        cx: (cam.cx + 0.5) / s - 0.5,
        cy: (cam.cy + 0.5) / s - 0.5,
    }
}

/// Block means of colour, and of the valid depths (0 where under half the block has depth).
pub fn reduce_frame(frame: &Frame, f: u32, depth_max_m: f32) -> (Vec<[u8; 3]>, Vec<f32>) {
    let (w, h) = (frame.width / f, frame.height / f);
    let mut rgb = Vec::with_capacity((w * h) as usize);
    let mut depth = Vec::with_capacity((w * h) as usize);
    for r in 0..h {
        for c in 0..w {
            let (mut sum, mut dsum, mut dn) = ([0u32; 3], 0.0f64, 0u32);
            for y in r * f..(r + 1) * f {
                for x in c * f..(c + 1) * f {
                    let p = frame.rgb_at(x, y);
                    for k in 0..3 {
                        sum[k] += p[k] as u32;
                    }
                    let d = frame.depth_at(x, y);
                    if s3slam_io::frame::is_valid_depth(d, depth_max_m) {
                        dsum += d as f64;
                        dn += 1;
                    }
                }
            }
            let n = f * f;
            rgb.push(sum.map(|s| ((s + n / 2) / n) as u8));
            depth.push(if 2 * dn >= n { (dsum / dn as f64) as f32 } else { 0.0 });
        }
    }
    (rgb, depth)
}

/// The images of one mosaic row.
struct Row {
    view: ViewMetrics,
    input: Option<(Vec<[u8; 3]>, Vec<f32>)>,
    rendered_rgb: Vec<[u8; 3]>,
    rendered_depth_m: Vec<f32>,
}

/// Renders `keyframes` of `run` and writes the mosaic to `path`. Input frames come from `dataset`
/// when given (and matching the run's camera); otherwise the mosaic is render-only and a note says
/// why. Returns the per-keyframe metrics and the notes.
pub fn write_mosaic(
    path: &Path,
    run: &SavedRun,
    keyframe_frames: &[usize],
    dataset: Option<&dyn Dataset>,
    count: usize,
    max_width_px: u32,
) -> Result<(Vec<ViewMetrics>, Vec<String>), ReportError> {
    let mut notes = Vec::new();
    let cam = run.camera();
    let f = reduction_factor(cam.width, max_width_px);
    let small = reduced_camera(&cam, f);
    if small.width == 0 || small.height == 0 {
        return Err(ReportError::stage("mosaic", format!("camera {}x{} too small to render", cam.width, cam.height)));
    }
    let depth_max_m = run.config.render.depth_max_m as f32;
    let dataset = match dataset {
        Some(d) if d.camera().width != cam.width || d.camera().height != cam.height => {
            notes.push(format!(
                "input frames are {}x{} but the run's camera is {}x{}: render-only mosaic",
                d.camera().width,
                d.camera().height,
                cam.width,
                cam.height
            ));
            None
        }
        other => other,
    };
    if keyframe_frames.len() != run.keyframe_poses.len() {
        return Err(ReportError::stage(
            "mosaic",
            format!(
                "keyframes.txt lists {} frames for {} keyframe poses",
                keyframe_frames.len(),
                run.keyframe_poses.len()
            ),
        ));
    }
    let mut rows = Vec::new();
    for k in pick_keyframes(run.keyframe_poses.len(), count) {
        let frame_index = keyframe_frames[k];
        // Each keyframe through its own submap's field, in the frame that field was mapped in.
        let submap = run.keyframe_submap(k);
        let pose = submap.to_mapped(&run.keyframe_poses[k]);
        let view = render_image(&submap.field, &small, &pose, &run.config.render, &ImageRenderConfig::default())
            .map_err(|e| ReportError::stage(format!("rendering keyframe {k}"), e))?;
        let input = match dataset.map(|d| d.frame(frame_index)) {
            Some(Ok(frame)) => Some(reduce_frame(&frame, f, depth_max_m)),
            Some(Err(e)) => {
                notes.push(format!("keyframe {k} (frame {frame_index}): input frame not readable: {e}"));
                None
            }
            None => None,
        };
        let rendered_rgb = view.rgb8();
        let (psnr_db, depth_l1_m) = match &input {
            Some((rgb, depth)) => {
                let p = psnr(rgb, &rendered_rgb).ok().filter(|v| v.is_finite());
                let d = depth_l1(depth, &view.depth_m, DepthL1Pixels::GtValid, depth_max_m).ok().map(|d| d.mean_abs_m);
                (p, d)
            }
            None => (None, None),
        };
        rows.push(Row {
            view: ViewMetrics {
                keyframe: k,
                frame: frame_index,
                width: small.width,
                height: small.height,
                psnr_db,
                depth_l1_m,
            },
            input,
            rendered_rgb,
            rendered_depth_m: view.depth_m,
        });
    }
    if dataset.is_none() && notes.is_empty() {
        notes.push(
            "input frames not found (no dataset recorded in source.json, or it moved): render-only mosaic".into(),
        );
    }
    draw_mosaic(path, &rows, (small.width, small.height), f)?;
    Ok((rows.into_iter().map(|r| r.view).collect(), notes))
}

const HEADER_H: u32 = 34;
const ROW_LABEL_H: u32 = 24;
const GAP: u32 = 6;
const FOOTER_H: u32 = 56;

/// Lays out rows of [input colour | rendered colour | input depth | rendered depth], a label over
/// each row, column titles on top and a depth colour bar below.
fn draw_mosaic(path: &Path, rows: &[Row], (w, h): (u32, u32), f: u32) -> Result<(), ReportError> {
    let cols = 4u32;
    let width = cols * w + (cols + 1) * GAP;
    let height = HEADER_H + rows.len() as u32 * (ROW_LABEL_H + h + GAP) + FOOTER_H;
    let mut buf = vec![255u8; (width * height * 3) as usize];
    // One depth range for the whole mosaic, so that colours compare across rows.
    let depth_max = rows
        .iter()
        .flat_map(|r| r.input.iter().flat_map(|i| i.1.iter()).chain(&r.rendered_depth_m))
        .copied()
        .filter(|d| d.is_finite())
        .fold(0.0f32, f32::max)
        .max(0.1);
    let mut blit = |x0: u32, y0: u32, px: &dyn Fn(usize) -> [u8; 3]| {
        for r in 0..h {
            for c in 0..w {
                let o = (((y0 + r) * width + x0 + c) * 3) as usize;
                buf[o..o + 3].copy_from_slice(&px((r * w + c) as usize));
            }
        }
    };
    let depth_px = |d: f32| if d > 0.0 && d.is_finite() { viridis((d / depth_max) as f64) } else { [0, 0, 0] };
    for (i, row) in rows.iter().enumerate() {
        let y0 = HEADER_H + i as u32 * (ROW_LABEL_H + h + GAP) + ROW_LABEL_H;
        let x = |col: u32| GAP + col * (w + GAP);
        match &row.input {
            Some((rgb, depth)) => {
                blit(x(0), y0, &|p| rgb[p]);
                blit(x(2), y0, &|p| depth_px(depth[p]));
            }
            None => {
                blit(x(0), y0, &|_| [225, 225, 225]);
                blit(x(2), y0, &|_| [225, 225, 225]);
            }
        }
        blit(x(1), y0, &|p| row.rendered_rgb[p]);
        blit(x(3), y0, &|p| depth_px(row.rendered_depth_m[p]));
    }
    let size = (width, height);
    let buf = draw_rgb(path, size, Some(buf), |root| -> DrawResult {
        let titles = ["input colour", "rendered colour", "input depth", "rendered depth"];
        for (c, t) in titles.iter().enumerate() {
            let x = (GAP + c as u32 * (w + GAP)) as i32;
            root.draw(&Text::new(t.to_string(), (x, 8), font(16)))?;
        }
        for (i, row) in rows.iter().enumerate() {
            let y = (HEADER_H + i as u32 * (ROW_LABEL_H + h + GAP)) as i32 + 3;
            let v = &row.view;
            let metrics = match (v.psnr_db, v.depth_l1_m) {
                (Some(p), Some(d)) => format!("PSNR {p:.1} dB, depth L1 {:.2} cm", 100.0 * d),
                (Some(p), None) => format!("PSNR {p:.1} dB"),
                _ => "no input frame".to_string(),
            };
            root.draw(&Text::new(
                format!("keyframe {} (frame {}): {metrics}", v.keyframe, v.frame),
                (GAP as i32, y),
                font(14),
            ))?;
            if row.input.is_none() {
                for col in [0u32, 2] {
                    let x = (GAP + col * (w + GAP) + 8) as i32;
                    let y = y + ROW_LABEL_H as i32 + h as i32 / 2 - 8;
                    root.draw(&Text::new("input not found", (x, y), font(14)))?;
                }
            }
        }
        // Depth colour bar.
        let y0 = (height - FOOTER_H + 10) as i32;
        let (x0, bar_w) = (GAP as i32 + 60, (width as i32 - 2 * GAP as i32 - 200).max(20));
        for k in 0..bar_w {
            let c = viridis(k as f64 / bar_w as f64);
            root.draw(&Rectangle::new([(x0 + k, y0), (x0 + k + 1, y0 + 14)], RGBColor(c[0], c[1], c[2]).filled()))?;
        }
        root.draw(&Text::new("depth", (GAP as i32, y0), font(14)))?;
        root.draw(&Text::new("0 m", (x0, y0 + 18), font(13)))?;
        root.draw(&Text::new(format!("{depth_max:.2} m"), (x0 + bar_w - 40, y0 + 18), font(13)))?;
        root.draw(&Text::new("black: no depth".to_string(), (x0 + bar_w + 12, y0), font(13)))?;
        root.draw(&Text::new(format!("{w}x{h} px (1/{f} of the input)"), (x0 + bar_w / 2 - 70, y0 + 18), font(13)))?;
        Ok(())
    })?;
    save_png(path, size, &buf)
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn keyframes_are_spread_evenly() {
        assert_eq!(pick_keyframes(10, 4), vec![0, 3, 6, 9]);
        assert_eq!(pick_keyframes(3, 4), vec![0, 1, 2]);
        assert_eq!(pick_keyframes(5, 1), vec![2]);
        assert_eq!(pick_keyframes(0, 4), Vec::<usize>::new());
        assert_eq!(pick_keyframes(7, 2), vec![0, 6]);
    }

    #[test]
    fn reduced_camera_maps_block_centres_to_pixels() {
        let cam = PinholeCamera { width: 640, height: 480, fx: 525.0, fy: 520.0, cx: 319.5, cy: 239.5 };
        assert_eq!(reduction_factor(640, 240), 3);
        assert_eq!(reduction_factor(200, 240), 1);
        let s = reduced_camera(&cam, 3);
        assert_eq!((s.width, s.height), (213, 160));
        // Block (c = 10) covers input pixels 30, 31, 32: its centre u = 31 sees the same ray.
        let (a, b) = (cam.ray_dir(31.0, 61.0), s.ray_dir(10.0, 20.0));
        assert!((a - b).norm() < 1e-12, "{a:?} vs {b:?}");
    }

    #[test]
    fn block_means_by_hand() {
        // 4x2 frame, factor 2: two blocks. Block 0 colours 0, 10, 20, 30 → 15; depths 1, 2, 0, 0
        // (2 of 4 valid) → 1.5. Block 1: one valid depth of 4 → 0.
        let frame = Frame {
            index: 0,
            timestamp: 0.0,
            width: 4,
            height: 2,
            rgb: vec![[0; 3], [10; 3], [100; 3], [100; 3], [20; 3], [30; 3], [100; 3], [101; 3]],
            depth_m: vec![1.0, 2.0, 3.0, 0.0, 0.0, 0.0, 0.0, 0.0],
            world_from_cam_gt: None,
        };
        let (rgb, depth) = reduce_frame(&frame, 2, 10.0);
        assert_eq!(rgb, vec![[15; 3], [100; 3]]);
        assert_eq!(depth, vec![1.5, 0.0]);
    }
}
