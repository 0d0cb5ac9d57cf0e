//! Which meshing cells some keyframe saw (docs/model.md §Meshing: only cells inside a keyframe frustum are
//! meshed, so unobserved space makes no floaters).
//!
//! A point is seen by a camera when it lies in front of it (0 < z ≤ `max_depth_m`) and projects
//! inside the image (`PinholeCamera::contains`). [`observed_by_frusta`] is the direct test, cost
//! O(keyframes) per query. [`ObservedGrid`] precomputes the answer for every cell centre of the
//! meshing grid as a bitmap, testing whole 8³-cell blocks against each frustum's planes first, so
//! only blocks cut by a frustum boundary are tested cell by cell; marching cubes then asks one bit
//! per cell. It gives exactly the direct test's answers at cell centres (tested).
//!
//! A view may also carry a [`DepthLimit`]: then a point counts as seen only if it is no deeper than
//! what that keyframe's depth image measured there plus a margin, as NICE-SLAM's mesher does. Space
//! behind observed surfaces is never constrained by the losses, so without this test it can hold
//! spurious zero crossings that become floaters inside the frusta.

use crate::MeshError;
use crate::grid::MeshGrid;
use rayon::prelude::*;
use s3slam_math::{Aabb, Mat3, PinholeCamera, Se3, Vec3};

/// Cells per side of the blocks classified against a frustum at once.
const BLOCK: usize = 8;

/// A coarse map of how deep a keyframe saw: per block of `block_px`² pixels, the largest valid
/// depth in it (0 where the block has none), and the smallest one when every pixel of the block is
/// valid. The maximum bounds the space behind surfaces (keeps surfaces at depth edges); the
/// minimum bounds the space the camera saw to be empty (free-space carving, [`crate::carve`]),
/// and a block with holes bounds nothing, since a hole may hide something close.
#[derive(Clone, Debug, PartialEq)]
pub struct DepthLimit {
    /// Pixels per block side.
    pub block_px: u32,
    /// Blocks per row.
    pub cols: u32,
    /// Block rows.
    pub rows: u32,
    /// Row-major maximum depth per block, metres (0: nothing valid seen there).
    pub max_depth_m: Vec<f32>,
    /// Row-major minimum depth per block, metres (0: some pixel of the block had no valid depth).
    /// Empty when not recorded (run folders written before it existed).
    pub min_depth_m: Vec<f32>,
}

impl DepthLimit {
    /// From a row-major depth image; depths that are not > 0, finite and < `depth_max_m` are ignored
    /// by the maximum; the minimum takes every positive finite depth and is 0 in a block with any other.
    pub fn from_depth(
        depth_m: &[f32],
        width: u32,
        height: u32,
        block_px: u32,
        depth_max_m: f32,
    ) -> Result<Self, MeshError> {
        if block_px == 0 || depth_m.len() != width as usize * height as usize {
            return Err(MeshError::InvalidMeshing(format!(
                "depth limit: {} depths for a {width}x{height} image with {block_px} px blocks",
                depth_m.len()
            )));
        }
        let cols = width.div_ceil(block_px);
        let rows = height.div_ceil(block_px);
        let n_blocks = cols as usize * rows as usize;
        let mut max_depth_m = vec![0.0f32; n_blocks];
        let mut min_depth_m = vec![f32::INFINITY; n_blocks];
        for (i, &d) in depth_m.iter().enumerate() {
            let (col, row) = (i as u32 % width, i as u32 / width);
            let b = ((row / block_px) * cols + col / block_px) as usize;
            let valid = d > 0.0 && d.is_finite();
            if valid && d < depth_max_m {
                max_depth_m[b] = max_depth_m[b].max(d);
            }
            // 0 marks the block as holed for good: `min` keeps it at 0.
            min_depth_m[b] = if valid { min_depth_m[b].min(d) } else { 0.0 };
        }
        Ok(Self { block_px, cols, rows, max_depth_m, min_depth_m })
    }

    /// The block holding image coordinates (u, v) (pixel centres at integers), `None` outside.
    fn block_at(&self, u: f64, v: f64) -> Option<usize> {
        let (col, row) = (u.round(), v.round());
        if col < 0.0 || row < 0.0 {
            return None;
        }
        let (bc, br) = (col as u32 / self.block_px, row as u32 / self.block_px);
        (bc < self.cols && br < self.rows).then(|| (br * self.cols + bc) as usize)
    }

