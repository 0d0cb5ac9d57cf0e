//! Depth-guided ray sampling (paper §4 "Depth-guided sampling", docs/model.md §Sampling and rendering):
//! ⌈2M/3⌉ stratified samples in [D − 1.2·tr, D + 1.2·tr], the rest stratified in [near, far], merged by t.
//! Rays without valid depth take all M samples in [near, far]. t is depth along camera z (dirs have z = 1).

use crate::{Real, RenderConfig};
use s3slam_math::Rng;

/// Sampling bounds converted to the kernel's scalar type.
#[derive(Clone, Copy, Debug)]
pub struct SamplingParams<T> {
    /// Start of the uniform range (m).
    pub near: T,
    /// End of the uniform range (m).
    pub far: T,
    /// Half-width of the depth-guided band (m), 1.2·tr by default.
    pub band_half: T,
    /// M.
    pub samples: usize,
    /// ⌈2M/3⌉.
    pub band_samples: usize,
    /// End the uniform range of valid-depth rays at the band's far edge (when nearer than `far`).
    pub clip_uniform_to_depth: bool,
}

impl<T: Real> SamplingParams<T> {
    /// From a validated config.
    pub fn new(cfg: &RenderConfig) -> Self {
        Self {
            near: T::from_f64(cfg.near_m),
            far: T::from_f64(cfg.far_m),
            band_half: T::from_f64(cfg.band_half_width_tr * cfg.trunc_m),
            samples: cfg.samples_per_ray,
            band_samples: cfg.band_samples(),
            clip_uniform_to_depth: cfg.clip_uniform_to_depth,
        }
    }
}

/// Fills `out` with stratified samples of [lo, hi]: bin k gets `lo + (k + u)·(hi − lo)/n`, with
/// u uniform in [0, 1) from `jitter`, or u = ½ (bin centres) without it. The result is sorted.
pub fn stratified<T: Real>(lo: T, hi: T, out: &mut [T], mut jitter: Option<&mut Rng>) {
    let n = out.len();
    if n == 0 {
        return;
    }
    let width = (hi - lo) / T::from_f64(n as f64);
    for (k, t) in out.iter_mut().enumerate() {
        let u = match jitter.as_deref_mut() {
            Some(rng) => rng.next_f64(),
            None => 0.5,
        };
        *t = lo + T::from_f64(k as f64 + u) * width;
    }
}

/// Merges two sorted slices into `out` (stable: ties keep `a` first).
fn merge_sorted<T: Real>(a: &[T], b: &[T], out: &mut [T]) {
    let (mut i, mut j) = (0, 0);
    for o in out.iter_mut() {
        if j >= b.len() || (i < a.len() && a[i] <= b[j]) {
            *o = a[i];
            i += 1;
        } else {
            *o = b[j];
            j += 1;
        }
    }
}

