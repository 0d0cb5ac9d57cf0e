//! Optional structured-light depth-noise model for synthetic frames (part 4): axial
//! noise growing with depth², disparity quantisation, and dropouts at grazing angles, at depth
//! edges and at random, in the spirit of Kinect v1 measurements (Nguyen, Izadi, Lovell 2012:
//! σ_z(z) = 0.0012 + 0.0019 (z − 0.4)² m; Khoshelham & Elberink 2012 for the disparity steps).
//!
//! Off by default: sequences render exact depth unless a [`DepthNoise`] is given. Every random
//! draw comes from `Rng::new(seed).fork(frame).fork(row)`, so a frame's noise is the same
//! whatever order or thread count frames are rendered in.

use crate::SynthError;
use s3slam_math::Rng;

/// How measured depth is quantised.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Quantisation {
    /// Keep f32 depth.
    None,
    /// Round to whole millimetres (what a 16-bit mm PNG stores anyway).
    Millimetre,
    /// Round disparity `baseline · focal / z` to `1 / subpixel` pixel, as a structured-light
    /// sensor does; the depth step is z² / (baseline · focal · subpixel).
    Disparity {
        /// Projector–camera baseline in metres.
        baseline_m: f64,
        /// Focal length of the sensor in pixels. Fixed (not the render camera's), so the steps
        /// are the sensor's whatever resolution is rendered.
        focal_px: f64,
        /// Disparity sub-pixel resolution (Kinect v1: 8).
        subpixel: f64,
    },
}

/// Depth-noise parameters. `Default` gives a Kinect-v1-like sensor (values in each field's doc).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct DepthNoise {
    /// Seed of the noise streams (default 0).
    pub seed: u64,
    /// Axial σ at the reference depth, metres (default 0.0012).
    pub sigma_const_m: f64,
    /// Growth of axial σ with (z − z_ref)², 1/m (default 0.0019).
    pub sigma_quad_per_m: f64,
    /// Reference depth of the quadratic term, metres (default 0.4).
    pub sigma_ref_depth_m: f64,
    /// Quantisation (default: disparity, baseline 0.075 m, focal 580 px, 1/8 px).
    pub quantisation: Quantisation,
    /// Incidence angle (between ray and surface normal) where grazing dropouts start, degrees
    /// (default 70): the dropout probability rises linearly from 0 there to 1 at `grazing_max_deg`.
    pub grazing_start_deg: f64,
    /// Incidence angle beyond which no depth is returned, degrees (default 85).
    pub grazing_max_deg: f64,
    /// A depth jump to a 4-neighbour larger than this (or a neighbour with no depth) marks a
    /// depth edge, metres (default 0.05, plus 2 % of the depth, see `edge_jump_rel`).
    pub edge_jump_m: f64,
    /// Relative part of the edge threshold, times the pixel's depth (default 0.02).
    pub edge_jump_rel: f64,
    /// Probability that an edge pixel loses its depth (default 0.6).
    pub edge_dropout_prob: f64,
    /// Probability that any pixel loses its depth (default 0.002).
    pub random_dropout_prob: f64,
    /// Nearest measurable depth, metres (default 0.4).
    pub min_depth_m: f64,
    /// Farthest measurable depth, metres (default 8.0).
    pub max_depth_m: f64,
}

impl Default for DepthNoise {
    fn default() -> Self {
        Self {
            seed: 0,
            sigma_const_m: 0.0012,
            sigma_quad_per_m: 0.0019,
            sigma_ref_depth_m: 0.4,
            quantisation: Quantisation::Disparity { baseline_m: 0.075, focal_px: 580.0, subpixel: 8.0 },
            grazing_start_deg: 70.0,
            grazing_max_deg: 85.0,
            edge_jump_m: 0.05,
            edge_jump_rel: 0.02,
            edge_dropout_prob: 0.6,
            random_dropout_prob: 0.002,
            min_depth_m: 0.4,
            max_depth_m: 8.0,
        }
    }
}

impl DepthNoise {
    /// Checks that every parameter is finite and in range.
    pub fn validate(&self) -> Result<(), SynthError> {
        let bad = |what: &str| Err(SynthError::BadOptions(format!("depth noise: {what}")));
        let all = [
            self.sigma_const_m,
            self.sigma_quad_per_m,
            self.sigma_ref_depth_m,
            self.grazing_start_deg,
            self.grazing_max_deg,
            self.edge_jump_m,
            self.edge_jump_rel,
            self.edge_dropout_prob,
            self.random_dropout_prob,
            self.min_depth_m,
            self.max_depth_m,
        ];
        if all.iter().any(|x| !x.is_finite()) {
            return bad("non-finite parameter");
        }
        if self.sigma_const_m < 0.0 || self.sigma_quad_per_m < 0.0 {
            return bad("negative noise sigma");
        }
        for p in [self.edge_dropout_prob, self.random_dropout_prob] {
            if !(0.0..=1.0).contains(&p) {
                return bad(&format!("probability {p} outside [0, 1]"));
            }
        }
        if !(0.0 < self.grazing_start_deg
            && self.grazing_start_deg < self.grazing_max_deg
            && self.grazing_max_deg <= 90.0)
        {
            return bad("need 0 < grazing_start_deg < grazing_max_deg <= 90");
        }
        if !(0.0 <= self.min_depth_m && self.min_depth_m < self.max_depth_m) {
            return bad("need 0 <= min_depth_m < max_depth_m");
        }
        if let Quantisation::Disparity { baseline_m, focal_px, subpixel } = self.quantisation
            && !(baseline_m > 0.0 && focal_px > 0.0 && subpixel > 0.0 && (baseline_m * focal_px * subpixel).is_finite())
        {
            return bad("disparity quantisation needs positive, finite baseline, focal and subpixel");
        }
        Ok(())
    }

