//! Ray selection for tracking and mapping (paper §5.1, §5.3; docs/model.md §Tracking, §Mapping): random
//! pixels of the current frame (tracking excludes a border), and the hierarchical sampler of HBA — a global
//! share uniform over all keyframes' stored rays, and a local share over the window (the newest keyframes
//! plus the current frame) split by share_k = (1 − ρ)·ℓ_k/Σℓ + ρ/|W|. With `hba = false` the rays are
//! uniform over keyframes instead (the paper's ablation). All draws come from the seeded RNG.

use crate::keyframe::{KeyframeStore, StoredRay};
use s3slam_io::Frame;
use s3slam_math::{PinholeCamera, Rng};
use s3slam_render::RayBatch;

/// Appends the stored keyframe ray `r` tagged with pose index `pose_index`.
fn push_stored(out: &mut RayBatch, camera: &PinholeCamera, pose_index: u32, r: &StoredRay) {
    out.push_pixel(camera, r.col as u32, r.row as u32, r.rgb, r.depth_m, pose_index);
}

/// Appends `n` pixels of `frame` drawn uniformly (with replacement) from the image minus `border_px`
/// on every side (the whole image if the border leaves nothing), as rays of `camera` (the frame's
/// camera) tagged with `pose_index`.
pub fn sample_frame_pixels(
    frame: &Frame,
    camera: &PinholeCamera,
    border_px: u32,
    n: usize,
    pose_index: u32,
    rng: &mut Rng,
    out: &mut RayBatch,
) {
    let (w, h) = (frame.width, frame.height);
    let (b_x, b_y) = if 2 * border_px < w && 2 * border_px < h { (border_px, border_px) } else { (0, 0) };
    let (span_x, span_y) = ((w - 2 * b_x) as usize, (h - 2 * b_y) as usize);
    for _ in 0..n {
        let col = b_x + rng.below(span_x) as u32;
        let row = b_y + rng.below(span_y) as u32;
        let p = (row * w + col) as usize;
        out.push_pixel(camera, col, row, frame.rgb[p], frame.depth_m[p], pose_index);
    }
}

/// Splits `n` items by `shares` (non-negative, summing to about 1) with the largest-remainder rule,
/// so the counts sum to exactly `n`; ties go to the lower index. Writes into `counts`.
pub fn allocate_counts(n: usize, shares: &[f64], counts: &mut Vec<usize>, remainders: &mut Vec<(f64, usize)>) {
    counts.clear();
    remainders.clear();
    let total: f64 = shares.iter().sum();
    if shares.is_empty() {
        return;
    }
    let norm = if total > 0.0 && total.is_finite() { total } else { 0.0 };
    let mut assigned = 0usize;
    for (i, &s) in shares.iter().enumerate() {
        let exact = if norm > 0.0 { n as f64 * s / norm } else { n as f64 / shares.len() as f64 };
        let base = exact.floor() as usize;
        counts.push(base);
        assigned += base;
        remainders.push((exact - base as f64, i));
    }
    // Stable sort by decreasing remainder keeps ties in index order.
    remainders.sort_by(|a, b| b.0.total_cmp(&a.0));
    for &(_, i) in remainders.iter().take(n.saturating_sub(assigned)) {
        counts[i] += 1;
    }
}

/// Window shares share_k = (1 − ρ)·ℓ_k/Σℓ + ρ/|W| (paper §5.3; docs/model.md §Mapping). Non-finite or
/// negative losses count as 0; if every loss is 0 the shares are uniform.
pub fn window_shares(losses: &[f64], rho: f64, shares: &mut Vec<f64>) {
    shares.clear();
    if losses.is_empty() {
        return;
    }
    let clean = |l: f64| if l.is_finite() && l > 0.0 { l } else { 0.0 };
    let sum: f64 = losses.iter().map(|&l| clean(l)).sum();
    let floor = rho / losses.len() as f64;
    for &l in losses {
        let weighted = if sum > 0.0 { clean(l) / sum } else { 1.0 / losses.len() as f64 };
        shares.push((1.0 - rho) * weighted + floor);
    }
}