    /// The largest depth at (u, v), 0 outside or where nothing valid was seen.
    fn at(&self, u: f64, v: f64) -> f32 {
        self.block_at(u, v).map_or(0.0, |b| self.max_depth_m[b])
    }

    /// The smallest depth at (u, v) where its whole block was measured; 0 outside, in holed
    /// blocks, or when minima were not recorded.
    pub fn min_at(&self, u: f64, v: f64) -> f32 {
        self.block_at(u, v).and_then(|b| self.min_depth_m.get(b).copied()).unwrap_or(0.0)
    }

    /// Heap bytes of the two maps.
    pub fn bytes(&self) -> usize {
        (self.max_depth_m.capacity() + self.min_depth_m.capacity()) * size_of::<f32>()
    }

    /// Whether the minima were recorded.
    pub fn has_min(&self) -> bool {
        !self.min_depth_m.is_empty()
    }

    /// Does it fit a camera of `width` × `height` pixels?
    pub fn fits(&self, width: u32, height: u32) -> bool {
        self.block_px > 0
            && self.cols == width.div_ceil(self.block_px)
            && self.rows == height.div_ceil(self.block_px)
            && self.max_depth_m.len() == self.cols as usize * self.rows as usize
            && (self.min_depth_m.is_empty() || self.min_depth_m.len() == self.max_depth_m.len())
    }
}

/// A keyframe as the observed-cell test sees it.
#[derive(Clone, Debug)]
pub struct ObservedView<'a> {
    /// Its camera.
    pub camera: PinholeCamera,
    /// Its pose.
    pub world_from_cam: Se3,
    /// What it measured, with the margin (metres) allowed behind it; `None`: the whole frustum.
    pub depth_limit: Option<(&'a DepthLimit, f64)>,
}

/// Views without depth limits.
fn plain_views(cameras: &[(PinholeCamera, Se3)]) -> Vec<ObservedView<'static>> {
    cameras
        .iter()
        .map(|(camera, pose)| ObservedView { camera: *camera, world_from_cam: *pose, depth_limit: None })
        .collect()
}

/// A keyframe camera with its world-to-camera transform precomputed: how the observed-cell test
/// and free-space carving ([`crate::carve`]) project points.
#[derive(Clone, Copy, Debug)]
pub(crate) struct PosedCamera {
    pub(crate) camera: PinholeCamera,
    cam_from_world_r: Mat3,
    cam_from_world_t: Vec3,
}

impl PosedCamera {
    pub(crate) fn new(camera: &PinholeCamera, world_from_cam: &Se3) -> Self {
        let cam_from_world = world_from_cam.inverse();
        Self {
            camera: *camera,
            cam_from_world_r: *cam_from_world.rotation.matrix(),
            cam_from_world_t: cam_from_world.translation,
        }
    }

    /// [`PosedCamera::new`] for keyframe `i`, after checking its camera and pose.
    pub(crate) fn checked(i: usize, camera: &PinholeCamera, world_from_cam: &Se3) -> Result<Self, MeshError> {
        camera.validate().map_err(|e| MeshError::InvalidMeshing(format!("keyframe camera {i}: {e}")))?;
        if !world_from_cam.is_finite() {
            return Err(MeshError::InvalidMeshing(format!("keyframe pose {i} is not finite")));
        }
        Ok(Self::new(camera, world_from_cam))
    }

    pub(crate) fn cam_point(&self, p_world: &Vec3) -> Vec3 {
        self.cam_from_world_r * p_world + self.cam_from_world_t
    }

    /// The pixel of camera-frame point `p_cam` when it lies in front and projects inside the image.
    pub(crate) fn pixel(&self, p_cam: &Vec3) -> Option<(f64, f64)> {
        self.camera.project(p_cam).filter(|&(u, v)| self.camera.contains(u, v))
    }
}

/// One keyframe's viewing volume.
#[derive(Clone, Copy, Debug)]
struct Frustum<'a> {
    view: PosedCamera,
    max_depth_m: f64,
    depth_limit: Option<(&'a DepthLimit, f64)>,
}

/// Where a block of points lies relative to a frustum.
#[derive(Clone, Copy, Debug, PartialEq)]
enum Side {
    Inside,
    Outside,
    Straddles,
}

