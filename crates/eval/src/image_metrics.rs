//! Image metrics for rendered views: PSNR of colour images and the mean absolute depth error
//! (Depth L1) of depth images, the per-view quantity of NICE-SLAM's Depth L1 (docs/model.md §Evaluation).

use crate::EvalError;
use serde::{Deserialize, Serialize};

/// Which pixels a depth L1 averages over.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum DepthL1Pixels {
    /// Pixels where the ground truth has depth (0 < d < max), as Co-SLAM's evaluation counts them
    /// (`not_counting_missing_depth`); an estimate without depth there counts as 0 m.
    #[default]
    GtValid,
    /// Every pixel, misses counting as 0 m on either side: NICE-SLAM's original mean.
    All,
}

impl DepthL1Pixels {
    /// The name used in reports.
    pub fn as_str(self) -> &'static str {
        match self {
            Self::GtValid => "gt_valid",
            Self::All => "all",
        }
    }
}

/// A mean absolute depth difference.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct DepthL1 {
    /// Mean |gt − est| over the counted pixels, metres.
    pub mean_abs_m: f64,
    /// Pixels counted.
    pub n_pixels: usize,
}

fn same_len(what: &str, a: usize, b: usize) -> Result<(), EvalError> {
    if a != b {
        return Err(EvalError::SizeMismatch { what: what.to_string(), a, b });
    }
    if a == 0 {
        return Err(EvalError::Nothing(format!("{what}: empty images")));
    }
    Ok(())
}

/// Sum of |gt − est| and the number of pixels counted under `pixels` (gt valid: 0 < gt < gt_max_m).
pub(crate) fn depth_abs_sum(
    gt_depth_m: &[f32],
    est_depth_m: &[f32],
    pixels: DepthL1Pixels,
    gt_max_m: f32,
) -> Result<(f64, usize), EvalError> {
    same_len("depth L1", gt_depth_m.len(), est_depth_m.len())?;
    let (mut sum, mut n) = (0.0f64, 0usize);
    for (i, (&g, &e)) in gt_depth_m.iter().zip(est_depth_m).enumerate() {
        let counted = match pixels {
            DepthL1Pixels::GtValid => g > 0.0 && g < gt_max_m,
            DepthL1Pixels::All => true,
        };
        if !counted {
            continue;
        }
        if !g.is_finite() || !e.is_finite() {
            return Err(EvalError::Nothing(format!("depth L1: non-finite depth at pixel {i} (gt {g}, est {e})")));
        }
        sum += (g as f64 - e as f64).abs();
        n += 1;
    }
    Ok((sum, n))
}

/// Mean absolute depth error between a ground-truth and an estimated depth image (metres, 0 = no
/// depth). With [`DepthL1Pixels::GtValid`] pixels with gt outside (0, gt_max_m) are ignored; it is
/// an error if none is left.
pub fn depth_l1(
    gt_depth_m: &[f32],
    est_depth_m: &[f32],
    pixels: DepthL1Pixels,
    gt_max_m: f32,
) -> Result<DepthL1, EvalError> {
    let (sum, n) = depth_abs_sum(gt_depth_m, est_depth_m, pixels, gt_max_m)?;
    if n == 0 {
        return Err(EvalError::Nothing("depth L1: no pixel with ground-truth depth".into()));
    }
    Ok(DepthL1 { mean_abs_m: sum / n as f64, n_pixels: n })
}

/// PSNR from a mean squared error and the peak value: 10·log10(peak² / mse); +∞ when mse = 0.
fn psnr_from_mse(mse: f64, peak: f64) -> f64 {
    if mse == 0.0 { f64::INFINITY } else { 10.0 * (peak * peak / mse).log10() }
}

/// PSNR in dB of two 8-bit RGB images (peak 255, MSE over all channels). Identical images give
/// +∞ (which JSON writes as null).
pub fn psnr(a_rgb: &[[u8; 3]], b_rgb: &[[u8; 3]]) -> Result<f64, EvalError> {
    same_len("PSNR", a_rgb.len(), b_rgb.len())?;
    let se: f64 =
        a_rgb.iter().zip(b_rgb).flat_map(|(a, b)| (0..3).map(move |k| (a[k] as f64 - b[k] as f64).powi(2))).sum();
    Ok(psnr_from_mse(se / (3 * a_rgb.len()) as f64, 255.0))
}

/// PSNR in dB of two RGB images with channels in [0, 1] (peak 1), as the renderer produces them.
pub fn psnr_f32(a_rgb: &[[f32; 3]], b_rgb: &[[f32; 3]]) -> Result<f64, EvalError> {
    same_len("PSNR", a_rgb.len(), b_rgb.len())?;
    if let Some(i) = a_rgb.iter().chain(b_rgb).position(|c| c.iter().any(|x| !x.is_finite())) {
        return Err(EvalError::Nothing(format!("PSNR: non-finite colour at pixel {}", i % a_rgb.len())));
    }
    let se: f64 =
        a_rgb.iter().zip(b_rgb).flat_map(|(a, b)| (0..3).map(move |k| (a[k] as f64 - b[k] as f64).powi(2))).sum();
    Ok(psnr_from_mse(se / (3 * a_rgb.len()) as f64, 1.0))
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn depth_l1_by_hand() {
        // gt 1 2 0 4, est 1.5 2 3 0. Valid gt: pixels 0, 1, 3: (0.5 + 0 + 4)/3 = 1.5.
        // All pixels: (0.5 + 0 + 3 + 4)/4 = 1.875.
        let gt = [1.0, 2.0, 0.0, 4.0];
        let est = [1.5, 2.0, 3.0, 0.0];
        let v = depth_l1(&gt, &est, DepthL1Pixels::GtValid, 10.0).unwrap();
        assert_eq!((v.mean_abs_m, v.n_pixels), (1.5, 3));
        let a = depth_l1(&gt, &est, DepthL1Pixels::All, 10.0).unwrap();
        assert_eq!((a.mean_abs_m, a.n_pixels), (1.875, 4));
        // The max depth excludes far gt pixels.
        assert_eq!(depth_l1(&gt, &est, DepthL1Pixels::GtValid, 3.0).unwrap().n_pixels, 2);
        assert!(matches!(depth_l1(&gt, &est[..3], DepthL1Pixels::All, 10.0), Err(EvalError::SizeMismatch { .. })));
        assert!(depth_l1(&[0.0], &[1.0], DepthL1Pixels::GtValid, 10.0).is_err());
        assert!(depth_l1(&[1.0], &[f32::NAN], DepthL1Pixels::GtValid, 10.0).is_err());
    }

    #[test]
    fn psnr_by_hand() {
        // One of the 6 channel values differs by 10: mse = 100/6, PSNR = 10·log10(255²·6/100).
        let a = [[10u8, 20, 30], [40, 50, 60]];
        let b = [[10u8, 20, 30], [40, 60, 60]];
        let want = 10.0 * (255.0f64 * 255.0 * 6.0 / 100.0).log10();
        assert!((psnr(&a, &b).unwrap() - want).abs() < 1e-12);
        assert_eq!(psnr(&a, &a).unwrap(), f64::INFINITY);
        // [0,1] images: mse 0.01 everywhere → 20 dB.
        let x = [[0.5f32, 0.5, 0.5]; 4];
        let y = [[0.6f32, 0.4, 0.6]; 4];
        assert!((psnr_f32(&x, &y).unwrap() - 20.0).abs() < 1e-5);
        assert!(psnr(&a, &b[..1]).is_err());
        assert!(psnr_f32(&x, &[[f32::NAN, 0.0, 0.0]; 4]).is_err());
    }
}
