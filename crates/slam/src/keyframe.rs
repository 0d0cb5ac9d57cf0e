//! Keyframe selection by reprojection overlap and the keyframe store (paper §5.2, docs/model.md §Keyframes):
//! u_ref = K·T_ref⁻¹·T_cur·K⁻¹·u_cur on a grid subsample of the current frame's valid pixels; a frame
//! whose in-image, in-front fraction is below the threshold becomes a keyframe, and stores its pose,
//! its best tracking loss, a running loss ℓ_k and a seeded random fraction of its pixels as rays.
//! A second rule (not in the paper) catches views that swing out and back between keyframes: [`KeyframeSelector`].

use crate::SlamError;
use s3slam_io::Frame;
use s3slam_io::frame::is_valid_depth;
use s3slam_math::{PinholeCamera, Rng, Se3, Vec3};
use serde::{Deserialize, Serialize};

/// Fraction of the valid pixels on a `stride_px` grid of the current frame that, back-projected with
/// `world_from_cur` and projected into the reference camera `world_from_ref`, land inside the image
/// in front of the camera. `None` when the subsample holds no valid depth.
pub fn reprojection_overlap(
    cam: &PinholeCamera,
    depth_m: &[f32],
    world_from_cur: &Se3,
    world_from_ref: &Se3,
    stride_px: u32,
    depth_max_m: f32,
) -> Option<f64> {
    let ref_from_cur = world_from_ref.inverse() * *world_from_cur;
    grid_fraction(cam, depth_m, stride_px, depth_max_m, |p_cur| lands_inside(cam, &ref_from_cur, p_cur))
}

/// Fraction of the same grid subsample that lands inside none of the cameras `world_from_refs`
/// (the keyframes): the share of the current view that no keyframe covers. Test the newest keyframe
/// first: most points land in it, and a point stops at the first camera that sees it.
/// `None` when the subsample holds no valid depth.
pub fn unseen_fraction<'a>(
    cam: &PinholeCamera,
    depth_m: &[f32],
    world_from_cur: &Se3,
    world_from_refs: impl IntoIterator<Item = &'a Se3>,
    stride_px: u32,
    depth_max_m: f32,
) -> Option<f64> {
    let refs_from_cur: Vec<Se3> = world_from_refs.into_iter().map(|r| r.inverse() * *world_from_cur).collect();
    grid_fraction(cam, depth_m, stride_px, depth_max_m, |p_cur| {
        !refs_from_cur.iter().any(|ref_from_cur| lands_inside(cam, ref_from_cur, p_cur))
    })
}

/// Does the current-frame point `p_cur` project inside the image, in front of the camera, once moved
/// into the reference frame?
fn lands_inside(cam: &PinholeCamera, ref_from_cur: &Se3, p_cur: &Vec3) -> bool {
    let p_ref = ref_from_cur.transform_point(p_cur);
    cam.project(&p_ref).is_some_and(|(u, v)| cam.contains(u, v))
}

/// Fraction of the valid-depth pixels of a `stride_px` grid (centred in the image) whose
/// back-projected point passes `test`; `None` when the grid holds no valid depth.
fn grid_fraction(
    cam: &PinholeCamera,
    depth_m: &[f32],
    stride_px: u32,
    depth_max_m: f32,
    mut test: impl FnMut(&Vec3) -> bool,
) -> Option<f64> {
    let stride = stride_px.max(1) as usize;
    let (w, h) = (cam.width as usize, cam.height as usize);
    let (mut valid, mut passed) = (0usize, 0usize);
    // Offset by half a stride so the grid is centred in the image.
    for row in (stride / 2..h).step_by(stride) {
        for col in (stride / 2..w).step_by(stride) {
            let d = depth_m[row * w + col];
            if !is_valid_depth(d, depth_max_m) {
                continue;
            }
            valid += 1;
            if test(&cam.backproject(col as f64, row as f64, d as f64)) {
                passed += 1;
            }
        }
    }
    (valid > 0).then(|| passed as f64 / valid as f64)
}