impl<'a> Frustum<'a> {
    fn new(view: PosedCamera, max_depth_m: f64, depth_limit: Option<(&'a DepthLimit, f64)>) -> Self {
        Self { view, max_depth_m, depth_limit }
    }

    /// The reference test: in front, within depth, projecting inside the image.
    fn sees(&self, p_world: &Vec3) -> bool {
        let p_cam = self.view.cam_point(p_world);
        if !(p_cam.z > 0.0 && p_cam.z <= self.max_depth_m) {
            return false;
        }
        let Some((u, v)) = self.view.pixel(&p_cam) else {
            return false;
        };
        match self.depth_limit {
            None => true,
            Some((limit, margin_m)) => {
                let d = limit.at(u, v);
                d > 0.0 && p_cam.z <= d as f64 + margin_m
            }
        }
    }

    /// Classifies the convex hull of `corners` (camera-frame points) against the frustum's six
    /// half-spaces, with margins so that "inside" and "outside" agree with [`Frustum::sees`] at every
    /// point of the hull despite rounding; anything near a boundary is `Straddles`.
    fn classify(&self, corners_world: &[Vec3; 8]) -> Side {
        let c = &self.view.camera;
        let corners = corners_world.map(|p| self.view.cam_point(&p));
        // Each half-space is g = a·x_or_y + b·z ≥ 0 (or > 0); u ≥ −½ ⇔ fx·x + (cx + ½)·z ≥ 0 when z > 0.
        let (w, h) = (c.width as f64 - 0.5, c.height as f64 - 0.5);
        let planes: [(usize, f64, f64); 4] =
            [(0, c.fx, c.cx + 0.5), (0, -c.fx, w - c.cx), (1, c.fy, c.cy + 0.5), (1, -c.fy, h - c.cy)];
        let scale = 1e-9 * (c.fx + c.fy + c.cx.abs() + c.cy.abs() + w + h) * (1.0 + self.max_depth_m);
        let mut all_inside = true;
        let mut check = |g: &dyn Fn(&Vec3) -> (f64, f64)| -> bool {
            // Returns true when every corner is clearly outside this half-space.
            let mut out = true;
            for p in &corners {
                let (value, magnitude) = g(p);
                let margin = 1e-7 * magnitude + scale;
                if value <= margin {
                    all_inside = false;
                }
                if value >= -margin {
                    out = false;
                }
            }
            out
        };
        if check(&|p| (p.z, p.z.abs())) || check(&|p| (self.max_depth_m - p.z, self.max_depth_m + p.z.abs())) {
            return Side::Outside;
        }
        for (axis, a, b) in planes {
            if check(&|p| (a * p[axis] + b * p.z, (a * p[axis]).abs() + (b * p.z).abs())) {
                return Side::Outside;
            }
        }
        // With a depth limit, "inside the frustum" is not enough: every cell is tested.
        if all_inside && self.depth_limit.is_none() { Side::Inside } else { Side::Straddles }
    }
}

fn build_frusta<'a>(views: &[ObservedView<'a>], max_depth_m: f64) -> Result<Vec<Frustum<'a>>, MeshError> {
    if !(max_depth_m.is_finite() && max_depth_m > 0.0) {
        return Err(MeshError::InvalidMeshing(format!("max_depth_m = {max_depth_m} must be finite and > 0")));
    }
    views
        .iter()
        .enumerate()
        .map(|(i, view)| {
            let (camera, world_from_cam) = (&view.camera, &view.world_from_cam);
            if let Some((limit, margin_m)) = view.depth_limit {
                if !(margin_m.is_finite() && margin_m >= 0.0) {
                    return Err(MeshError::InvalidMeshing(format!(
                        "keyframe {i}: depth margin {margin_m} must be finite and >= 0"
                    )));
                }
                if !limit.fits(camera.width, camera.height) {
                    return Err(MeshError::InvalidMeshing(format!(
                        "keyframe {i}: depth limit does not fit its camera"
                    )));
                }
            }
            let posed = PosedCamera::checked(i, camera, world_from_cam)?;
            Ok(Frustum::new(posed, max_depth_m, view.depth_limit))
        })
        .collect()
}

/// The direct test: is `p_world` seen by any of `cameras` (`world_from_cam` poses) within
/// `max_depth_m`? Cost O(keyframes) per call; [`ObservedGrid`] is the fast equivalent on a grid.
pub fn observed_by_frusta(
    cameras: &[(PinholeCamera, Se3)],
    max_depth_m: f64,
) -> Result<impl Fn([f32; 3]) -> bool + Sync + use<>, MeshError> {
    observed_by_views(&plain_views(cameras), max_depth_m)
}

