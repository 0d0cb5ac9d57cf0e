//! One ray's SDF→weight volume rendering and its four losses, forward and backward
//! (paper eq. (3)–(5); docs/model.md §Sampling and rendering, §Losses):
//! `w̃ᵢ = σ(sᵢ·tr/β)·σ(−sᵢ·tr/β)`, zeroed beyond the first surface crossing + tr and for samples
//! outside the scene box, `wᵢ = w̃ᵢ / (Σ w̃ + ε)`, `C = Σ wᵢ cᵢ`, `D = Σ wᵢ tᵢ`.
//!
//! The backward gives ∂L/∂sᵢ and ∂L/∂cᵢ for the batch loss L, given the factors by which this
//! ray's terms enter L ([`LossScale`]). Generic over [`Real`] so tests can check it in f64.

use crate::{Real, RenderConfig};

/// Guards the weight normalisation of rays whose weights all vanish (far from any surface).
const WEIGHT_EPS: f64 = 1e-8;

/// Rendering constants in the kernel's scalar type.
#[derive(Clone, Copy, Debug)]
pub struct CompositeParams<T> {
    /// tr (m).
    pub trunc: T,
    /// tr/β: converts the SDF in units of tr to the sigmoid argument.
    pub sdf_to_logit: T,
    /// Apply the first-surface cut.
    pub cut: bool,
}

impl<T: Real> CompositeParams<T> {
    /// From a validated config.
    pub fn new(cfg: &RenderConfig) -> Self {
        Self {
            trunc: T::from_f64(cfg.trunc_m),
            sdf_to_logit: T::from_f64(cfg.trunc_m / cfg.beta_m),
            cut: cfg.first_surface_cut,
        }
    }
}

/// d L / d(per-ray term) for the four terms: λ_c/N, λ_d/|R|, λ_sdf/|R|, λ_fs/|R|.
#[derive(Clone, Copy, Debug)]
pub struct LossScale<T> {
    /// Factor of the ray's colour squared error (mean over channels).
    pub color: T,
    /// Factor of the ray's squared depth error.
    pub depth: T,
    /// Factor of the ray's mean band SDF error.
    pub sdf: T,
    /// Factor of the ray's mean free-space error.
    pub free_space: T,
}

/// The field's values at one ray's samples, sorted by t.
#[derive(Clone, Copy, Debug)]
pub struct RaySamples<'a, T> {
    /// Sample depths along camera z (m), ascending.
    pub t: &'a [T],
    /// SDF in units of tr.
    pub sdf: &'a [T],
    /// Colour in [0, 1].
    pub rgb: &'a [[T; 3]],
    /// Inside the scene box; samples outside get zero weight and no loss.
    pub inside: &'a [bool],
    /// Samples whose colour was decoded (`render.colour_min_weight`); `None`: all. The colour is then
    /// normalised over these, C = Σ_kept w̃ᵢ cᵢ / Σ_kept w̃ᵢ, while the depth keeps every weight.
    pub colour_kept: Option<&'a [bool]>,
}

/// The ray's observation.
#[derive(Clone, Copy, Debug)]
pub struct RayTarget<T> {
    /// Observed colour in [0, 1].
    pub rgb: [T; 3],
    /// Observed depth (m) when valid (paper eq. (4)–(5); docs/model.md §Losses); `None` leaves only the
    /// colour loss.
    pub depth_m: Option<T>,
}

/// Forward results of one ray. Loss terms are the per-ray values before the batch means.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct RayOutput<T> {
    /// Rendered colour.
    pub rgb: [T; 3],
    /// Rendered depth (m).
    pub depth_m: T,
    /// Σ w̃ before normalisation (≈ 0: the ray saw no surface).
    pub weight_sum: T,
    /// Depth of the first + → − SDF crossing, when there is one.
    pub surface_t: Option<T>,
    /// (C − C_gt)² averaged over the channels.
    pub color_se: f64,
    /// (D − D_gt)², 0 without valid depth.
    pub depth_se: f64,
    /// Mean over band samples of (s·tr − (D_gt − t))², 0 without any.
    pub sdf_mean: f64,
    /// Mean over free-space samples of (s·tr − tr)², 0 without any.
    pub fs_mean: f64,
}

/// Per-ray scratch (length M), reused across rays.
#[derive(Clone, Debug, Default)]
pub struct RayWork<T> {
    w_raw: Vec<T>,
    dw_raw: Vec<T>,
}

