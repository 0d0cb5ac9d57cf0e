//! Sampling, rendering and loss settings (paper §4, eq. (3)–(5); docs/model.md §Sampling and rendering,
//! §Losses). The defaults are the paper's settings except where measured better and documented:
//! `beta_m`, `near_m`, `far_m` (see `crates/render/NOTES.md`), and the free-space terms
//! `loss_weights.free_space` = 1000 and `clip_uniform_to_depth` = true (crates/render/NOTES.md,
//! "Free-space supervision"; the paper's λ_fs = 10 and unclipped uniform samples are one `--set` away).

use crate::RenderError;
use serde::{Deserialize, Serialize};

/// The loss weights λ of paper eq. (5), docs/model.md §Losses (metric units: metres, colours in [0, 1]).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LossWeights {
    /// λ_c, weight of the colour loss (mean squared error over all rays, colours in [0, 1]).
    pub color: f64,
    /// λ_d, weight of the rendered-depth loss (squared metres, rays with valid depth).
    pub depth: f64,
    /// λ_sdf, weight of the SDF loss inside the truncation band (squared metres).
    pub sdf: f64,
    /// λ_fs, weight of the free-space loss in front of the band (squared metres). Default 1000, not the
    /// paper's 10: at 10 the SDF term (λ_sdf = 10⁴) drowns it and the tri-plane's shared plane features leave
    /// zero crossings 10–50 cm in front of surfaces that many views see as empty (measured on office0;
    /// ARCHITECTURE.md, "Free-space supervision").
    pub free_space: f64,
}

impl Default for LossWeights {
    fn default() -> Self {
        Self { color: 5.0, depth: 1.0, sdf: 10_000.0, free_space: 1000.0 }
    }
}

/// Per-ray sampling, SDF→weight rendering and loss settings shared by tracking and mapping.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RenderConfig {
    /// Samples M per ray: ⌈2M/3⌉ in the depth band, the rest uniform in [near, far]. The paper uses 64, and
    /// 128 on ScanNet.
    pub samples_per_ray: usize,
    /// SDF truncation tr (paper: 10 cm). The SDF decoder outputs distance in units of tr; the SDF and
    /// free-space losses use it.
    pub trunc_m: f64,
    /// Rendering bandwidth β in w = σ(s·tr/β)·σ(−s·tr/β). Default tr² (Co-SLAM's effective value); the
    /// paper's literal formula (eq. (3)) is β = tr = 0.1. See crates/render/NOTES.md.
    pub beta_m: f64,
    /// Half-width k of the depth-guided sample band around the measured depth D: [D − k·tr, D + k·tr] (paper:
    /// 1.2).
    pub band_half_width_tr: f64,
    /// Start of the uniform samples along camera z.
    pub near_m: f64,
    /// End of the uniform samples along camera z (also the range of rays without valid depth); covers
    /// `depth_max_m` by default.
    pub far_m: f64,
    /// For rays with valid depth, end the uniform samples at the far edge of the depth band instead of
    /// `far_m`. Samples past the band carry no loss and no weight (first-surface cut), so clipping moves them
    /// into free space, where the free-space loss supervises them: about 5× more free-space samples per ray
    /// indoors, and faster. On by default (the paper samples to `far_m`): with λ_fs = 10 alone it hurt the
    /// 20-frame demo; together with λ_fs = 1000 it is the best setting measured (ARCHITECTURE.md, "Free-space
    /// supervision").
    pub clip_uniform_to_depth: bool,
    /// Depths at or beyond this (and 0, NaN, negative) are invalid: such rays get only the colour loss. Lower
    /// it to ignore far, noisy sensor depth.
    pub depth_max_m: f64,
    /// Zero the weights of samples beyond the first SDF sign change plus tr, so surfaces behind the first one
    /// do not render.
    pub first_surface_cut: bool,
    /// Samples whose normalised rendering weight wᵢ is below this get no colour: the field decodes colour
    /// only for the others, and the rendered colour is normalised over them (C = Σ_kept w̃ᵢ cᵢ /
    /// Σ_kept w̃ᵢ; the depth keeps every weight). Colour enters the losses only through the weights, so
    /// the skipped samples, each under the threshold, move C little while their colour work (encoding,
    /// decoder, backward) is saved. Default 10⁻³: 1.4–1.6× faster end to end with the ATE held
    /// (crates/render/NOTES.md, "Colour only where the weight counts"); 0 (the paper, and the `paper`
    /// preset) decodes every sample's colour and is the one-pass renderer bit for bit.
    pub colour_min_weight: f64,
    /// Loss weights λ of paper eq. (5).
    pub loss_weights: LossWeights,
    /// Rays per work chunk of the fused kernel (sampling → field → render → loss → backward in cache; 8 rays
    /// × 64 samples keep the field's activations in L2). A speed setting: each chunk draws its samples from
    /// its own random stream, so changing it changes the samples drawn, not the method.
    pub chunk_rays: usize,
    /// Fixed number of parallel work groups, each with its own scratch and field-gradient accumulator (4
    /// bytes per field parameter: 40 MB for a 12 m box at the paper's settings). Results do not depend on the
    /// thread count; changing this changes only the summation order of field gradients. 2 suits a 2-core
    /// machine and measured faster than 4 for mapping (less accumulator traffic); raise it on machines with
    /// many cores.
    pub parallel_groups: usize,
}