/// Keyframe selection and storage (paper §5.2, eq. (6); docs/model.md §Keyframes).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct KeyframeConfig {
    /// A frame whose reprojected pixels land inside the last keyframe (in front of it) less often than this
    /// fraction becomes a keyframe.
    pub overlap_threshold: f64,
    /// Grid step of the pixel subsample used for that overlap test.
    pub overlap_stride_px: u32,
    /// Fraction of each keyframe's pixels kept as rays (pixel, colour, depth) for BA, up to `max_rays`;
    /// bounds memory. The paper's 5 %. More helps the floor scene's noisy far walls and hurts noisy
    /// office0 (crates/slam/NOTES.md, "Keyframe rays").
    pub ray_fraction: f64,
    /// At most this many rays per keyframe, whatever the resolution (76 800: every pixel of 320 × 240, a
    /// quarter of 640 × 480; 12 bytes a ray). At 5 % it binds only above 1.5 megapixels.
    pub max_rays: u32,
    /// Turn-back keyframes (not in the paper; docs/model.md §Turn-back keyframes): also make a keyframe
    /// when the camera turns away from surface no keyframe covers, which the overlap rule misses when the
    /// view swings out and back. `false` keeps the paper's rule alone.
    pub turn_back: bool,
    /// The turn-back rule fires once the share of a view that lies outside every keyframe has peaked at this
    /// or more since the last keyframe and fallen to `overlap_threshold` times that peak.
    pub turn_back_min_unseen: f64,
}

impl Default for KeyframeConfig {
    fn default() -> Self {
        Self {
            overlap_threshold: 0.8,
            overlap_stride_px: 8,
            ray_fraction: 0.05,
            max_rays: 76_800,
            turn_back: true,
            turn_back_min_unseen: 0.05,
        }
    }
}

impl KeyframeConfig {
    /// Range checks that serde cannot express.
    pub fn validate(&self) -> Result<(), SlamError> {
        let bad = |key: &str, value: f64, msg: &str| SlamError::InvalidValue {
            key: format!("keyframes.{key}"),
            value: value.to_string(),
            msg: msg.into(),
        };
        if !(0.0..=1.0).contains(&self.overlap_threshold) {
            return Err(bad("overlap_threshold", self.overlap_threshold, "must lie in [0, 1]"));
        }
        // 0 would fire on every frame: a zero unseen share is "fallen from" a zero peak.
        if !(self.turn_back_min_unseen > 0.0 && self.turn_back_min_unseen <= 1.0) {
            return Err(bad("turn_back_min_unseen", self.turn_back_min_unseen, "must lie in (0, 1]"));
        }
        if self.overlap_stride_px == 0 {
            return Err(bad("overlap_stride_px", 0.0, "must be at least 1"));
        }
        if !(self.ray_fraction > 0.0 && self.ray_fraction <= 1.0) {
            return Err(bad("ray_fraction", self.ray_fraction, "must lie in (0, 1]"));
        }
        if self.max_rays == 0 {
            return Err(bad("max_rays", 0.0, "must be at least 1"));
        }
        Ok(())
    }

    /// How many of a keyframe's pixels to store.
    pub fn ray_budget(&self) -> RayBudget {
        RayBudget { fraction: self.ray_fraction, max_rays: self.max_rays as usize }
    }
}

/// How many pixels a keyframe stores: a fraction of them, at most `max_rays`, at least one.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RayBudget {
    /// Fraction of the pixels, in (0, 1].
    pub fraction: f64,
    /// Cap on the count.
    pub max_rays: usize,
}

impl RayBudget {
    /// A fraction of the pixels, uncapped.
    pub fn fraction(fraction: f64) -> Self {
        Self { fraction, max_rays: usize::MAX }
    }

    /// Rays stored for an image of `n_pixels`.
    pub fn rays(&self, n_pixels: usize) -> usize {
        ((self.fraction * n_pixels as f64).round() as usize).min(self.max_rays).clamp(1, n_pixels.max(1))
    }
}

/// Why a frame became a keyframe.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum KeyframeReason {
    /// The first frame: keyframe 0, the gauge of the map.
    First,
    /// Its reprojection overlap with the newest keyframe fell below the threshold (paper §5.2).
    Overlap,
    /// The turn-back rule ([`KeyframeSelector`]; not in the paper).
    TurnBack,
    /// The camera left the current submap's box and a new submap starts at this frame, whose gauge it
    /// is (docs/model.md §Submaps; not in the paper).
    Submap,
}

impl KeyframeReason {
    /// How the run log marks a keyframe made by this rule (empty for the paper's rules).
    pub fn log_note(self) -> &'static str {
        match self {
            Self::First | Self::Overlap => "",
            Self::TurnBack => " (turn-back)",
            Self::Submap => " (new submap)",
        }
    }
}