/// How a mapping batch is drawn.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct MappingPlan {
    /// Rays per iteration.
    pub n_rays: usize,
    /// Fraction drawn uniformly over all stored keyframe rays (HBA only).
    pub global_fraction: f64,
    /// ρ floor of the window shares.
    pub rho: f64,
    /// Hierarchical (true) or uniform keyframe sampling (false).
    pub hba: bool,
}

/// Draws mapping batches; owns its scratch so that each iteration allocates nothing.
#[derive(Clone, Debug, Default)]
pub struct MappingSampler {
    losses: Vec<f64>,
    shares: Vec<f64>,
    counts: Vec<usize>,
    remainders: Vec<(f64, usize)>,
    /// Rays of the last batch per window member (window keyframes in order, then the current frame).
    last_counts: Vec<usize>,
}

impl MappingSampler {
    /// A sampler with empty scratch.
    pub fn new() -> Self {
        Self::default()
    }

    /// Rays per window member in the last HBA batch (window keyframes oldest first, then current).
    pub fn last_counts(&self) -> &[usize] {
        &self.last_counts
    }

    /// Fills `out` with one mapping batch of rays of `camera` (every frame's camera). `window` lists
    /// the window keyframes (indices into `store`); `current` is the current frame with its loss
    /// (its rays come from the full image and carry pose index `current_index`); keyframe rays
    /// carry their keyframe index as pose index. The global rays come from keyframes `global_from`
    /// on, the active submap's (docs/model.md §Submaps; 0 with one submap).
    #[allow(clippy::too_many_arguments)]
    pub fn sample(
        &mut self,
        plan: &MappingPlan,
        camera: &PinholeCamera,
        store: &KeyframeStore,
        global_from: usize,
        window: &[usize],
        current: Option<(&Frame, f64)>,
        current_index: u32,
        rng: &mut Rng,
        out: &mut RayBatch,
    ) {
        out.clear();
        let kfs = store.keyframes();
        if plan.hba {
            let first_ray = store.rays_before(global_from);
            let n_pool = store.total_rays() - first_ray;
            let n_global = if n_pool > 0 { (plan.global_fraction * plan.n_rays as f64).round() as usize } else { 0 };
            for _ in 0..n_global {
                let (k, i) = store.locate(first_ray + rng.below(n_pool));
                push_stored(out, camera, k as u32, &kfs[k].rays[i]);
            }
            self.losses.clear();
            self.losses.extend(window.iter().map(|&k| kfs[k].loss_ema));
            if let Some((_, loss)) = current {
                self.losses.push(loss);
            }
            window_shares(&self.losses, plan.rho, &mut self.shares);
        } else {
            // Ablation: every keyframe and the current frame weigh the same.
            self.shares.clear();
            self.shares.extend(std::iter::repeat_n(1.0, window.len() + usize::from(current.is_some())));
        }
        let n_local = plan.n_rays - out.len();
        allocate_counts(n_local, &self.shares, &mut self.counts, &mut self.remainders);
        for (&k, &count) in window.iter().zip(&self.counts) {
            let rays = &kfs[k].rays;
            if rays.is_empty() {
                continue;
            }
            for _ in 0..count {
                push_stored(out, camera, k as u32, &rays[rng.below(rays.len())]);
            }
        }
        if let (Some((frame, _)), Some(&count)) = (current, self.counts.get(window.len())) {
            sample_frame_pixels(frame, camera, 0, count, current_index, rng, out);
        }
        self.last_counts.clone_from(&self.counts);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use s3slam_math::Se3;

    #[test]
    fn shares_by_hand() {
        // ℓ = [1, 3], ρ = 0.1, |W| = 2: 0.9·0.25 + 0.05 = 0.275 and 0.9·0.75 + 0.05 = 0.725.
        let mut s = Vec::new();
        window_shares(&[1.0, 3.0], 0.1, &mut s);
        assert!((s[0] - 0.275).abs() < 1e-15 && (s[1] - 0.725).abs() < 1e-15, "{s:?}");
        // 1843 local rays (2048 − 205 global): 506.825 and 1336.175 → floors 506 + 1336, the spare
        // ray goes to the larger remainder (0.825).
        let (mut c, mut r) = (Vec::new(), Vec::new());
        allocate_counts(1843, &s, &mut c, &mut r);
        assert_eq!(c, vec![507, 1336]);
    }

    #[test]
    fn rho_floor_holds_for_zero_loss_members() {
        let mut s = Vec::new();
        window_shares(&[0.0, 0.0, 100.0, f64::NAN], 0.1, &mut s);
        assert!((s.iter().sum::<f64>() - 1.0).abs() < 1e-12);
        for &x in &s[..2] {
            assert!((x - 0.025).abs() < 1e-15, "{s:?}");
        }
        assert!((s[2] - (0.9 + 0.025)).abs() < 1e-15);
        assert_eq!(s[3], 0.025);
        // All-zero losses: uniform.
        window_shares(&[0.0, 0.0], 0.1, &mut s);
        assert_eq!(s, vec![0.5, 0.5]);
    }

    #[test]
    fn counts_sum_exactly() {
        let (mut c, mut r) = (Vec::new(), Vec::new());
        allocate_counts(10, &[1.0 / 3.0; 3], &mut c, &mut r);
        assert_eq!(c, vec![4, 3, 3]);
        allocate_counts(7, &[0.0, 0.0], &mut c, &mut r);
        assert_eq!(c.iter().sum::<usize>(), 7);
    }

    fn frame(index: usize, w: u32, h: u32) -> Frame {
        let n = (w * h) as usize;
        Frame {
            index,
            timestamp: 0.0,
            width: w,
            height: h,
            rgb: (0..n).map(|i| [(i % 256) as u8, index as u8, 0]).collect(),
            depth_m: vec![1.5; n],
            world_from_cam_gt: None,
        }
    }

    /// fx = fy = 1, c = 0: a ray's direction is (col, row, 1), so tests read the pixel back exactly.
    fn pixel_camera(w: u32, h: u32) -> PinholeCamera {
        PinholeCamera { width: w, height: h, fx: 1.0, fy: 1.0, cx: 0.0, cy: 0.0 }
    }

    #[test]
    fn tracking_pixels_avoid_the_border() {
        let f = frame(0, 60, 50);
        let mut out = RayBatch::default();
        sample_frame_pixels(&f, &pixel_camera(60, 50), 20, 500, 3, &mut Rng::new(1), &mut out);
        assert_eq!(out.len(), 500);
        for (d, &s) in out.dir_cam.iter().zip(&out.pose_index) {
            assert!((20.0..40.0).contains(&d[0]) && (20.0..30.0).contains(&d[1]), "{d:?}");
            assert_eq!(s, 3);
        }
    }

    #[test]
    fn ray_directions_are_the_cameras_rounded_once_to_f32() {
        let cam = PinholeCamera { width: 64, height: 48, fx: 57.3, fy: 55.1, cx: 31.7, cy: 23.2 };
        let f = frame(0, 64, 48);
        let mut out = RayBatch::default();
        sample_frame_pixels(&f, &cam, 0, 300, 0, &mut Rng::new(4), &mut out);
        for (i, d) in out.dir_cam.iter().enumerate() {
            // Recover the pixel, then compare bit for bit with (u − cx)/fx in f64 rounded to f32.
            let (col, row) = ((d[0] as f64 * cam.fx + cam.cx).round(), (d[1] as f64 * cam.fy + cam.cy).round());
            let expected = [((col - cam.cx) / cam.fx) as f32, ((row - cam.cy) / cam.fy) as f32, 1.0];
            assert_eq!(d.map(f32::to_bits), expected.map(f32::to_bits), "ray {i}");
            let p = (row as u32 * 64 + col as u32) as usize;
            assert_eq!(out.rgb[i][0], f.rgb[p][0] as f32 * (1.0 / 255.0));
        }
    }

    #[test]
    fn global_rays_come_from_the_active_submap() {
        let mut store = KeyframeStore::new();
        let mut rng = Rng::new(6);
        for i in 0..6 {
            store.add(&frame(i, 40, 30), Se3::identity(), 1.0, crate::RayBudget::fraction(0.1), &mut rng).unwrap();
        }
        assert_eq!(store.rays_before(0), 0);
        assert_eq!(store.rays_before(6), store.total_rays());
        assert_eq!(store.rays_before(99), store.total_rays());
        let plan = MappingPlan { n_rays: 400, global_fraction: 0.5, rho: 0.1, hba: true };
        let mut out = RayBatch::default();
        MappingSampler::new().sample(&plan, &pixel_camera(40, 30), &store, 3, &[5], None, 6, &mut rng, &mut out);
        let global = &out.pose_index[..200];
        assert!(global.iter().all(|&k| (3..6).contains(&k)), "{global:?}");
        // All three of the submap's keyframes are drawn from, not only the newest.
        for k in 3..6 {
            assert!(global.contains(&k), "keyframe {k} never drawn");
        }
    }

    #[test]
    fn hierarchical_batch_follows_the_plan() {
        let mut store = KeyframeStore::new();
        let mut rng = Rng::new(5);
        for i in 0..4 {
            store
                .add(&frame(i, 40, 30), Se3::identity(), 1.0 + i as f64, crate::RayBudget::fraction(0.1), &mut rng)
                .unwrap();
        }
        let cur = frame(9, 40, 30);
        let plan = MappingPlan { n_rays: 200, global_fraction: 0.1, rho: 0.1, hba: true };
        let mut sampler = MappingSampler::new();
        let mut out = RayBatch::default();
        let window = [2usize, 3];
        sampler.sample(&plan, &pixel_camera(40, 30), &store, 0, &window, Some((&cur, 6.0)), 4, &mut rng, &mut out);
        assert_eq!(out.len(), 200);
        // ℓ = [3, 4, 6]: shares 0.9·ℓ/13 + 0.1/3 → 0.24103, 0.31026, 0.44872 of 180 local rays
        // = 43.38, 55.85, 80.77: floors 43 + 55 + 80, the two spare rays to remainders .85 and .77.
        assert_eq!(sampler.last_counts(), &[43, 56, 81]);
        let from = |slot: u32| out.pose_index[20..].iter().filter(|&&s| s == slot).count();
        assert_eq!((from(2), from(3), from(4)), (43, 56, 81));
        assert!(out.pose_index[..20].iter().all(|&s| s < 4), "global rays come from keyframes");
        // Keyframe rays carry the keyframe's pixels (green channel = frame index).
        for i in 20..200 {
            let g = (out.rgb[i][1] * 255.0).round() as u32;
            let expected = if out.pose_index[i] == 4 { 9 } else { out.pose_index[i] };
            assert_eq!(g, expected);
        }
        // Deterministic for a seed.
        let mut again = RayBatch::default();
        let mut rng2 = Rng::new(5);
        let mut store2 = KeyframeStore::new();
        for i in 0..4 {
            store2
                .add(&frame(i, 40, 30), Se3::identity(), 1.0 + i as f64, crate::RayBudget::fraction(0.1), &mut rng2)
                .unwrap();
        }
        MappingSampler::new().sample(
            &plan,
            &pixel_camera(40, 30),
            &store2,
            0,
            &window,
            Some((&cur, 6.0)),
            4,
            &mut rng2,
            &mut again,
        );
        assert_eq!(again, out);
    }

    #[test]
    fn uniform_ablation_splits_evenly() {
        let mut store = KeyframeStore::new();
        let mut rng = Rng::new(6);
        for i in 0..3 {
            store
                .add(&frame(i, 40, 30), Se3::identity(), 10.0 * i as f64, crate::RayBudget::fraction(0.1), &mut rng)
                .unwrap();
        }
        let cur = frame(7, 40, 30);
        let plan = MappingPlan { n_rays: 100, global_fraction: 0.1, rho: 0.1, hba: false };
        let mut sampler = MappingSampler::new();
        let mut out = RayBatch::default();
        sampler.sample(&plan, &pixel_camera(40, 30), &store, 0, &[0, 1, 2], Some((&cur, 99.0)), 3, &mut rng, &mut out);
        assert_eq!(sampler.last_counts(), &[25, 25, 25, 25]);
        assert_eq!(out.len(), 100);
    }
}