impl<T: Real> RayWork<T> {
    /// Scratch for rays of up to `m` samples.
    pub fn new(m: usize) -> Self {
        Self { w_raw: vec![T::ZERO; m], dw_raw: vec![T::ZERO; m] }
    }

    fn ensure(&mut self, m: usize) {
        if self.w_raw.len() < m {
            self.w_raw.resize(m, T::ZERO);
            self.dw_raw.resize(m, T::ZERO);
        }
    }
}

/// Returns (σ(x)·σ(−x), its derivative in x), computed without overflow for any |x|.
#[inline(always)]
pub fn bell<T: Real>(x: T) -> (T, T) {
    let ax = if x < T::ZERO { -x } else { x };
    let e = (-ax).exp();
    let d = T::ONE + e;
    let w = e / (d * d);
    let sig = if x < T::ZERO { e / d } else { T::ONE / d };
    (w, w * (T::ONE - sig - sig))
}

/// First + → − crossing of the SDF over the inside samples, linearly interpolated in t.
pub fn first_crossing<T: Real>(s: &RaySamples<'_, T>) -> Option<T> {
    let mut prev: Option<(T, T)> = None;
    for i in 0..s.t.len() {
        if !s.inside[i] {
            continue;
        }
        let (t, v) = (s.t[i], s.sdf[i]);
        if let Some((tp, vp)) = prev
            && vp > T::ZERO
            && v <= T::ZERO
        {
            return Some(tp + vp / (vp - v) * (t - tp));
        }
        prev = Some((t, v));
    }
    None
}

/// Raw weights w̃ᵢ and their derivatives in sᵢ into `work` (zero for samples outside the box or beyond
/// the first-surface cut); returns (Σ w̃, the first crossing). Reads no colour.
fn raw_weights<T: Real>(p: &CompositeParams<T>, s: &RaySamples<'_, T>, work: &mut RayWork<T>) -> (T, Option<T>) {
    let m = s.t.len();
    work.ensure(m);
    let surface_t = first_crossing(s);
    let t_limit = match (p.cut, surface_t) {
        (true, Some(tc)) => Some(tc + p.trunc),
        _ => None,
    };
    let mut w_sum = T::ZERO;
    for i in 0..m {
        let active = s.inside[i] && t_limit.is_none_or(|tl| s.t[i] <= tl);
        let (w, dw) = if active { bell(s.sdf[i] * p.sdf_to_logit) } else { (T::ZERO, T::ZERO) };
        work.w_raw[i] = w;
        work.dw_raw[i] = dw * p.sdf_to_logit;
        w_sum += w;
    }
    (w_sum, surface_t)
}

/// Marks the samples of one ray whose normalised weight wᵢ is at least `min_weight`: only those need a
/// colour (`render.colour_min_weight`, docs/model.md §Sampling and rendering). [`composite_ray`] then
/// normalises the colour over the kept samples ([`RaySamples::colour_kept`]): a surface of one colour
/// renders exactly, and in general C moves by at most twice the skipped share of the weight.
/// Reads no colour (`s.rgb` may be stale).
pub fn colour_needed<T: Real>(
    p: &CompositeParams<T>,
    s: &RaySamples<'_, T>,
    min_weight: T,
    work: &mut RayWork<T>,
    keep: &mut [bool],
) {
    let (w_sum, _) = raw_weights(p, s, work);
    let threshold = min_weight * (w_sum + T::from_f64(WEIGHT_EPS));
    for (k, &w) in keep.iter_mut().zip(work.w_raw.iter()).take(s.t.len()) {
        *k = w > T::ZERO && w >= threshold;
    }
}

