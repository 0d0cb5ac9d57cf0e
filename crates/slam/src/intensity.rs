//! Smoothed intensity images and their gradients, for the tracker's frame-to-frame photometric
//! residual (docs/model.md §Tracking): the previous frame's image is the reference the current
//! frame's depth points are warped into, as in direct RGB-D odometry.

use s3slam_io::Frame;

/// The 5-tap binomial filter (variance 1 px²).
const BINOMIAL: [f32; 5] = [1.0 / 16.0, 4.0 / 16.0, 6.0 / 16.0, 4.0 / 16.0, 1.0 / 16.0];

/// A pixel's intensity: the mean of its channels, in [0, 1].
pub fn pixel_intensity(rgb: [u8; 3]) -> f32 {
    (f32::from(rgb[0]) + f32::from(rgb[1]) + f32::from(rgb[2])) / (3.0 * 255.0)
}

/// `frame`'s intensity, smoothed by `passes` passes of the 5-tap binomial filter along each axis
/// (σ = √passes px; edge pixels repeated), into `out` (row-major). `tmp` is scratch.
pub fn smoothed_intensity(frame: &Frame, passes: u32, out: &mut Vec<f32>, tmp: &mut Vec<f32>) {
    let (w, h) = (frame.width as usize, frame.height as usize);
    out.clear();
    out.extend(frame.rgb.iter().map(|&c| pixel_intensity(c)));
    tmp.resize(w * h, 0.0);
    for _ in 0..passes {
        for (src, dst) in out.chunks_exact(w).zip(tmp.chunks_exact_mut(w)) {
            filter_row(src, dst);
        }
        filter_columns(tmp, out, w, h);
    }
}

/// One binomial pass along a row, edge pixels repeated. The interior is five shifted
/// multiply-adds over the whole row (they vectorise); the sums run in tap order either way.
fn filter_row(src: &[f32], dst: &mut [f32]) {
    let w = src.len();
    let at = |i: isize| src[i.clamp(0, w as isize - 1) as usize];
    let clamped = |x: usize| -> f32 { (0..5).map(|k| BINOMIAL[k] * at(x as isize + k as isize - 2)).sum() };
    if w < 5 {
        for (x, d) in dst.iter_mut().enumerate() {
            *d = clamped(x);
        }
        return;
    }
    let interior = &mut dst[2..w - 2];
    for (d, &s) in interior.iter_mut().zip(&src[..w - 4]) {
        *d = BINOMIAL[0] * s;
    }
    for k in 1..5 {
        for (d, &s) in interior.iter_mut().zip(&src[k..k + w - 4]) {
            *d += BINOMIAL[k] * s;
        }
    }
    for x in [0, 1, w - 2, w - 1] {
        dst[x] = clamped(x);
    }
}

/// One binomial pass down the columns of `src` (w × h) into `dst`, edge rows repeated; whole rows
/// at a time, so the inner loop runs along memory.
fn filter_columns(src: &[f32], dst: &mut [f32], w: usize, h: usize) {
    for y in 0..h {
        let rows: [&[f32]; 5] = std::array::from_fn(|k| {
            let r = (y as isize + k as isize - 2).clamp(0, h as isize - 1) as usize;
            &src[r * w..(r + 1) * w]
        });
        let out = &mut dst[y * w..(y + 1) * w];
        for (d, &s) in out.iter_mut().zip(rows[0]) {
            *d = BINOMIAL[0] * s;
        }
        for k in 1..5 {
            for (d, &s) in out.iter_mut().zip(rows[k]) {
                *d += BINOMIAL[k] * s;
            }
        }
    }
}

/// Halves a w × h image by 2 × 2 means into ⌊w/2⌋ × ⌊h/2⌋ (an odd last column or row is dropped).
/// Each output pixel sits where `PinholeCamera::scaled` puts it: the centre of its four inputs.
pub fn half_resolution(image: &[f32], w: usize, h: usize, out: &mut Vec<f32>) {
    let (w2, h2) = (w / 2, h / 2);
    out.clear();
    out.reserve(w2 * h2);
    for r in 0..h2 {
        let (top, bottom) = (&image[2 * r * w..2 * r * w + 2 * w2], &image[(2 * r + 1) * w..(2 * r + 1) * w + 2 * w2]);
        out.extend(
            top.chunks_exact(2).zip(bottom.chunks_exact(2)).map(|(t, b)| 0.25 * ((t[0] + t[1]) + (b[0] + b[1]))),
        );
    }
}