    /// Axial noise σ at depth `z_m`, metres.
    pub fn sigma_m(&self, z_m: f64) -> f64 {
        let dz = z_m - self.sigma_ref_depth_m;
        self.sigma_const_m + self.sigma_quad_per_m * dz * dz
    }

    /// Applies the quantisation to a depth (0 stays 0).
    pub fn quantise(&self, z_m: f64) -> f64 {
        if z_m <= 0.0 {
            return 0.0;
        }
        match self.quantisation {
            Quantisation::None => z_m,
            Quantisation::Millimetre => (z_m * 1000.0).round() / 1000.0,
            Quantisation::Disparity { baseline_m, focal_px, subpixel } => {
                let bf = baseline_m * focal_px;
                let disparity = (bf / z_m * subpixel).round() / subpixel;
                if disparity > 0.0 { bf / disparity } else { 0.0 }
            }
        }
    }

    /// Dropout probability from the grazing angle, given |cos| of the incidence angle.
    fn grazing_dropout(&self, cos_incidence: f64) -> f64 {
        let angle = cos_incidence.clamp(0.0, 1.0).acos().to_degrees();
        ((angle - self.grazing_start_deg) / (self.grazing_max_deg - self.grazing_start_deg)).clamp(0.0, 1.0)
    }

    /// Turns exact z-depth into measured depth, in place. `cos_incidence[i]` is |cos| of the
    /// angle between pixel i's ray and the surface normal (ignored where depth is 0). Row-major,
    /// `width` pixels per row; `frame` selects the frame's noise stream. Buffers whose sizes
    /// disagree are an error.
    pub fn apply(
        &self,
        depth_m: &mut [f32],
        cos_incidence: &[f32],
        width: usize,
        frame: u64,
    ) -> Result<(), SynthError> {
        use rayon::prelude::*;
        if width == 0 || depth_m.len() != cos_incidence.len() || !depth_m.len().is_multiple_of(width) {
            return Err(SynthError::BadOptions(format!(
                "depth noise: {} depth values, {} incidence values, width {width}",
                depth_m.len(),
                cos_incidence.len()
            )));
        }
        let exact = depth_m.to_vec();
        let height = exact.len() / width;
        let frame_rng = Rng::new(self.seed).fork(frame);
        depth_m.par_chunks_mut(width).enumerate().for_each(|(row, out)| {
            let mut rng = frame_rng.fork(row as u64);
            for (col, z_out) in out.iter_mut().enumerate() {
                let i = row * width + col;
                let z = exact[i] as f64;
                // Draw a fixed number of variates per pixel so streams stay aligned.
                let (u_drop, u_edge, u_graze, g) = (rng.next_f64(), rng.next_f64(), rng.next_f64(), rng.normal());
                if z <= 0.0 {
                    *z_out = 0.0;
                    continue;
                }
                let threshold = self.edge_jump_m + self.edge_jump_rel * z;
                let neighbours = [
                    (col > 0).then(|| exact[i - 1]),
                    (col + 1 < width).then(|| exact[i + 1]),
                    (row > 0).then(|| exact[i - width]),
                    (row + 1 < height).then(|| exact[i + width]),
                ];
                let on_edge = neighbours.iter().flatten().any(|&n| n <= 0.0 || (n as f64 - z).abs() > threshold);
                let dropped = u_drop < self.random_dropout_prob
                    || (on_edge && u_edge < self.edge_dropout_prob)
                    || u_graze < self.grazing_dropout(cos_incidence[i] as f64);
                let measured = self.quantise(z + self.sigma_m(z) * g);
                *z_out = if dropped || measured < self.min_depth_m || measured > self.max_depth_m {
                    0.0
                } else {
                    measured as f32
                };
            }
        });
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn no_dropouts() -> DepthNoise {
        DepthNoise {
            edge_dropout_prob: 0.0,
            random_dropout_prob: 0.0,
            grazing_start_deg: 89.0,
            grazing_max_deg: 90.0,
            ..DepthNoise::default()
        }
    }

    #[test]
    fn sigma_grows_quadratically_and_matches_the_kinect_fit() {
        let n = DepthNoise::default();
        assert!((n.sigma_m(0.4) - 0.0012).abs() < 1e-12);
        assert!((n.sigma_m(3.4) - (0.0012 + 0.0019 * 9.0)).abs() < 1e-12);
        // Empirical σ of the noise at 3 m, without quantisation, matches the model.
        let noise = DepthNoise { quantisation: Quantisation::None, ..no_dropouts() };
        let (w, h) = (100, 100);
        let mut d = vec![3.0f32; w * h];
        noise.apply(&mut d, &vec![1.0; w * h], w, 0).unwrap();
        let mean = d.iter().map(|&x| x as f64).sum::<f64>() / d.len() as f64;
        let var = d.iter().map(|&x| (x as f64 - mean).powi(2)).sum::<f64>() / d.len() as f64;
        let want = noise.sigma_m(3.0);
        assert!((mean - 3.0).abs() < 3.0 * want / 100.0, "mean {mean}");
        assert!((var.sqrt() / want - 1.0).abs() < 0.03, "sigma {} vs {want}", var.sqrt());
    }

    #[test]
    fn disparity_steps_match_closed_form() {
        let n = DepthNoise::default();
        // Step near z: z² / (b f s) = 9 / (0.075 · 580 · 8) ≈ 2.59 cm at 3 m.
        let mut levels: Vec<f64> = (0..2000).map(|k| n.quantise(2.9 + k as f64 * 1e-4)).collect();
        levels.dedup();
        let steps: Vec<f64> = levels.windows(2).map(|w| w[1] - w[0]).collect();
        let mid = steps[steps.len() / 2];
        assert!((mid - 9.0 / (0.075 * 580.0 * 8.0)).abs() < 0.002, "step {mid}");
        assert_eq!(n.quantise(0.0), 0.0);
        let mm = DepthNoise { quantisation: Quantisation::Millimetre, ..n };
        assert!((mm.quantise(1.23456) - 1.235).abs() < 1e-12);
    }

    #[test]
    fn dropouts_at_grazing_angles_edges_and_range() {
        let n = DepthNoise { random_dropout_prob: 0.0, ..DepthNoise::default() };
        let (w, h) = (64, 64);
        // Left half at 1 m facing the camera, right half at 3 m seen at 88° (always dropped).
        let mut d: Vec<f32> = (0..w * h).map(|i| if i % w < w / 2 { 1.0 } else { 3.0 }).collect();
        let cos: Vec<f32> = (0..w * h).map(|i| if i % w < w / 2 { 1.0 } else { 88f32.to_radians().cos() }).collect();
        d[0] = 0.2; // too close
        n.apply(&mut d, &cos, w, 7).unwrap();
        assert!(n.apply(&mut d, &cos[1..], w, 7).is_err());
        assert!(n.apply(&mut d, &cos, 0, 7).is_err());
        assert_eq!(d[0], 0.0);
        assert!((0..h).all(|r| d[r * w + w / 2 + 1] == 0.0), "grazing pixels are dropped");
        let edge_col = w / 2 - 1;
        let edge_drops = (0..h).filter(|&r| d[r * w + edge_col] == 0.0).count();
        assert!(edge_drops > h / 4 && edge_drops < h, "edge drops {edge_drops}/{h}");
        let interior = (1..h).map(|r| d[r * w + 10]).filter(|&z| z == 0.0).count();
        assert_eq!(interior, 0, "flat frontal interior keeps its depth");
    }

    #[test]
    fn seeded_and_frame_dependent() {
        let n = DepthNoise::default();
        let run = |noise: &DepthNoise, frame| {
            let mut d = vec![2.0f32; 32 * 8];
            noise.apply(&mut d, &vec![1.0; 32 * 8], 32, frame).unwrap();
            d
        };
        assert_eq!(run(&n, 3), run(&n, 3));
        assert_ne!(run(&n, 3), run(&n, 4));
        assert_ne!(run(&n, 3), run(&DepthNoise { seed: 1, ..n }, 3));
        let one = rayon::ThreadPoolBuilder::new().num_threads(1).build().unwrap();
        assert_eq!(run(&n, 3), one.install(|| run(&n, 3)));
    }

    #[test]
    fn rejects_bad_parameters() {
        assert!(DepthNoise::default().validate().is_ok());
        assert!(DepthNoise { edge_dropout_prob: 1.5, ..Default::default() }.validate().is_err());
        assert!(DepthNoise { sigma_const_m: f64::NAN, ..Default::default() }.validate().is_err());
        assert!(DepthNoise { grazing_start_deg: 86.0, ..Default::default() }.validate().is_err());
        let q = Quantisation::Disparity { baseline_m: 0.0, focal_px: 580.0, subpixel: 8.0 };
        assert!(DepthNoise { quantisation: q, ..Default::default() }.validate().is_err());
    }
}
