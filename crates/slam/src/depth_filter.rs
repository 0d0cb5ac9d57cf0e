//! Edge-preserving smoothing of the depth that mapping fits (not in the paper; docs/model.md §Depth
//! filter). A bilateral filter: each valid pixel becomes the weighted mean of the valid depths in its
//! (2r + 1)² window, weighted by a spatial Gaussian (σ = 0.75 r pixels) and a range biweight
//! (1 − (Δ/h)²)² with h = `range_sigmas` · σ(z), where σ(z) is the sensor's axial noise at the centre
//! pixel's depth (`tracking.depth_noise`). A wall's noise averages over the window, while a depth edge
//! many σ high keeps both sides. Validity does not change: a pixel without depth stays without, and a
//! pixel with depth keeps one.

use crate::config::DepthNoiseConfig;
use rayon::prelude::*;

/// The filter's parameters (`mapping.depth_filter_radius_px`, `mapping.depth_filter_range_sigmas`,
/// `tracking.depth_noise`).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct DepthFilter {
    /// Window radius in pixels; 0 leaves the depth as it is.
    pub radius_px: u32,
    /// Half-width of the range kernel in units of the centre pixel's σ(z): neighbours further than that
    /// in depth get no weight.
    pub range_sigmas: f64,
    /// The sensor's axial noise model.
    pub noise: DepthNoiseConfig,
}

impl DepthFilter {
    /// Whether the filter changes nothing (radius 0).
    pub fn is_off(&self) -> bool {
        self.radius_px == 0
    }