/// Central-difference gradient (∂I/∂u, ∂I/∂v) at pixel `i` of an image `w` pixels wide; `i` must not
/// lie on the image's one-pixel border (the differences read its four neighbours).
pub fn central_difference(image: &[f32], w: usize, i: usize) -> [f32; 2] {
    [0.5 * (image[i + 1] - image[i - 1]), 0.5 * (image[i + w] - image[i - w])]
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frame(w: u32, h: u32, f: impl Fn(u32, u32) -> u8) -> Frame {
        Frame {
            index: 0,
            timestamp: 0.0,
            width: w,
            height: h,
            rgb: (0..h).flat_map(|r| (0..w).map(move |c| (c, r))).map(|(c, r)| [f(c, r); 3]).collect(),
            depth_m: vec![1.0; (w * h) as usize],
            world_from_cam_gt: None,
        }
    }

    /// The filter written the plain way: every tap clamped, one axis then the other.
    fn reference_smoothing(img: &[f32], w: usize, h: usize, passes: u32) -> Vec<f32> {
        let mut a = img.to_vec();
        for _ in 0..passes {
            let at = |v: &[f32], x: isize, y: isize| {
                v[y.clamp(0, h as isize - 1) as usize * w + x.clamp(0, w as isize - 1) as usize]
            };
            let b: Vec<f32> = (0..w * h)
                .map(|i| {
                    (0..5).map(|k| BINOMIAL[k] * at(&a, (i % w) as isize + k as isize - 2, (i / w) as isize)).sum()
                })
                .collect();
            a = (0..w * h)
                .map(|i| {
                    (0..5).map(|k| BINOMIAL[k] * at(&b, (i % w) as isize, (i / w) as isize + k as isize - 2)).sum()
                })
                .collect();
        }
        a
    }

    #[test]
    fn smoothing_matches_the_plain_filter_and_keeps_constants() {
        let f = frame(23, 17, |c, r| ((c * 37 + r * 91) % 256) as u8);
        let raw: Vec<f32> = f.rgb.iter().map(|&c| pixel_intensity(c)).collect();
        let (mut out, mut tmp) = (Vec::new(), Vec::new());
        for passes in [0, 1, 3] {
            smoothed_intensity(&f, passes, &mut out, &mut tmp);
            let expected = reference_smoothing(&raw, 23, 17, passes);
            // Same taps, sums in another order: f32 rounding only.
            let worst = out.iter().zip(&expected).map(|(a, b)| (a - b).abs()).fold(0.0f32, f32::max);
            assert!(worst < 1e-6, "{passes} passes: {worst}");
        }
        let flat = frame(9, 8, |_, _| 128);
        smoothed_intensity(&flat, 3, &mut out, &mut tmp);
        assert!(out.iter().all(|&v| (v - 128.0 / 255.0).abs() < 1e-6));
    }

    #[test]
    fn one_pass_spreads_an_impulse_by_the_binomial_weights() {
        // A white pixel at (4, 4) of a black 9 × 9 image: one pass gives the outer product of
        // [1, 4, 6, 4, 1]/16 with itself, so (4, 4) holds 36/256 and (5, 3) holds 16/256.
        let f = frame(9, 9, |c, r| if (c, r) == (4, 4) { 255 } else { 0 });
        let (mut out, mut tmp) = (Vec::new(), Vec::new());
        smoothed_intensity(&f, 1, &mut out, &mut tmp);
        assert!((out[4 * 9 + 4] - 36.0 / 256.0).abs() < 1e-7);
        assert!((out[3 * 9 + 5] - 16.0 / 256.0).abs() < 1e-7);
        assert!((out[2 * 9 + 2] - 1.0 / 256.0).abs() < 1e-7);
        assert!((out.iter().sum::<f32>() - 1.0).abs() < 1e-6);
    }

    #[test]
    fn halving_takes_two_by_two_means() {
        // 5 × 3: the last column and row are dropped; out (0, 0) = mean of 0, 1, 5, 6 = 3.
        let img: Vec<f32> = (0..15).map(|i| i as f32).collect();
        let mut out = Vec::new();
        half_resolution(&img, 5, 3, &mut out);
        assert_eq!(out, vec![3.0, 5.0]);
    }

    #[test]
    fn the_gradient_of_a_ramp_is_its_slope() {
        // I = 0.01·u + 0.02·v: central differences are exact at every interior pixel.
        let (w, h) = (6, 5);
        let img: Vec<f32> = (0..w * h).map(|i| 0.01 * (i % w) as f32 + 0.02 * (i / w) as f32).collect();
        for y in 1..h - 1 {
            for x in 1..w - 1 {
                let g = central_difference(&img, w, y * w + x);
                assert!((g[0] - 0.01).abs() < 1e-6 && (g[1] - 0.02).abs() < 1e-6, "({x}, {y}): {g:?}");
            }
        }
    }
}