/// Decides which frames become keyframes (paper §5.2, eq. (6); docs/model.md §Keyframes and
/// §Turn-back keyframes) and owns the
/// state of its rules. Two rules:
/// - **Overlap** (the paper's): a frame whose reprojection overlap with the newest keyframe is below
///   `keyframes.overlap_threshold`.
/// - **Turn-back** (not in the paper; `keyframes.turn_back`): the overlap rule misses a camera that
///   swings out to surface no keyframe covers and comes back before the overlap drops below its
///   threshold; that surface would then be trained only while its frames are current and never
///   meshed (meshing visits keyframe frusta only). So, since the last keyframe, follow the peak of
///   the unseen fraction u (the share of the view that no keyframe covers); once the peak reached
///   `keyframes.turn_back_min_unseen` and u has fallen to `overlap_threshold · peak` (the view is
///   turning away from that surface), the current frame, which still sees most of it, becomes one.
///
/// A new rule is one more field here and one more branch in [`Self::decide`].
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct KeyframeSelector {
    /// Largest unseen fraction since the last keyframe (the turn-back rule's memory).
    pub turn_back_peak: f64,
    /// Keyframes the turn-back rule made so far.
    pub turn_back_keyframes: usize,
}

/// A tracked frame as the keyframe rules see it.
#[derive(Clone, Copy, Debug)]
pub struct Candidate<'a> {
    /// The camera.
    pub cam: &'a PinholeCamera,
    /// The frame's depth, metres.
    pub depth_m: &'a [f32],
    /// Its tracked pose.
    pub world_from_cam: &'a Se3,
    /// Depths at or beyond this are invalid (`render.depth_max_m`).
    pub depth_max_m: f32,
    /// Tracking flagged the frame (loss or pose jump).
    pub flagged: bool,
}

impl KeyframeSelector {
    /// A keyframe was made outside the rules (a new submap's first): the turn-back memory starts
    /// afresh, as after any keyframe.
    pub fn keyframe_made(&mut self) {
        self.turn_back_peak = 0.0;
    }

    /// Whether `frame` becomes a keyframe of `store` under `config`, and by which rule. A flagged
    /// frame (loss or pose jump: outlier depth, a failure) never does, so what it saw does not stay
    /// in the map's replay for good; nor does it feed the turn-back rule, whose unseen share a wrong
    /// pose would inflate.
    pub fn decide(
        &mut self,
        config: &KeyframeConfig,
        frame: &Candidate<'_>,
        store: &KeyframeStore,
    ) -> Option<KeyframeReason> {
        let &Candidate { cam, depth_m, world_from_cam, depth_max_m, flagged } = frame;
        if flagged {
            return None;
        }
        let newest = store.last().map_or(*world_from_cam, |k| k.world_from_cam);
        let stride = config.overlap_stride_px;
        let overlap = reprojection_overlap(cam, depth_m, world_from_cam, &newest, stride, depth_max_m)?;
        let by_overlap = overlap < config.overlap_threshold;
        // The share of the view no keyframe covers, newest keyframe first (most points land in it).
        let unseen = (!by_overlap && config.turn_back)
            .then(|| {
                let keyframes = store.keyframes().iter().rev().map(|k| &k.world_from_cam);
                unseen_fraction(cam, depth_m, world_from_cam, keyframes, stride, depth_max_m)
            })
            .flatten();
        let (min_peak, fall) = (config.turn_back_min_unseen, config.overlap_threshold);
        let reason = if by_overlap {
            Some(KeyframeReason::Overlap)
        } else if unseen.is_some_and(|u| turn_back_observe(&mut self.turn_back_peak, u, min_peak, fall)) {
            Some(KeyframeReason::TurnBack)
        } else {
            None
        };
        if reason.is_some() {
            self.turn_back_peak = 0.0;
        }
        self.turn_back_keyframes += usize::from(reason == Some(KeyframeReason::TurnBack));
        reason
    }
}

/// The turn-back rule on one unseen share `unseen`: raises `peak`, and says whether the peak reached
/// `min_peak` and `unseen` has fallen to `fall · peak`. Non-finite shares are ignored.
fn turn_back_observe(peak: &mut f64, unseen: f64, min_peak: f64, fall: f64) -> bool {
    if !unseen.is_finite() {
        return false;
    }
    *peak = peak.max(unseen);
    *peak >= min_peak && unseen <= fall * *peak
}

/// One stored pixel of a keyframe: where it is and what the sensor saw there.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StoredRay {
    /// Pixel column (u of the pixel centre).
    pub col: u16,
    /// Pixel row (v of the pixel centre).
    pub row: u16,
    /// Observed colour.
    pub rgb: [u8; 3],
    /// Observed depth along z in metres; 0 when invalid (the ray then only gets the colour loss).
    pub depth_m: f32,
}