    /// `depth_m` (row-major, `width` wide, 0 = no measurement) smoothed as the module doc says. Rows
    /// are filtered in parallel, each output pixel from the input alone, so the result does not depend
    /// on the thread count.
    pub fn smooth(&self, depth_m: &[f32], width: usize) -> Vec<f32> {
        if self.is_off() || width == 0 {
            return depth_m.to_vec();
        }
        let r = self.radius_px as usize;
        let height = depth_m.len() / width;
        let sigma_px = 0.75 * r as f64;
        let side = 2 * r + 1;
        let spatial: Vec<f32> = (0..side * side)
            .map(|i| {
                let (dx, dy) = ((i % side) as f64 - r as f64, (i / side) as f64 - r as f64);
                (-(dx * dx + dy * dy) / (2.0 * sigma_px * sigma_px)).exp() as f32
            })
            .collect();
        let mut out = vec![0.0f32; depth_m.len()];
        out.par_chunks_mut(width).enumerate().for_each(|(row, out_row)| {
            let (rows_from, rows_to) = (row.saturating_sub(r), (row + r).min(height - 1));
            for (col, out_px) in out_row.iter_mut().enumerate() {
                let z = depth_m[row * width + col];
                if !(z > 0.0 && z.is_finite()) {
                    *out_px = z;
                    continue;
                }
                let h = (self.range_sigmas * self.noise.sigma_m(f64::from(z))) as f32;
                let inv_h2 = 1.0 / (h * h);
                let (cols_from, cols_to) = (col.saturating_sub(r), (col + r).min(width - 1));
                let (mut sum, mut weight) = (0.0f32, 0.0f32);
                for y in rows_from..=rows_to {
                    let kernel = &spatial[(y + r - row) * side..];
                    let depths = &depth_m[y * width..];
                    for x in cols_from..=cols_to {
                        let n = depths[x];
                        let t = (n - z) * (n - z) * inv_h2;
                        // Also skips neighbours without depth (0 is far outside the kernel) and NaN.
                        if !(n > 0.0 && t < 1.0) {
                            continue;
                        }
                        let w = kernel[x + r - col] * (1.0 - t) * (1.0 - t);
                        sum += w * n;
                        weight += w;
                    }
                }
                // The centre pixel has weight 1, so `weight` is at least 1.
                *out_px = sum / weight;
            }
        });
        out
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use s3slam_math::Rng;

    fn filter(radius_px: u32) -> DepthFilter {
        DepthFilter { radius_px, range_sigmas: 5.0, noise: DepthNoiseConfig::default() }
    }

    fn mean_and_std(v: &[f32]) -> (f64, f64) {
        let n = v.len() as f64;
        let mean = v.iter().map(|&x| f64::from(x)).sum::<f64>() / n;
        let var = v.iter().map(|&x| (f64::from(x) - mean).powi(2)).sum::<f64>() / n;
        (mean, var.sqrt())
    }

    /// A flat view 3 m away with the sensor's own noise (σ(3) = 14.0 mm): radius 2 averages about
    /// 16 pixels' worth, so the noise falls well below half, and the mean stays where it was.
    #[test]
    fn noise_on_a_flat_view_falls_and_its_mean_stays() {
        let (w, h) = (64usize, 48usize);
        let noise = DepthNoiseConfig::default();
        let sigma = noise.sigma_m(3.0);
        let mut rng = Rng::new(7);
        let depth: Vec<f32> = (0..w * h).map(|_| (3.0 + sigma * rng.normal()) as f32).collect();
        let out = filter(2).smooth(&depth, w);
        // Away from the image border, where the window is whole.
        let inner = |v: &[f32]| -> Vec<f32> {
            (2..h - 2).flat_map(|y| (2..w - 2).map(move |x| (y, x))).map(|(y, x)| v[y * w + x]).collect()
        };
        let (m0, s0) = mean_and_std(&inner(&depth));
        let (m1, s1) = mean_and_std(&inner(&out));
        assert!((s0 - sigma).abs() < 0.1 * sigma, "input σ {s0} against the model's {sigma}");
        assert!(s1 < 0.4 * s0, "σ {s0} -> {s1}");
        assert!((m1 - m0).abs() < 0.1 * s1, "mean {m0} -> {m1}");
    }

    /// A step from 1 m to 2 m is many σ high: each side keeps its depth exactly, and so do pixels
    /// whose window holds nothing but their own side.
    #[test]
    fn a_depth_edge_is_not_blurred() {
        let w = 10usize;
        let depth: Vec<f32> = (0..w * 6).map(|i| if i % w < 5 { 1.0 } else { 2.0 }).collect();
        let out = filter(2).smooth(&depth, w);
        assert_eq!(out, depth);
    }

    /// Pixels without depth stay without and give no weight; every pixel with depth keeps one.
    #[test]
    fn holes_stay_holes_and_do_not_pull_their_neighbours() {
        let w = 8usize;
        let mut depth = vec![2.0f32; w * 8];
        for i in [0, 9, 27, 28, 63] {
            depth[i] = 0.0;
        }
        depth[40] = f32::NAN;
        let out = filter(2).smooth(&depth, w);
        for (i, (&d, &o)) in depth.iter().zip(&out).enumerate() {
            if d > 0.0 {
                assert_eq!(o, 2.0, "pixel {i}");
            } else {
                assert!(o == d || (o.is_nan() && d.is_nan()), "pixel {i}: {d} -> {o}");
            }
        }
    }

    /// One row, radius 1 (spatial σ 0.75 px): the middle pixel of 2.00, 2.01, 2.00 m. The centre's
    /// h = 5 σ(2.01 m) = 5 (0.0012 + 0.0019 · 1.61²) = 0.0306 m, so the neighbours' range weight is
    /// (1 − (0.01/0.0306)²)² = 0.798 and their spatial weight exp(−1 / (2 · 0.5625)) = 0.411; the
    /// mean is (2.01 + 2 w · 2.00) / (1 + 2 w) with w their product.
    #[test]
    fn one_pixel_by_hand() {
        let out = filter(1).smooth(&[2.0, 2.01, 2.0], 3);
        let h = 5.0 * (0.0012 + 0.0019 * 1.61f64 * 1.61);
        let range = (1.0 - (0.01 / h).powi(2)).powi(2);
        let w = (-1.0f64 / (2.0 * 0.5625)).exp() * range;
        let want = (2.01 + 2.0 * w * 2.0) / (1.0 + 2.0 * w);
        // f32 arithmetic: 2.01 is stored as 2.0099999905.
        assert!((f64::from(out[1]) - want).abs() < 1e-6, "{} against {want}", out[1]);
    }

    #[test]
    fn radius_zero_changes_nothing() {
        let depth = [1.0f32, 0.0, 2.5, 3.0];
        assert_eq!(filter(0).smooth(&depth, 2), depth.to_vec());
    }

    #[test]
    fn the_result_does_not_depend_on_the_thread_count() {
        let (w, h) = (40usize, 30usize);
        let mut rng = Rng::new(3);
        let depth: Vec<f32> = (0..w * h).map(|_| rng.uniform_f32(1.0, 4.0)).collect();
        let one = rayon::ThreadPoolBuilder::new().num_threads(1).build().unwrap();
        let two = rayon::ThreadPoolBuilder::new().num_threads(2).build().unwrap();
        let a = one.install(|| filter(2).smooth(&depth, w));
        let b = two.install(|| filter(2).smooth(&depth, w));
        assert_eq!(a, b);
    }
}