/// Renders one ray and evaluates its losses. With `grads = Some((d_sdf, d_rgb))`, writes
/// ∂L/∂sᵢ and ∂L/∂cᵢ (overwriting) for the batch loss L whose per-ray factors are `scale`.
pub fn composite_ray<T: Real>(
    p: &CompositeParams<T>,
    s: &RaySamples<'_, T>,
    target: &RayTarget<T>,
    scale: &LossScale<T>,
    work: &mut RayWork<T>,
    grads: Option<(&mut [T], &mut [[T; 3]])>,
) -> RayOutput<T> {
    let m = s.t.len();
    let (w_sum, surface_t) = raw_weights(p, s, work);
    let inv = T::ONE / (w_sum + T::from_f64(WEIGHT_EPS));
    let kept = |i: usize| s.colour_kept.is_none_or(|k| k[i]);
    let inv_c = match s.colour_kept {
        None => inv,
        Some(k) => {
            let w_kept = (0..m).filter(|&i| k[i]).fold(T::ZERO, |a, i| a + work.w_raw[i]);
            T::ONE / (w_kept + T::from_f64(WEIGHT_EPS))
        }
    };
    let (mut c, mut d) = ([T::ZERO; 3], T::ZERO);
    for i in 0..m {
        let w = work.w_raw[i] * inv;
        let wc = if kept(i) { work.w_raw[i] * inv_c } else { T::ZERO };
        for (ch, c_ch) in c.iter_mut().enumerate() {
            *c_ch += wc * s.rgb[i][ch];
        }
        d += w * s.t[i];
    }

    let third = T::from_f64(1.0 / 3.0);
    let color_err = [c[0] - target.rgb[0], c[1] - target.rgb[1], c[2] - target.rgb[2]];
    let color_se = (color_err[0] * color_err[0] + color_err[1] * color_err[1] + color_err[2] * color_err[2]) * third;

    // Band and free-space terms over the inside samples.
    let (mut depth_se, mut sdf_sum, mut fs_sum, mut n_band, mut n_fs) = (T::ZERO, T::ZERO, T::ZERO, 0usize, 0usize);
    if let Some(dgt) = target.depth_m {
        depth_se = (d - dgt) * (d - dgt);
        for i in 0..m {
            if !s.inside[i] {
                continue;
            }
            let ahead = dgt - s.t[i];
            if ahead.abs() <= p.trunc {
                let r = s.sdf[i] * p.trunc - ahead;
                sdf_sum += r * r;
                n_band += 1;
            } else if ahead > p.trunc {
                let r = (s.sdf[i] - T::ONE) * p.trunc;
                fs_sum += r * r;
                n_fs += 1;
            }
        }
    }
    let mean = |sum: T, n: usize| if n > 0 { sum.to_f64() / n as f64 } else { 0.0 };
    let out = RayOutput {
        rgb: c,
        depth_m: d,
        weight_sum: w_sum,
        surface_t,
        color_se: color_se.to_f64(),
        depth_se: depth_se.to_f64(),
        sdf_mean: mean(sdf_sum, n_band),
        fs_mean: mean(fs_sum, n_fs),
    };

    let Some((d_sdf, d_rgb)) = grads else { return out };
    let two = T::from_f64(2.0);
    let g_c = [
        scale.color * two * third * color_err[0],
        scale.color * two * third * color_err[1],
        scale.color * two * third * color_err[2],
    ];
    let g_d = match target.depth_m {
        Some(dgt) => scale.depth * two * (d - dgt),
        None => T::ZERO,
    };
    if let Some(k) = s.colour_kept {
        // Two normalisations: ∂L/∂w̃_j = g_d (t_j − D)/(Σw̃ + ε) + [j kept] g_c·(c_j − C)/(Σ_kept w̃ + ε).
        let gc_mean = g_c[0] * c[0] + g_c[1] * c[1] + g_c[2] * c[2];
        for i in 0..m {
            let depth_part = g_d * (s.t[i] - d) * inv;
            if k[i] {
                let wc = work.w_raw[i] * inv_c;
                let gc = g_c[0] * s.rgb[i][0] + g_c[1] * s.rgb[i][1] + g_c[2] * s.rgb[i][2];
                d_rgb[i] = [wc * g_c[0], wc * g_c[1], wc * g_c[2]];
                d_sdf[i] = (depth_part + (gc - gc_mean) * inv_c) * work.dw_raw[i];
            } else {
                d_rgb[i] = [T::ZERO; 3];
                d_sdf[i] = depth_part * work.dw_raw[i];
            }
        }
    } else {
        // g_i = ∂L/∂w_i; through the normalisation ∂L/∂w̃_j = (g_j − Σ w_i g_i)/(Σw̃ + ε).
        let mut g_mean = T::ZERO;
        for (i, (ds, dc)) in d_sdf.iter_mut().zip(d_rgb.iter_mut()).enumerate().take(m) {
            let w = work.w_raw[i] * inv;
            let g = g_c[0] * s.rgb[i][0] + g_c[1] * s.rgb[i][1] + g_c[2] * s.rgb[i][2] + g_d * s.t[i];
            g_mean += w * g;
            *dc = [w * g_c[0], w * g_c[1], w * g_c[2]];
            *ds = g; // temporarily ∂L/∂w_i
        }
        for (ds, &dw) in d_sdf.iter_mut().zip(work.dw_raw.iter()).take(m) {
            *ds = (*ds - g_mean) * inv * dw;
        }
    }
    if let Some(dgt) = target.depth_m {
        let k_band = if n_band > 0 { scale.sdf * two * p.trunc / T::from_f64(n_band as f64) } else { T::ZERO };
        let k_fs = if n_fs > 0 { scale.free_space * two * p.trunc / T::from_f64(n_fs as f64) } else { T::ZERO };
        for (i, ds) in d_sdf.iter_mut().enumerate().take(m) {
            if !s.inside[i] {
                continue;
            }
            let ahead = dgt - s.t[i];
            if ahead.abs() <= p.trunc {
                *ds += k_band * (s.sdf[i] * p.trunc - ahead);
            } else if ahead > p.trunc {
                *ds += k_fs * (s.sdf[i] - T::ONE) * p.trunc;
            }
        }
    }
    out
}