/// [`observed_by_frusta`] with optional per-view depth limits.
pub fn observed_by_views<'a>(
    views: &[ObservedView<'a>],
    max_depth_m: f64,
) -> Result<impl Fn([f32; 3]) -> bool + Sync + use<'a>, MeshError> {
    let frusta = build_frusta(views, max_depth_m)?;
    Ok(move |p: [f32; 3]| {
        let p = Vec3::new(p[0] as f64, p[1] as f64, p[2] as f64);
        frusta.iter().any(|f| f.sees(&p))
    })
}

/// A bitmap over the cells of a meshing grid: bit set when some keyframe sees the cell's centre.
#[derive(Clone, Debug)]
pub struct ObservedGrid {
    grid: MeshGrid,
    /// Bits per z layer rounded up to whole words, so z-layer ranges are disjoint word ranges.
    words_per_layer: usize,
    bits: Vec<u64>,
}

impl ObservedGrid {
    /// Tests every cell centre of the grid `MeshGrid::new(bounds, voxel_size_m)` against the
    /// keyframes' frusta (in parallel over z layers of blocks). Use the same box and voxel size as
    /// the mesh extraction, so that the bitmap's cells are the meshing cells.
    pub fn from_frusta(
        bounds: &Aabb,
        voxel_size_m: f64,
        cameras: &[(PinholeCamera, Se3)],
        max_depth_m: f64,
    ) -> Result<Self, MeshError> {
        Self::from_views(bounds, voxel_size_m, &plain_views(cameras), max_depth_m)
    }