/// A keyframe: pose, losses and its stored rays.
#[derive(Clone, Debug)]
pub struct Keyframe {
    /// Index of the frame in the input stream.
    pub frame_index: usize,
    /// Timestamp of the frame, seconds.
    pub timestamp: f64,
    /// Current pose estimate (refined by HBA).
    pub world_from_cam: Se3,
    /// Best tracking loss of the frame.
    pub best_loss: f64,
    /// Running per-ray loss ℓ_k in HBA (EMA, started from `best_loss`).
    pub loss_ema: f64,
    /// The stored pixels (a seeded random fraction of the image).
    pub rays: Vec<StoredRay>,
    /// How deep the keyframe saw, per block of pixels: meshing skips space behind it
    /// (docs/model.md §Meshing).
    pub depth_limit: s3slam_mesh::DepthLimit,
    /// Its depth at low resolution, for registering revisits (docs/model.md §Loop closure).
    pub loop_depth: LoopDepth,
}

/// Columns a [`LoopDepth`] aims at: the registration's cost and accuracy were measured at 160 × 120.
pub const LOOP_DEPTH_COLS: u32 = 160;

/// A keyframe's depth point-sampled every `stride` pixels (at the centre of each `stride` block),
/// the view loop closure registers (docs/model.md §Loop closure). Empty (`stride` 0) for keyframes
/// resumed from states written before it existed.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct LoopDepth {
    /// Pixels of the full image per sample, in both directions.
    pub stride: u32,
    /// Samples per row.
    pub cols: u32,
    /// Sample rows.
    pub rows: u32,
    /// Row-major depth along z, metres (0 where the frame had none).
    pub depth_m: Vec<f32>,
}

impl LoopDepth {
    /// Samples `frame`'s depth with the stride that gives about [`LOOP_DEPTH_COLS`] columns.
    pub fn from_frame(frame: &Frame) -> Self {
        let stride = (frame.width / LOOP_DEPTH_COLS).max(1);
        let (cols, rows) = (frame.width / stride, frame.height / stride);
        let (w, half) = (frame.width as usize, (stride / 2) as usize);
        let mut depth_m = Vec::with_capacity(cols as usize * rows as usize);
        for r in 0..rows as usize {
            for c in 0..cols as usize {
                let d = frame.depth_m[(r * stride as usize + half) * w + c * stride as usize + half];
                depth_m.push(if d.is_finite() && d > 0.0 { d } else { 0.0 });
            }
        }
        Self { stride, cols, rows, depth_m }
    }

    /// The camera of the samples, from the full image's `camera`: sample (c, r) is full pixel
    /// (stride·c + ⌊stride/2⌋, stride·r + ⌊stride/2⌋). `None` when empty.
    pub fn camera(&self, camera: &PinholeCamera) -> Option<PinholeCamera> {
        if self.stride == 0 || self.depth_m.len() != self.cols as usize * self.rows as usize || self.cols == 0 {
            return None;
        }
        let (s, half) = (self.stride as f64, (self.stride / 2) as f64);
        Some(PinholeCamera {
            width: self.cols,
            height: self.rows,
            fx: camera.fx / s,
            fy: camera.fy / s,
            cx: (camera.cx - half) / s,
            cy: (camera.cy - half) / s,
        })
    }

    /// Bytes held.
    pub fn bytes(&self) -> usize {
        self.depth_m.capacity() * size_of::<f32>()
    }
}

/// Pixels per side of the blocks of a keyframe's [`s3slam_mesh::DepthLimit`] (8: 1/64 of the
/// depth image, about 19 KB per 640×480 keyframe).
pub const DEPTH_LIMIT_BLOCK_PX: u32 = 8;

/// `n_keep` distinct pixels of `frame` drawn uniformly with `rng`, as stored rays in row-major order;
/// `scratch` is a reused index buffer. An image too large for the rays' 16-bit pixel coordinates is an
/// error.
pub(crate) fn pick_rays(
    frame: &Frame,
    n_keep: usize,
    rng: &mut Rng,
    scratch: &mut Vec<u32>,
) -> Result<Vec<StoredRay>, SlamError> {
    if frame.width > u16::MAX as u32 + 1 || frame.height > u16::MAX as u32 + 1 {
        return Err(SlamError::BadSequence {
            dataset: format!("frame {}", frame.index),
            msg: format!("image {}x{} is too large to store as rays", frame.width, frame.height),
        });
    }
    let n_pixels = frame.width as usize * frame.height as usize;
    let n_keep = n_keep.min(n_pixels);
    // Partial Fisher–Yates: the first n_keep entries become a uniform random subset.
    scratch.clear();
    scratch.extend(0..n_pixels as u32);
    for i in 0..n_keep {
        let j = i + rng.below(n_pixels - i);
        scratch.swap(i, j);
    }
    let picked = &mut scratch[..n_keep];
    picked.sort_unstable(); // row-major order: friendlier to caches, and order-independent
    let width = frame.width as usize;
    Ok(picked
        .iter()
        .map(|&p| {
            let p = p as usize;
            StoredRay { col: (p % width) as u16, row: (p / width) as u16, rgb: frame.rgb[p], depth_m: frame.depth_m[p] }
        })
        .collect())
}