/// The batch loss contribution of one ray: `scale · terms`, in f64.
pub fn ray_loss<T: Real>(out: &RayOutput<T>, scale: &LossScale<T>) -> f64 {
    scale.color.to_f64() * out.color_se
        + scale.depth.to_f64() * out.depth_se
        + scale.sdf.to_f64() * out.sdf_mean
        + scale.free_space.to_f64() * out.fs_mean
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    struct Case {
        t: Vec<f64>,
        sdf: Vec<f64>,
        rgb: Vec<[f64; 3]>,
        inside: Vec<bool>,
        target: RayTarget<f64>,
    }

    /// A ray hitting a surface at `surf` with an imperfect SDF (slope 0.9/tr, a wobble), a second
    /// surface behind (so the cut matters), and a few samples outside the box.
    fn case(depth: Option<f64>, surf: f64) -> Case {
        let m = 40;
        let t: Vec<f64> = (0..m).map(|i| 0.5 + i as f64 * 0.031 + 0.004 * ((i * 7) % 5) as f64).collect();
        let sdf = t
            .iter()
            .map(|&t| {
                let front = 0.9 * (surf - t) / 0.1 + 0.05 * (13.0 * t).sin();
                let back = (t - (surf + 0.45)) / 0.1; // re-enters free space behind a thin wall
                if t < surf + 0.25 { front } else { back.clamp(-3.0, 3.0) }
            })
            .collect();
        let rgb = t.iter().map(|&t| [0.2 + 0.3 * t.sin().abs(), 0.5 + 0.1 * t.cos(), 0.9 - 0.2 * t / 2.0]).collect();
        let inside = (0..m).map(|i| i != 3 && i != 30).collect();
        Case { t, sdf, rgb, inside, target: RayTarget { rgb: [0.3, 0.55, 0.7], depth_m: depth } }
    }

    fn scale() -> LossScale<f64> {
        LossScale { color: 5.0 / 7.0, depth: 1.0 / 5.0, sdf: 10_000.0 / 5.0, free_space: 10.0 / 5.0 }
    }

    fn eval(p: &CompositeParams<f64>, c: &Case, sdf: &[f64], rgb: &[[f64; 3]], kept: Option<&[bool]>) -> f64 {
        let s = RaySamples { t: &c.t, sdf, rgb, inside: &c.inside, colour_kept: kept };
        let out = composite_ray(p, &s, &c.target, &scale(), &mut RayWork::new(0), None);
        ray_loss(&out, &scale())
    }

    /// A colour mask with gaps in and around the surface band (sample 30 is outside the box).
    fn some_kept(m: usize) -> Vec<bool> {
        (0..m).map(|i| i % 3 != 1 && i != 21).collect()
    }

    fn check_fd(beta: f64, depth: Option<f64>, kept: Option<&[bool]>) {
        let cfg = RenderConfig { beta_m: beta, ..RenderConfig::default() };
        let p = CompositeParams::<f64>::new(&cfg);
        let c = case(depth, 1.2);
        let m = c.t.len();
        let (mut d_sdf, mut d_rgb) = (vec![0.0; m], vec![[0.0; 3]; m]);
        let s = RaySamples { t: &c.t, sdf: &c.sdf, rgb: &c.rgb, inside: &c.inside, colour_kept: kept };
        let out = composite_ray(&p, &s, &c.target, &scale(), &mut RayWork::new(m), Some((&mut d_sdf, &mut d_rgb)));
        assert!(out.surface_t.is_some());
        let h = 1e-6;
        let mut max_err: f64 = 0.0;
        let mut max_g: f64 = 0.0;
        for i in 0..m {
            let (mut sp, mut sm) = (c.sdf.clone(), c.sdf.clone());
            sp[i] += h;
            sm[i] -= h;
            let fd = (eval(&p, &c, &sp, &c.rgb, kept) - eval(&p, &c, &sm, &c.rgb, kept)) / (2.0 * h);
            max_err = max_err.max((fd - d_sdf[i]).abs());
            max_g = max_g.max(fd.abs());
            for ch in 0..3 {
                let (mut cp, mut cm) = (c.rgb.clone(), c.rgb.clone());
                cp[i][ch] += h;
                cm[i][ch] -= h;
                let fd = (eval(&p, &c, &c.sdf, &cp, kept) - eval(&p, &c, &c.sdf, &cm, kept)) / (2.0 * h);
                max_err = max_err.max((fd - d_rgb[i][ch]).abs());
                max_g = max_g.max(fd.abs());
            }
        }
        assert!(max_g > 1e-3, "test must exercise non-trivial gradients: beta {beta} depth {depth:?} {max_g}");
        assert!(max_err < 1e-6 * max_g.max(1.0), "beta {beta}: max err {max_err}, max grad {max_g}");
        // Excluded samples get nothing, and neither does the colour of a sample left out.
        assert_eq!(d_sdf[3], 0.0);
        assert_eq!(d_rgb[30], [0.0; 3]);
        if let Some(k) = kept {
            assert!((0..m).filter(|&i| !k[i]).all(|i| d_rgb[i] == [0.0; 3]));
        }
    }

    #[test]
    fn backward_matches_finite_differences() {
        let kept = some_kept(case(None, 1.2).t.len());
        for beta in [0.1, 0.01] {
            for k in [None, Some(&kept[..])] {
                check_fd(beta, Some(1.23), k);
                check_fd(beta, None, k);
            }
        }
    }

    /// With colour normalised over the kept samples, a ray of one colour renders that colour whatever
    /// is left out, while the depth, which keeps every weight, does not change at all.
    #[test]
    fn a_one_colour_ray_renders_its_colour_under_any_mask() {
        let p = CompositeParams::<f64>::new(&RenderConfig::default());
        let c = case(Some(1.23), 1.2);
        let m = c.t.len();
        let grey = vec![[0.25, 0.5, 0.75]; m];
        let full = RaySamples { t: &c.t, sdf: &c.sdf, rgb: &grey, inside: &c.inside, colour_kept: None };
        let want = composite_ray(&p, &full, &c.target, &scale(), &mut RayWork::new(m), None);
        for seed in 0..20usize {
            let kept: Vec<bool> = (0..m).map(|i| (i * 7 + seed * 3) % 5 != 0 || i == 23).collect();
            let s = RaySamples { colour_kept: Some(&kept), ..full };
            let got = composite_ray(&p, &s, &c.target, &scale(), &mut RayWork::new(m), None);
            assert_eq!(got.depth_m, want.depth_m);
            // Exact up to the normalisation guard: C = c·W_kept/(W_kept + 1e-8).
            assert!(got.weight_sum > 0.1);
            for (got_ch, want_ch) in got.rgb.iter().zip(grey[0]) {
                assert!((got_ch - want_ch).abs() < 1e-7, "{seed}: {:?}", got.rgb);
            }
        }
    }

    #[test]
    fn weights_cut_and_render_by_hand() {
        // Crossing between t = 1 (s = 1) and t = 1.1 (s = −1) at t = 1.05; tr = 0.1, so samples
        // past 1.15 are cut. Both kept samples have w̃ = σ(10)σ(−10) (β = tr²).
        let cfg = RenderConfig::default();
        let p = CompositeParams::<f64>::new(&cfg);
        let t = [1.0, 1.1, 3.0];
        let sdf = [1.0, -1.0, 0.0];
        let rgb = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
        let inside = [true; 3];
        let s = RaySamples { t: &t, sdf: &sdf, rgb: &rgb, inside: &inside, colour_kept: None };
        let target = RayTarget { rgb: [0.0; 3], depth_m: None };
        let out = composite_ray(&p, &s, &target, &scale(), &mut RayWork::new(3), None);
        assert!((out.surface_t.unwrap() - 1.05).abs() < 1e-15);
        // Sample 2 is at sdf 0 (the largest raw weight, 0.25) but beyond the cut: excluded.
        let w = 10f64.exp() / (1.0 + 10f64.exp()).powi(2);
        assert!((out.weight_sum - 2.0 * w).abs() < 1e-15);
        let norm = 2.0 * w + WEIGHT_EPS;
        assert!((out.depth_m - w * 2.1 / norm).abs() < 1e-12);
        assert!((out.rgb[0] - w / norm).abs() < 1e-12 && (out.rgb[1] - w / norm).abs() < 1e-12);
        assert_eq!(out.rgb[2], 0.0);
        // Without the cut the third sample dominates.
        let p_nocut = CompositeParams { cut: false, ..p };
        let out = composite_ray(&p_nocut, &s, &target, &scale(), &mut RayWork::new(3), None);
        assert!(out.rgb[2] > 0.99);
    }

    #[test]
    fn losses_by_hand() {
        // tr = 0.1, D_gt = 1: t = 0.5 is free space (ahead 0.5 > tr), t = 0.95 and 1.05 are in
        // the band, t = 1.5 is behind (no SDF term).
        let cfg = RenderConfig::default();
        let p = CompositeParams::<f64>::new(&cfg);
        let t = [0.5, 0.95, 1.05, 1.5];
        let sdf = [0.8, 0.3, -0.4, -2.0];
        let rgb = [[0.5; 3]; 4];
        let inside = [true; 4];
        let s = RaySamples { t: &t, sdf: &sdf, rgb: &rgb, inside: &inside, colour_kept: None };
        let target = RayTarget { rgb: [0.25, 0.5, 0.75], depth_m: Some(1.0) };
        let out = composite_ray(&p, &s, &target, &scale(), &mut RayWork::new(4), None);
        let fs = ((0.8f64 - 1.0) * 0.1).powi(2);
        let band = ((0.03f64 - 0.05).powi(2) + (-0.04f64 + 0.05).powi(2)) / 2.0;
        assert!((out.fs_mean - fs).abs() < 1e-15, "{} vs {fs}", out.fs_mean);
        assert!((out.sdf_mean - band).abs() < 1e-15, "{} vs {band}", out.sdf_mean);
        // All colours are 0.5, so C = 0.5 whatever the weights.
        assert!((out.color_se - (0.0625 + 0.0 + 0.0625) / 3.0).abs() < 1e-12);
        assert!((out.depth_se - (out.depth_m - 1.0).powi(2)).abs() < 1e-15);
    }

    #[test]
    fn bell_is_stable_and_symmetric() {
        for x in [-800.0f32, -30.0, -1.0, 0.0, 1.0, 30.0, 800.0] {
            let (w, dw) = bell(x);
            assert!(w.is_finite() && dw.is_finite() && w >= 0.0);
            assert_eq!(w, bell(-x).0);
        }
        assert_eq!(bell(0.0f64).0, 0.25);
    }

    #[test]
    fn all_samples_outside_render_zero_without_nan() {
        let cfg = RenderConfig::default();
        let p = CompositeParams::<f32>::new(&cfg);
        let t = [1.0f32, 2.0];
        let s = RaySamples { t: &t, sdf: &[0.0, 0.0], rgb: &[[1.0; 3]; 2], inside: &[false, false], colour_kept: None };
        let target = RayTarget { rgb: [0.5; 3], depth_m: Some(1.5) };
        let sc = LossScale { color: 1.0, depth: 1.0, sdf: 1.0, free_space: 1.0 };
        let (mut ds, mut dc) = ([1.0f32; 2], [[1.0f32; 3]; 2]);
        let out = composite_ray(&p, &s, &target, &sc, &mut RayWork::new(2), Some((&mut ds, &mut dc)));
        assert_eq!(out.rgb, [0.0; 3]);
        assert_eq!(out.depth_m, 0.0);
        assert_eq!((out.sdf_mean, out.fs_mean), (0.0, 0.0));
        assert_eq!(ds, [0.0; 2]);
        assert_eq!(dc, [[0.0; 3]; 2]);
    }
}