    /// [`ObservedGrid::from_frusta`] with optional per-view depth limits.
    pub fn from_views(
        bounds: &Aabb,
        voxel_size_m: f64,
        views: &[ObservedView<'_>],
        max_depth_m: f64,
    ) -> Result<Self, MeshError> {
        let grid = MeshGrid::new(bounds, voxel_size_m)?;
        let frusta = build_frusta(views, max_depth_m)?;
        let [nx, ny, _] = grid.cells;
        let words_per_layer = (nx * ny).div_ceil(64);
        let mut bits = vec![0u64; words_per_layer * grid.cells[2]];
        bits.par_chunks_mut(words_per_layer * BLOCK).enumerate().for_each(|(bz, layers)| {
            fill_block_layer(&grid, &frusta, words_per_layer, bz, layers);
        });
        Ok(Self { grid, words_per_layer, bits })
    }

    /// The grid the bitmap covers.
    pub fn grid(&self) -> &MeshGrid {
        &self.grid
    }

    /// Is cell `ijk` observed? (False outside the grid.)
    pub fn cell_observed(&self, ijk: [usize; 3]) -> bool {
        let [nx, ny, nz] = self.grid.cells;
        if ijk[0] >= nx || ijk[1] >= ny || ijk[2] >= nz {
            return false;
        }
        let bit = ijk[1] * nx + ijk[0];
        self.bits[ijk[2] * self.words_per_layer + bit / 64] >> (bit % 64) & 1 == 1
    }

    /// Is the cell containing `p_world` observed? Pass `&|p| grid.contains(p)` as marching cubes'
    /// `observed` test: it asks at cell centres, which this answers exactly.
    pub fn contains(&self, p_world: [f32; 3]) -> bool {
        self.grid.cell_of(p_world.map(f64::from)).is_some_and(|ijk| self.cell_observed(ijk))
    }

    /// Number of observed cells.
    pub fn count_observed(&self) -> usize {
        self.bits.iter().map(|w| w.count_ones() as usize).sum()
    }
}

/// Fills the bits of block layer `bz` (cell layers `bz·BLOCK ..`), held in `layers`.
fn fill_block_layer(grid: &MeshGrid, frusta: &[Frustum], words_per_layer: usize, bz: usize, layers: &mut [u64]) {
    let [nx, ny, nz] = grid.cells;
    let z0 = bz * BLOCK;
    let z1 = (z0 + BLOCK).min(nz);
    let center = |ijk: [usize; 3]| Vec3::from(grid.cell_center_m(ijk));
    for y0 in (0..ny).step_by(BLOCK) {
        let y1 = (y0 + BLOCK).min(ny);
        for x0 in (0..nx).step_by(BLOCK) {
            let x1 = (x0 + BLOCK).min(nx);
            // Corners of the box spanned by the block's cell centres.
            let lo = [x0, y0, z0];
            let hi = [x1 - 1, y1 - 1, z1 - 1];
            let corners: [Vec3; 8] = std::array::from_fn(|c| {
                center([
                    if c & 1 == 0 { lo[0] } else { hi[0] },
                    if c & 2 == 0 { lo[1] } else { hi[1] },
                    if c & 4 == 0 { lo[2] } else { hi[2] },
                ])
            });
            let mut straddling = Vec::new();
            let mut inside = false;
            for f in frusta {
                match f.classify(&corners) {
                    Side::Inside => {
                        inside = true;
                        break;
                    }
                    Side::Straddles => straddling.push(f),
                    Side::Outside => {}
                }
            }
            if !inside && straddling.is_empty() {
                continue;
            }
            for z in z0..z1 {
                for y in y0..y1 {
                    for x in x0..x1 {
                        if inside || straddling.iter().any(|f| f.sees(&center([x, y, z]))) {
                            let bit = y * nx + x;
                            layers[(z - z0) * words_per_layer + bit / 64] |= 1 << (bit % 64);
                        }
                    }
                }
            }
        }
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use s3slam_math::{Rng, So3};

    fn camera() -> PinholeCamera {
        PinholeCamera { width: 64, height: 48, fx: 50.0, fy: 50.0, cx: 31.5, cy: 23.5 }
    }

    #[test]
    fn direct_test_by_hand() {
        // Identity pose: the camera looks along +z from the origin.
        let cams = [(camera(), Se3::identity())];
        let seen = observed_by_frusta(&cams, 2.0).unwrap();
        assert!(seen([0.0, 0.0, 1.0]));
        assert!(!seen([0.0, 0.0, -1.0]), "behind");
        assert!(!seen([0.0, 0.0, 2.5]), "past max depth");
        // u = 50·x/z + 31.5 < 63.5 ⇔ x/z < 0.64.
        assert!(seen([0.63, 0.0, 1.0]));
        assert!(!seen([0.65, 0.0, 1.0]));
        // A camera 5 m along x, still looking along +z.
        let moved = [(camera(), Se3::new(So3::identity(), Vec3::new(5.0, 0.0, 0.0)))];
        let seen = observed_by_frusta(&moved, 2.0).unwrap();
        assert!(seen([5.0, 0.0, 1.0]) && !seen([0.0, 0.0, 1.0]));
    }

    /// The block-culled bitmap equals the direct test at every cell centre, for random cameras in
    /// and around the box (many frustum boundaries cross blocks).
    #[test]
    fn bitmap_equals_direct_test() {
        let bounds = Aabb::new(Vec3::new(-1.0, -0.8, -0.6), Vec3::new(1.0, 0.7, 0.9));
        let voxel = 0.05;
        let mut rng = Rng::new(7);
        let cams: Vec<(PinholeCamera, Se3)> = (0..6)
            .map(|_| {
                let phi = Vec3::new(rng.normal(), rng.normal(), rng.normal());
                let t = Vec3::new(rng.uniform_f64(-1.5, 1.5), rng.uniform_f64(-1.5, 1.5), rng.uniform_f64(-1.5, 1.5));
                (camera(), Se3::new(So3::exp(&phi), t))
            })
            .collect();
        let grid = ObservedGrid::from_frusta(&bounds, voxel, &cams, 1.5).unwrap();
        let direct = observed_by_frusta(&cams, 1.5).unwrap();
        let frusta = build_frusta(&plain_views(&cams), 1.5).unwrap();
        let [nx, ny, nz] = grid.grid().cells;
        let mut n_seen = 0;
        for z in 0..nz {
            for y in 0..ny {
                for x in 0..nx {
                    let c = grid.grid().cell_center_m([x, y, z]);
                    let want = frusta.iter().any(|f| f.sees(&Vec3::from(c)));
                    assert_eq!(grid.cell_observed([x, y, z]), want, "cell {x},{y},{z}");
                    assert_eq!(grid.contains(c.map(|v| v as f32)), direct(c.map(|v| v as f32)), "cell {x},{y},{z}");
                    n_seen += usize::from(want);
                }
            }
        }
        assert_eq!(grid.count_observed(), n_seen);
        // Not trivial: some cells seen, some not.
        assert!(n_seen > 100 && n_seen < nx * ny * nz - 100, "{n_seen} of {}", nx * ny * nz);
        assert!(!grid.contains([10.0, 0.0, 0.0]));
    }

    #[test]
    fn block_classification_by_hand() {
        let f = Frustum::new(PosedCamera::new(&camera(), &Se3::identity()), 2.0, None);
        let cube = |c: Vec3, s: f64| -> [Vec3; 8] {
            std::array::from_fn(|i| {
                c + Vec3::new((i & 1) as f64 - 0.5, ((i >> 1) & 1) as f64 - 0.5, ((i >> 2) & 1) as f64 - 0.5) * s
            })
        };
        assert_eq!(f.classify(&cube(Vec3::new(0.0, 0.0, 1.0), 0.2)), Side::Inside);
        assert_eq!(f.classify(&cube(Vec3::new(0.0, 0.0, -1.0), 0.2)), Side::Outside);
        assert_eq!(f.classify(&cube(Vec3::new(0.0, 0.0, 2.0), 0.2)), Side::Straddles);
        assert_eq!(f.classify(&cube(Vec3::new(3.0, 0.0, 1.0), 0.2)), Side::Outside);
    }

    #[test]
    fn rejects_bad_input() {
        let b = Aabb::cube(Vec3::zeros(), 1.0);
        let cams = [(camera(), Se3::identity())];
        assert!(ObservedGrid::from_frusta(&b, 0.1, &cams, 0.0).is_err());
        assert!(ObservedGrid::from_frusta(&b, 0.1, &cams, f64::NAN).is_err());
        assert!(ObservedGrid::from_frusta(&b, -0.1, &cams, 1.0).is_err());
        let bad_cam = [(PinholeCamera { fx: -1.0, ..camera() }, Se3::identity())];
        assert!(
            matches!(ObservedGrid::from_frusta(&b, 0.1, &bad_cam, 1.0), Err(MeshError::InvalidMeshing(m)) if m.contains("camera 0"))
        );
        assert!(observed_by_frusta(&bad_cam, 1.0).is_err());
        // No keyframes: nothing observed.
        assert_eq!(ObservedGrid::from_frusta(&b, 0.1, &[], 1.0).unwrap().count_observed(), 0);
    }

    #[test]
    fn depth_limit_hides_space_behind_the_observed_surface() {
        // A camera at the origin looking along +z at a wall 2 m away (left half) and nothing valid
        // on the right half. With a 0.1 m margin: seen up to 2.1 m on the left, nowhere on the right.
        let cam = PinholeCamera::new(40, 30, 30.0, 30.0, 19.5, 14.5).unwrap();
        let depth: Vec<f32> = (0..1200).map(|i| if i % 40 < 20 { 2.0 } else { 0.0 }).collect();
        let limit = DepthLimit::from_depth(&depth, 40, 30, 8, 10.0).unwrap();
        assert_eq!((limit.cols, limit.rows), (5, 4));
        let views = [ObservedView { camera: cam, world_from_cam: Se3::identity(), depth_limit: Some((&limit, 0.1)) }];
        let seen = observed_by_views(&views, 10.0).unwrap();
        // Left of centre (u = 9.5 at z = 1 → x = −10/30).
        let left = |z: f32| [-(10.0 / 30.0) * z, 0.0, z];
        assert!(seen(left(1.0)) && seen(left(2.05)));
        assert!(!seen(left(2.2)), "behind the wall");
        let right = |z: f32| [(10.0 / 30.0) * z, 0.0, z];
        assert!(!seen(right(1.0)), "no valid depth there");
        // The bitmap agrees with the direct test at cell centres.
        let bounds = Aabb::new(Vec3::new(-1.5, -1.0, 0.5), Vec3::new(1.5, 1.0, 3.0));
        let grid = ObservedGrid::from_views(&bounds, 0.1, &views, 10.0).unwrap();
        let g = *grid.grid();
        let mut n = 0;
        for z in 0..g.cells[2] {
            for y in 0..g.cells[1] {
                for x in 0..g.cells[0] {
                    let c = g.cell_center_m([x, y, z]);
                    let p = [c[0] as f32, c[1] as f32, c[2] as f32];
                    assert_eq!(grid.cell_observed([x, y, z]), seen(p), "cell {x} {y} {z}");
                    n += usize::from(seen(p));
                }
            }
        }
        assert!(n > 0);
        assert!(DepthLimit::from_depth(&depth, 40, 31, 8, 10.0).is_err());
    }
}