/// All keyframes, oldest first, with prefix sums of their ray counts for global sampling.
#[derive(Clone, Debug, Default)]
pub struct KeyframeStore {
    keyframes: Vec<Keyframe>,
    /// `ray_prefix[k]` = rays stored by keyframes before k; one entry more than keyframes.
    ray_prefix: Vec<usize>,
    /// Reused index buffer for the partial shuffle that picks pixels.
    pick_scratch: Vec<u32>,
}

impl KeyframeStore {
    /// An empty store.
    pub fn new() -> Self {
        Self { keyframes: Vec::new(), ray_prefix: vec![0], pick_scratch: Vec::new() }
    }

    /// Number of keyframes.
    pub fn len(&self) -> usize {
        self.keyframes.len()
    }

    /// True when there is no keyframe.
    pub fn is_empty(&self) -> bool {
        self.keyframes.is_empty()
    }

    /// The keyframes, oldest first.
    pub fn keyframes(&self) -> &[Keyframe] {
        &self.keyframes
    }

    /// Mutable access (poses and running losses are updated by HBA).
    pub fn keyframes_mut(&mut self) -> &mut [Keyframe] {
        &mut self.keyframes
    }

    /// The newest keyframe.
    pub fn last(&self) -> Option<&Keyframe> {
        self.keyframes.last()
    }

    /// Total stored rays over all keyframes.
    pub fn total_rays(&self) -> usize {
        self.ray_prefix.last().copied().unwrap_or(0)
    }

    /// Stored rays of the keyframes before `k` (all of them when `k` is past the last).
    pub fn rays_before(&self, k: usize) -> usize {
        self.ray_prefix.get(k).copied().unwrap_or_else(|| self.total_rays())
    }

    /// Global ray index `g` (0 ≤ g < total_rays) to (keyframe, ray within it).
    pub fn locate(&self, g: usize) -> (usize, usize) {
        // Last prefix ≤ g; keyframes with no rays are skipped because their prefix repeats.
        let k = self.ray_prefix.partition_point(|&p| p <= g).saturating_sub(1);
        (k, g - self.ray_prefix[k])
    }

    /// Bytes held by the store: the stored rays plus the per-keyframe records.
    pub fn memory_bytes(&self) -> usize {
        let rays: usize = self
            .keyframes
            .iter()
            .map(|k| k.rays.capacity() * size_of::<StoredRay>() + k.depth_limit.bytes() + k.loop_depth.bytes())
            .sum();
        rays + self.keyframes.capacity() * size_of::<Keyframe>()
            + self.ray_prefix.capacity() * size_of::<usize>()
            + self.pick_scratch.capacity() * size_of::<u32>()
    }

    /// Bytes of the keyframes' depth limits, which meshing keeps (part of [`Self::memory_bytes`]).
    pub fn depth_limit_bytes(&self) -> usize {
        self.keyframes.iter().map(|k| k.depth_limit.bytes()).sum()
    }

    /// A store holding `keyframes` (oldest first), as restored by a resumed run.
    pub fn from_keyframes(keyframes: Vec<Keyframe>) -> Self {
        let mut ray_prefix = Vec::with_capacity(keyframes.len() + 1);
        ray_prefix.push(0);
        for k in &keyframes {
            ray_prefix.push(ray_prefix[ray_prefix.len() - 1] + k.rays.len());
        }
        Self { keyframes, ray_prefix, pick_scratch: Vec::new() }
    }