/// Samples one ray into `out` (length M), sorted by t. `depth_m` is `Some` only for a valid depth.
/// `tmp` is scratch of length ≥ M. The band never starts before `near` (no samples behind the camera).
pub fn sample_ray<T: Real>(p: &SamplingParams<T>, depth_m: Option<T>, rng: &mut Rng, tmp: &mut [T], out: &mut [T]) {
    let m = p.samples;
    let out = &mut out[..m];
    match depth_m {
        None => stratified(p.near, p.far, out, Some(rng)),
        Some(d) => {
            let nb = p.band_samples;
            let (band, uni) = tmp[..m].split_at_mut(nb);
            let lo = if d - p.band_half > p.near { d - p.band_half } else { p.near };
            let hi = if d + p.band_half > lo { d + p.band_half } else { lo };
            stratified(lo, hi, band, Some(&mut *rng));
            let uni_far = if p.clip_uniform_to_depth && hi < p.far { hi } else { p.far };
            stratified(p.near, uni_far, uni, Some(rng));
            merge_sorted(uni, band, out);
        }
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    fn params(m: usize) -> SamplingParams<f64> {
        // Unclipped: these tests check the paper's split over [near, far]; clipping has its own test.
        let cfg = RenderConfig {
            samples_per_ray: m,
            near_m: 0.1,
            far_m: 6.0,
            clip_uniform_to_depth: false,
            ..RenderConfig::default()
        };
        SamplingParams::new(&cfg)
    }

    #[test]
    fn depth_guided_split_and_sorted() {
        let p = params(64);
        let mut rng = Rng::new(3);
        let (mut tmp, mut out) = (vec![0.0; 64], vec![0.0; 64]);
        let d = 2.5;
        sample_ray(&p, Some(d), &mut rng, &mut tmp, &mut out);
        assert!(out.windows(2).all(|w| w[0] <= w[1]), "not sorted: {out:?}");
        // 43 band samples in [D − 0.12, D + 0.12]; the 21 uniform ones are one per 6/21 m bin,
        // so at most one of them can fall into the 0.24 m band.
        let in_band = out.iter().filter(|&&t| (t - d).abs() <= 0.12).count();
        assert!((43..=44).contains(&in_band), "{in_band}");
        assert!(out.iter().all(|&t| (0.1..6.0).contains(&t) || (t - d).abs() <= 0.12));
        // Each stratum of the band holds exactly one band sample.
        let w = 0.24 / 43.0;
        let mut counts = [0usize; 43];
        for &t in tmp[..43].iter() {
            counts[(((t - (d - 0.12)) / w).floor() as usize).min(42)] += 1;
        }
        assert!(counts.iter().all(|&c| c == 1));
    }

    #[test]
    fn invalid_depth_is_uniform_over_near_far() {
        let p = params(32);
        let mut rng = Rng::new(9);
        let (mut tmp, mut out) = (vec![0.0; 32], vec![0.0; 32]);
        sample_ray(&p, None, &mut rng, &mut tmp, &mut out);
        let w = (6.0 - 0.1) / 32.0;
        for (k, &t) in out.iter().enumerate() {
            assert!(t >= 0.1 + k as f64 * w && t < 0.1 + (k + 1) as f64 * w);
        }
    }

    #[test]
    fn clipped_uniform_samples_stay_in_front_of_the_band_end() {
        let cfg = RenderConfig {
            samples_per_ray: 30,
            near_m: 0.1,
            far_m: 6.0,
            clip_uniform_to_depth: true,
            ..RenderConfig::default()
        };
        let p = SamplingParams::<f64>::new(&cfg);
        let mut rng = Rng::new(4);
        let (mut tmp, mut out) = (vec![0.0; 30], vec![0.0; 30]);
        let d = 2.0;
        sample_ray(&p, Some(d), &mut rng, &mut tmp, &mut out);
        assert!(out.iter().all(|&t| (0.1..=d + 0.12).contains(&t)), "{out:?}");
        // The 10 uniform samples are stratified over [0.1, 2.12]: one per bin of 0.202 m.
        let w = (d + 0.12 - 0.1) / 10.0;
        for (k, &t) in tmp[20..30].iter().enumerate() {
            assert!(t >= 0.1 + k as f64 * w && t < 0.1 + (k + 1) as f64 * w);
        }
        // A ray without depth still spans [near, far].
        sample_ray(&p, None, &mut rng, &mut tmp, &mut out);
        assert!(out[29] > 5.0);
    }

    #[test]
    fn band_is_clamped_at_near() {
        let p = params(9);
        let mut rng = Rng::new(1);
        let (mut tmp, mut out) = (vec![0.0; 9], vec![0.0; 9]);
        sample_ray(&p, Some(0.05), &mut rng, &mut tmp, &mut out);
        assert!(out.iter().all(|&t| t >= 0.1), "{out:?}");
    }

    #[test]
    fn same_stream_same_samples() {
        let p = params(64);
        let (mut tmp, mut a, mut b) = (vec![0.0; 64], vec![0.0; 64], vec![0.0; 64]);
        sample_ray(&p, Some(1.0), &mut Rng::new(5).fork(2), &mut tmp, &mut a);
        sample_ray(&p, Some(1.0), &mut Rng::new(5).fork(2), &mut tmp, &mut b);
        assert_eq!(a, b);
        sample_ray(&p, Some(1.0), &mut Rng::new(5).fork(3), &mut tmp, &mut b);
        assert_ne!(a, b);
    }

    #[test]
    fn centres_without_jitter() {
        let mut out = [0.0f64; 4];
        stratified(0.0, 1.0, &mut out, None);
        assert_eq!(out, [0.125, 0.375, 0.625, 0.875]);
    }
}