impl Default for RenderConfig {
    fn default() -> Self {
        Self {
            samples_per_ray: 64,
            trunc_m: 0.1,
            beta_m: 0.01,
            band_half_width_tr: 1.2,
            near_m: 0.0,
            far_m: 10.0,
            clip_uniform_to_depth: true,
            depth_max_m: 10.0,
            first_surface_cut: true,
            colour_min_weight: 1e-3,
            loss_weights: LossWeights::default(),
            chunk_rays: 8,
            parallel_groups: 2,
        }
    }
}

impl RenderConfig {
    /// Checks every value's domain; returns a message naming the offending field.
    pub fn validate(&self) -> Result<(), RenderError> {
        let bad = |m: String| Err(RenderError::BadConfig(m));
        let positive = [
            ("trunc_m", self.trunc_m),
            ("beta_m", self.beta_m),
            ("band_half_width_tr", self.band_half_width_tr),
            ("depth_max_m", self.depth_max_m),
        ];
        for (name, v) in positive {
            if !(v.is_finite() && v > 0.0) {
                return bad(format!("{name} must be finite and > 0, got {v}"));
            }
        }
        if !(self.near_m.is_finite() && self.near_m >= 0.0) {
            return bad(format!("near_m must be finite and >= 0, got {}", self.near_m));
        }
        if !(self.far_m.is_finite() && self.far_m > self.near_m) {
            return bad(format!("far_m must be finite and > near_m ({}), got {}", self.near_m, self.far_m));
        }
        if !(self.colour_min_weight.is_finite() && (0.0..1.0).contains(&self.colour_min_weight)) {
            return bad(format!("colour_min_weight must be in [0, 1), got {}", self.colour_min_weight));
        }
        if self.samples_per_ray == 0 || self.samples_per_ray > 4096 {
            return bad(format!("samples_per_ray must be in 1..=4096, got {}", self.samples_per_ray));
        }
        if self.chunk_rays == 0 || self.parallel_groups == 0 {
            return bad("chunk_rays and parallel_groups must be >= 1".into());
        }
        let w = &self.loss_weights;
        for (name, v) in [("color", w.color), ("depth", w.depth), ("sdf", w.sdf), ("free_space", w.free_space)] {
            if !(v.is_finite() && v >= 0.0) {
                return bad(format!("loss_weights.{name} must be finite and >= 0, got {v}"));
            }
        }
        Ok(())
    }

    /// ⌈2M/3⌉: the number of depth-guided samples on a ray with valid depth.
    pub fn band_samples(&self) -> usize {
        (2 * self.samples_per_ray).div_ceil(3)
    }

    /// The depth validity rule of docs/model.md §Losses: > 0, finite, < `depth_max_m`.
    pub fn is_valid_depth(&self, depth_m: f32) -> bool {
        depth_m > 0.0 && depth_m.is_finite() && (depth_m as f64) < self.depth_max_m
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn defaults_are_valid_and_band_count_is_ceil() {
        let c = RenderConfig::default();
        c.validate().unwrap();
        assert_eq!(c.band_samples(), 43); // ⌈128/3⌉
        let c128 = RenderConfig { samples_per_ray: 128, ..c };
        assert_eq!(c128.band_samples(), 86); // ⌈256/3⌉ = 85.33 → 86
        let c3 = RenderConfig { samples_per_ray: 3, ..c };
        assert_eq!(c3.band_samples(), 2);
    }

    #[test]
    fn rejects_bad_values() {
        let c = RenderConfig::default();
        assert!(RenderConfig { beta_m: 0.0, ..c }.validate().is_err());
        assert!(RenderConfig { far_m: 0.0, ..c }.validate().is_err());
        assert!(RenderConfig { near_m: f64::NAN, ..c }.validate().is_err());
        assert!(RenderConfig { samples_per_ray: 0, ..c }.validate().is_err());
        let lw = LossWeights { sdf: -1.0, ..LossWeights::default() };
        assert!(RenderConfig { loss_weights: lw, ..c }.validate().is_err());
    }

    #[test]
    fn depth_validity_rule() {
        let c = RenderConfig::default();
        assert!(c.is_valid_depth(1.0));
        assert!(!c.is_valid_depth(0.0));
        assert!(!c.is_valid_depth(-1.0));
        assert!(!c.is_valid_depth(f32::NAN));
        assert!(!c.is_valid_depth(f32::INFINITY));
        assert!(!c.is_valid_depth(10.0));
    }
}