    /// Makes `frame` a keyframe at `world_from_cam`, storing `budget.rays(pixels)` distinct pixels drawn
    /// with `rng`. Returns the new keyframe's index.
    pub fn add(
        &mut self,
        frame: &Frame,
        world_from_cam: Se3,
        best_loss: f64,
        budget: RayBudget,
        rng: &mut Rng,
    ) -> Result<usize, SlamError> {
        let rays =
            pick_rays(frame, budget.rays(frame.width as usize * frame.height as usize), rng, &mut self.pick_scratch)?;
        let depth_limit = s3slam_mesh::DepthLimit::from_depth(
            &frame.depth_m,
            frame.width,
            frame.height,
            DEPTH_LIMIT_BLOCK_PX,
            f32::INFINITY,
        )
        .map_err(|e| SlamError::model("keyframe depth limit", e))?;
        let total = self.total_rays() + rays.len();
        self.keyframes.push(Keyframe {
            depth_limit,
            loop_depth: LoopDepth::from_frame(frame),
            frame_index: frame.index,
            timestamp: frame.timestamp,
            world_from_cam,
            best_loss,
            loss_ema: best_loss,
            rays,
        });
        self.ray_prefix.push(total);
        Ok(self.keyframes.len() - 1)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use s3slam_math::{So3, Vec3};

    fn cam() -> PinholeCamera {
        PinholeCamera::new(64, 48, 50.0, 50.0, 31.5, 23.5).unwrap()
    }

    fn flat_depth(d: f32) -> Vec<f32> {
        vec![d; 64 * 48]
    }

    /// A 640 × 480 frame of a slanted plane, depth `z = 1 + 0.002 · col`: the samples (stride 4)
    /// back-project through their own camera to the same points as the full-resolution pixels.
    #[test]
    fn loop_depth_samples_back_project_where_their_pixels_do() {
        let camera = PinholeCamera::new(640, 480, 525.0, 525.0, 319.5, 239.5).unwrap();
        let depth_m: Vec<f32> = (0..640 * 480).map(|i| 1.0 + 0.002 * (i % 640) as f32).collect();
        let mut frame = frame_at(1.0);
        (frame.width, frame.height, frame.depth_m) = (640, 480, depth_m);
        frame.depth_m[2 * 640 + 2] = f32::NAN; // the pixel of sample (0, 0)
        let loop_depth = LoopDepth::from_frame(&frame);
        assert_eq!((loop_depth.stride, loop_depth.cols, loop_depth.rows), (4, 160, 120));
        assert_eq!(loop_depth.depth_m[0], 0.0, "invalid depth becomes 0");
        let small = loop_depth.camera(&camera).unwrap();
        for (c, r) in [(1u32, 1u32), (80, 60), (159, 119), (17, 101)] {
            let d = loop_depth.depth_m[(r * 160 + c) as usize] as f64;
            let (u, v) = (4 * c + 2, 4 * r + 2);
            assert_eq!(d, frame.depth_m[(v * 640 + u) as usize] as f64);
            let p_small = small.backproject(c as f64, r as f64, d);
            let p_full = camera.backproject(u as f64, v as f64, d);
            assert!((p_small - p_full).norm() < 1e-12, "sample ({c}, {r})");
        }
        // Small images keep every pixel; an empty one has no camera.
        assert_eq!(LoopDepth::from_frame(&frame_at(2.0)).stride, 1);
        assert!(LoopDepth::default().camera(&camera).is_none());
    }

    #[test]
    fn identical_poses_overlap_fully() {
        let pose = Se3::new(So3::exp(&Vec3::new(0.1, -0.2, 0.3)), Vec3::new(1.0, 2.0, 3.0));
        let o = reprojection_overlap(&cam(), &flat_depth(2.0), &pose, &pose, 4, 10.0).unwrap();
        assert_eq!(o, 1.0);
    }

    fn frame_at(depth_m: f32) -> Frame {
        Frame {
            index: 0,
            timestamp: 0.0,
            width: 64,
            height: 48,
            rgb: vec![[0; 3]; 64 * 48],
            depth_m: flat_depth(depth_m),
            world_from_cam_gt: None,
        }
    }

    #[test]
    fn the_selector_applies_its_rules_in_order_and_keeps_their_state() {
        let config = KeyframeConfig::default();
        let mut store = KeyframeStore::new();
        store.add(&frame_at(2.0), Se3::identity(), 0.1, RayBudget::fraction(0.01), &mut Rng::new(1)).unwrap();
        let depth = flat_depth(2.0);
        let yaw = |deg: f64| Se3::new(So3::exp(&Vec3::new(0.0, deg.to_radians(), 0.0)), Vec3::zeros());
        let mut sel = KeyframeSelector::default();
        let cam = cam();
        let decide = |sel: &mut KeyframeSelector, pose: &Se3, flagged: bool| {
            let frame = Candidate { cam: &cam, depth_m: &depth, world_from_cam: pose, depth_max_m: 10.0, flagged };
            sel.decide(&config, &frame, &store)
        };
        // 6° of yaw uncovers a little: above the overlap threshold, below the turn-back peak.
        assert_eq!(decide(&mut sel, &yaw(6.0), false), None);
        let peak = sel.turn_back_peak;
        assert!(peak > config.turn_back_min_unseen, "{peak}");
        // A flagged frame is never a keyframe and does not feed the turn-back rule.
        assert_eq!(decide(&mut sel, &Se3::identity(), true), None);
        assert_eq!(sel.turn_back_peak, peak);
        // Back to the keyframe's view: the unseen share fell from its peak.
        assert_eq!(decide(&mut sel, &Se3::identity(), false), Some(KeyframeReason::TurnBack));
        assert_eq!((sel.turn_back_peak, sel.turn_back_keyframes), (0.0, 1));
        // A large turn: the paper's overlap rule, which comes first.
        assert_eq!(decide(&mut sel, &yaw(40.0), false), Some(KeyframeReason::Overlap));
        assert_eq!((sel.turn_back_peak, sel.turn_back_keyframes), (0.0, 1));
        // With the turn-back rule off, the swing makes no keyframe.
        let paper = KeyframeConfig { turn_back: false, ..KeyframeConfig::default() };
        let mut sel = KeyframeSelector::default();
        for pose in [yaw(6.0), Se3::identity()] {
            let frame =
                Candidate { cam: &cam, depth_m: &depth, world_from_cam: &pose, depth_max_m: 10.0, flagged: false };
            assert_eq!(sel.decide(&paper, &frame, &store), None);
        }
    }

    #[test]
    fn large_rotation_drops_overlap() {
        // A 90° yaw turns the reference camera away from the whole current view.
        let cur = Se3::identity();
        let r = Se3::new(So3::exp(&Vec3::new(0.0, std::f64::consts::FRAC_PI_2, 0.0)), Vec3::zeros());
        let o = reprojection_overlap(&cam(), &flat_depth(2.0), &cur, &r, 4, 10.0).unwrap();
        assert!(o < 0.8, "{o}");
        assert_eq!(o, 0.0);
    }

    #[test]
    fn sideways_shift_overlap_matches_hand_count() {
        // Plane at 2 m; shifting the reference camera by x = 0.64 m moves every point by
        // fx·0.64/2 = 16 px to the left in the reference image, so columns u < 16 − 0.5 fall out.
        // Grid columns 2, 6, …, 62 (16 of them): those with u − 16 ≥ −0.5, i.e. u ≥ 18, stay: 12 of 16.
        let cur = Se3::identity();
        let r = Se3::new(So3::identity(), Vec3::new(0.64, 0.0, 0.0));
        let o = reprojection_overlap(&cam(), &flat_depth(2.0), &cur, &r, 4, 10.0).unwrap();
        assert!((o - 12.0 / 16.0).abs() < 1e-12, "{o}");
    }

    #[test]
    fn unseen_fraction_counts_points_outside_every_keyframe() {
        // Plane at 2 m, grid columns 2, 6, …, 62. A reference shifted by x = +0.64 m sees a point at
        // u − 16 and loses columns 2…14 (4 of 16, as in the overlap test); one shifted by −0.64 m sees
        // it at u + 16 and loses u + 16 ≥ 63.5, columns 50…62 (4 of 16). Together they miss none.
        let cur = Se3::identity();
        let right = Se3::new(So3::identity(), Vec3::new(0.64, 0.0, 0.0));
        let left = Se3::new(So3::identity(), Vec3::new(-0.64, 0.0, 0.0));
        let depth = flat_depth(2.0);
        let u = |refs: &[Se3]| unseen_fraction(&cam(), &depth, &cur, refs, 4, 10.0).unwrap();
        assert!((u(&[right]) - 4.0 / 16.0).abs() < 1e-12, "{}", u(&[right]));
        assert!((u(&[left]) - 4.0 / 16.0).abs() < 1e-12, "{}", u(&[left]));
        assert_eq!(u(&[right, left]), 0.0);
        assert_eq!(u(&[]), 1.0, "no keyframe: everything is unseen");
        // Agrees with the overlap for a single reference.
        let o = reprojection_overlap(&cam(), &depth, &cur, &right, 4, 10.0).unwrap();
        assert!((u(&[right]) - (1.0 - o)).abs() < 1e-12);
        assert!(unseen_fraction(&cam(), &flat_depth(0.0), &cur, &[right], 4, 10.0).is_none());
    }

    #[test]
    fn turn_back_fires_once_the_unseen_share_falls_from_its_peak() {
        let mut peak = 0.0;
        let observe = |peak: &mut f64, u: f64| turn_back_observe(peak, u, 0.05, 0.8);
        // Rising unseen share: never fires, whatever its size.
        let rising = [0.0, 0.02, 0.05, 0.07];
        assert!(rising.iter().all(|&u| !observe(&mut peak, u)));
        assert_eq!(peak, 0.07);
        assert!(!observe(&mut peak, 0.06), "0.06 > 0.8 · 0.07 = 0.056");
        assert!(observe(&mut peak, 0.056));
        // A small peak never fires: a jittering camera with 1–4 % new surface makes no keyframes.
        let mut peak = 0.0;
        let small = [0.04, 0.01, 0.03, 0.0];
        assert!(small.iter().all(|&u| !observe(&mut peak, u)));
        assert!(!observe(&mut peak, f64::NAN));
        assert_eq!(peak, 0.04, "a NaN does not touch the peak");
    }

    #[test]
    fn invalid_depth_gives_none() {
        let pose = Se3::identity();
        assert!(reprojection_overlap(&cam(), &flat_depth(0.0), &pose, &pose, 4, 10.0).is_none());
        assert!(reprojection_overlap(&cam(), &flat_depth(12.0), &pose, &pose, 4, 10.0).is_none());
    }

    fn frame(index: usize) -> Frame {
        let (w, h) = (20u32, 10u32);
        let n = (w * h) as usize;
        Frame {
            index,
            timestamp: index as f64 * 0.1,
            width: w,
            height: h,
            rgb: (0..n).map(|i| [i as u8, 0, 0]).collect(),
            depth_m: (0..n).map(|i| i as f32 * 0.01).collect(),
            world_from_cam_gt: None,
        }
    }

    #[test]
    fn store_keeps_distinct_pixels_and_locates_global_indices() {
        let mut store = KeyframeStore::new();
        let mut rng = Rng::new(3);
        store.add(&frame(0), Se3::identity(), 1.0, RayBudget::fraction(0.1), &mut rng).unwrap();
        store.add(&frame(5), Se3::identity(), 2.0, RayBudget::fraction(0.05), &mut rng).unwrap();
        assert_eq!(store.keyframes()[0].rays.len(), 20);
        assert_eq!(store.keyframes()[1].rays.len(), 10);
        assert_eq!(store.total_rays(), 30);
        let kf = &store.keyframes()[0];
        let mut pix: Vec<_> = kf.rays.iter().map(|r| (r.row, r.col)).collect();
        pix.dedup();
        assert_eq!(pix.len(), 20, "pixels are distinct");
        for r in &kf.rays {
            let p = r.row as usize * 20 + r.col as usize;
            assert_eq!(r.rgb[0], p as u8);
            assert_eq!(r.depth_m, p as f32 * 0.01);
        }
        assert_eq!(store.locate(0), (0, 0));
        assert_eq!(store.locate(19), (0, 19));
        assert_eq!(store.locate(20), (1, 0));
        assert_eq!(store.locate(29), (1, 9));
        assert_eq!(store.keyframes()[1].loss_ema, 2.0);
        assert!(store.memory_bytes() >= 30 * size_of::<StoredRay>());
    }

    #[test]
    fn ray_budget_takes_the_fraction_up_to_the_cap_and_at_least_one_ray() {
        let capped = KeyframeConfig { ray_fraction: 1.0, ..KeyframeConfig::default() }.ray_budget();
        assert_eq!(capped.rays(320 * 240), 76_800);
        assert_eq!(capped.rays(640 * 480), 76_800);
        assert_eq!(capped.rays(100), 100);
        assert_eq!(KeyframeConfig::default().ray_budget().rays(1200 * 680), 40_800);
        let five = RayBudget::fraction(0.05);
        assert_eq!((five.rays(640 * 480), five.rays(10), five.rays(0)), (15_360, 1, 1));
        let mut store = KeyframeStore::default();
        let budget = RayBudget { fraction: 0.5, max_rays: 7 };
        store.add(&frame(0), Se3::identity(), 1.0, budget, &mut Rng::new(3)).unwrap();
        assert_eq!(store.keyframes()[0].rays.len(), 7);
    }

    #[test]
    fn store_is_deterministic_per_seed() {
        let pick = |seed| {
            let mut s = KeyframeStore::new();
            s.add(&frame(0), Se3::identity(), 1.0, RayBudget::fraction(0.2), &mut Rng::new(seed)).unwrap();
            s.keyframes()[0].rays.clone()
        };
        assert_eq!(pick(1), pick(1));
        assert_ne!(pick(1), pick(2));
    }
}
