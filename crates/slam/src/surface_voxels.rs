//! The voxels where some frame measured a surface, and those its rays saw through (docs/model.md
//! §Meshing, steps 2 and 7): every mapped frame's depth points, a few per voxel, marked in its
//! submap's mapped frame. Meshing visits the cells within one voxel of a marked one besides the
//! keyframes' cells, since the frames between keyframes measure surfaces no keyframe sees (the floor
//! scene has 55 keyframes for 2 000 frames). With `mesh.measured_surfaces_only` it visits only those,
//! so surfaces the field grew where no frame measured anything (a second floor under the real one,
//! sheets past the edges of what was seen) are not meshed. The free-space voxels, coarser, hold the
//! space the frames' rays crossed well in front of their depth; the final mesh loses the faces there
//! that lie away from every surface mark. Not in the paper.

use crate::SlamError;
use s3slam_io::frame::is_valid_depth;
use s3slam_math::{PinholeCamera, Se3, Vec3};
use std::collections::HashSet;
use std::hash::{BuildHasherDefault, Hasher};

/// Bits per axis of a packed voxel key; voxel indices are offset by half that range.
const AXIS_BITS: u32 = 21;
const AXIS_OFFSET: i64 = 1 << (AXIS_BITS - 1);
const AXIS_MASK: u64 = (1 << AXIS_BITS) - 1;

/// About this many columns (and as many rows per unit of height) of each frame are marked: at
/// 320 columns every second pixel, at 640 every fourth, so the marks are as dense on every sensor
/// (a 5 cm voxel at 4 m is about 3 columns of a 320-wide, 60° view).
pub const SAMPLED_COLUMNS: u32 = 160;

/// About this many columns of each mapped frame cast free-space rays: every fourth pixel at 320, so
/// neighbouring rays lie about one 10 cm voxel apart at 8 m.
pub const FREE_SPACE_COLUMNS: u32 = 80;

/// Hashes a packed key with splitmix64's finaliser: meshing asks up to 27 keys per cell, and the
/// standard SipHash made `measured_surfaces_only` re-meshes of the floor scene 3× slower. Only
/// membership depends on it (the saved form is sorted).
#[derive(Default)]
struct KeyHasher(u64);

impl Hasher for KeyHasher {
    fn finish(&self) -> u64 {
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    }
    fn write(&mut self, bytes: &[u8]) {
        for &b in bytes {
            self.0 = (self.0 << 8) | u64::from(b);
        }
    }
    fn write_u64(&mut self, k: u64) {
        self.0 = k;
    }
}

/// Voxels of one side, by packed index.
#[derive(Clone, Debug, PartialEq)]
struct VoxelKeys {
    voxel_m: f64,
    keys: HashSet<u64, BuildHasherDefault<KeyHasher>>,
}

impl VoxelKeys {
    fn new(voxel_m: f64) -> Self {
        Self { voxel_m, keys: HashSet::default() }
    }

    /// The voxel index of `p`, `None` outside the packable range (±52 km at 5 cm).
    fn index(&self, p: [f64; 3]) -> Option<[i64; 3]> {
        let mut out = [0i64; 3];
        for (o, c) in out.iter_mut().zip(p) {
            let i = (c / self.voxel_m).floor();
            if !(i.is_finite() && i.abs() < (AXIS_OFFSET - 2) as f64) {
                return None;
            }
            *o = i as i64;
        }
        Some(out)
    }

    fn key(i: [i64; 3]) -> u64 {
        i.iter().fold(0u64, |k, &c| (k << AXIS_BITS) | ((c + AXIS_OFFSET) as u64 & AXIS_MASK))
    }

    /// The key of the voxel holding `p`.
    fn key_of(&self, p: &Vec3) -> Option<u64> {
        self.index([p.x, p.y, p.z]).map(Self::key)
    }

    /// Marks the voxel holding `p` (nothing outside the packable range).
    fn mark(&mut self, p: &Vec3) {
        if let Some(k) = self.key_of(p) {
            self.keys.insert(k);
        }
    }

    fn contains(&self, p: [f32; 3]) -> bool {
        self.index(p.map(f64::from)).is_some_and(|i| self.keys.contains(&Self::key(i)))
    }

    /// The centres of the voxels, in no particular order.
    fn centres(&self) -> impl Iterator<Item = Vec3> + '_ {
        self.keys.iter().map(|&k| {
            let c = |shift: u32| ((k >> shift) & AXIS_MASK) as i64 - AXIS_OFFSET;
            let [x, y, z] = [c(2 * AXIS_BITS), c(AXIS_BITS), c(0)].map(|i| (i as f64 + 0.5) * self.voxel_m);
            Vec3::new(x, y, z)
        })
    }

    /// Adds `other`'s voxels, moved by `this_from_other`, each by its centre (`None`: the same frame,
    /// keys copied as they are).
    fn extend_moved(&mut self, other: &VoxelKeys, this_from_other: Option<&Se3>) {
        match this_from_other {
            None if other.voxel_m == self.voxel_m => self.keys.extend(other.keys.iter().copied()),
            _ => {
                let moved = this_from_other.copied().unwrap_or_else(Se3::identity);
                for c in other.centres() {
                    self.mark(&moved.transform_point(&c));
                }
            }
        }
    }

    fn sorted(&self) -> Vec<u64> {
        let mut k: Vec<u64> = self.keys.iter().copied().collect();
        k.sort_unstable();
        k
    }

    fn from_keys(voxel_m: f64, keys: &[u64], what: &str) -> Result<Self, SlamError> {
        if !(voxel_m.is_finite() && voxel_m > 0.0) {
            return Err(SlamError::model("surface voxels", format!("{what}: voxel side {voxel_m} m (must be > 0)")));
        }
        if let Some(k) = keys.iter().find(|&&k| k >> (3 * AXIS_BITS) != 0) {
            return Err(SlamError::model("surface voxels", format!("{what}: voxel key {k:#x} is out of range")));
        }
        Ok(Self { voxel_m, keys: keys.iter().copied().collect() })
    }

    /// Bytes the set holds: its capacity in keys plus one control byte each (the standard hash
    /// table's layout).
    fn memory_bytes(&self) -> usize {
        self.keys.capacity() * (size_of::<u64>() + 1)
    }
}

/// The valid depths of every `stride`-th pixel of every `stride`-th row of a `width`-wide frame, as
/// (column, row, depth in metres).
fn sampled_depths(
    depth_m: &[f32],
    width: u32,
    stride: usize,
    depth_max_m: f32,
) -> impl Iterator<Item = (usize, usize, f32)> + '_ {
    let w = (width as usize).max(1);
    depth_m.chunks_exact(w).enumerate().step_by(stride).flat_map(move |(row, line)| {
        line.iter()
            .enumerate()
            .step_by(stride)
            .filter(move |(_, d)| is_valid_depth(**d, depth_max_m))
            .map(move |(col, &d)| (col, row, d))
    })
}

/// A submap's surface voxels of side `voxel_m` and, when recorded, the voxels of side
/// `free_voxel_m` its frames saw through, in its mapped frame.
#[derive(Clone, Debug, PartialEq)]
pub struct SurfaceVoxels {
    surface: VoxelKeys,
    free: Option<VoxelKeys>,
}

impl SurfaceVoxels {
    /// An empty set of surface voxels of side `voxel_m` (> 0), recording no free space.
    pub fn new(voxel_m: f64) -> Self {
        Self { surface: VoxelKeys::new(voxel_m), free: None }
    }

    /// The same, also recording free space in voxels of side `free_voxel_m` (none when not > 0).
    pub fn with_free_space(mut self, free_voxel_m: f64) -> Self {
        self.free = (free_voxel_m > 0.0).then(|| VoxelKeys::new(free_voxel_m));
        self
    }

    /// The surface voxel side, metres.
    pub fn voxel_m(&self) -> f64 {
        self.surface.voxel_m
    }

    /// The free-space voxel side, metres, when free space is recorded.
    pub fn free_voxel_m(&self) -> Option<f64> {
        self.free.as_ref().map(|f| f.voxel_m)
    }

    /// Number of marked surface voxels.
    pub fn len(&self) -> usize {
        self.surface.keys.len()
    }

    /// No surface voxel marked.
    pub fn is_empty(&self) -> bool {
        self.surface.keys.is_empty()
    }

    /// Number of free-space voxels (0 when not recorded).
    pub fn free_len(&self) -> usize {
        self.free.as_ref().map_or(0, |f| f.keys.len())
    }

    /// Bytes both sets hold.
    pub fn memory_bytes(&self) -> usize {
        self.surface.memory_bytes() + self.free.as_ref().map_or(0, VoxelKeys::memory_bytes)
    }

    /// Marks the surface voxel holding `p`.
    pub fn mark(&mut self, p: &Vec3) {
        self.surface.mark(p);
    }

    /// Marks the depth points of a `width`-wide frame seen from `mapped_from_cam`: every
    /// `stride`-th pixel of every `stride`-th row with valid depth (below `depth_max_m`).
    pub fn mark_frame(
        &mut self,
        depth_m: &[f32],
        width: u32,
        cam: &PinholeCamera,
        mapped_from_cam: &Se3,
        depth_max_m: f32,
    ) {
        let stride = (width / SAMPLED_COLUMNS).max(1) as usize;
        for (col, row, d) in sampled_depths(depth_m, width, stride, depth_max_m) {
            let p = cam.backproject(col as f64, row as f64, d as f64);
            self.mark(&mapped_from_cam.transform_point(&p));
        }
    }

    /// Marks the free-space voxels the rays of a frame's sampled pixels (about
    /// [`FREE_SPACE_COLUMNS`] columns) cross more than `margin_m` plus a voxel diagonal in front of
    /// their measured depth, so that a whole marked voxel lies at least `margin_m` in front of what
    /// the ray measured. Nothing without free-space voxels.
    pub fn mark_free_space(
        &mut self,
        depth_m: &[f32],
        width: u32,
        cam: &PinholeCamera,
        mapped_from_cam: &Se3,
        depth_max_m: f32,
        margin_m: f64,
    ) {
        let Some(free) = &mut self.free else { return };
        let stride = (width / FREE_SPACE_COLUMNS).max(1) as usize;
        let step_m = 0.5 * free.voxel_m;
        let keep_off_m = margin_m + free.voxel_m * 3f64.sqrt();
        let origin = mapped_from_cam.translation;
        for (col, row, d) in sampled_depths(depth_m, width, stride, depth_max_m) {
            let ray = cam.backproject(col as f64, row as f64, 1.0);
            let norm = ray.norm();
            let dir = mapped_from_cam.transform_vector(&(ray / norm));
            let end_m = d as f64 * norm - keep_off_m;
            let mut last = None;
            let mut t = 0.5 * step_m;
            while t < end_m {
                let k = free.key_of(&(origin + dir * t));
                if k.is_some() && k != last {
                    free.keys.extend(k);
                    last = k;
                }
                t += step_m;
            }
        }
    }

    /// Whether a surface voxel within one voxel of `p` (its own or one of the 26 around it) is marked.
    pub fn near(&self, p: [f32; 3]) -> bool {
        let Some(i) = self.surface.index(p.map(f64::from)) else { return false };
        (-1..=1).any(|dx| {
            (-1..=1).any(|dy| {
                (-1..=1).any(|dz| self.surface.keys.contains(&VoxelKeys::key([i[0] + dx, i[1] + dy, i[2] + dz])))
            })
        })
    }

    /// Whether `p` lies in a free-space voxel (false when none are recorded).
    pub fn seen_free(&self, p: [f32; 3]) -> bool {
        self.free.as_ref().is_some_and(|f| f.contains(p))
    }

    /// Marks `other`'s voxels too, moved into this set's frame by `this_from_other`, each voxel by its
    /// centre (`None`: the same frame, keys copied as they are). With `free_space` its free space is
    /// taken too, in `other`'s voxel side when this set records none yet.
    pub fn mark_moved(&mut self, other: &SurfaceVoxels, this_from_other: Option<&Se3>, free_space: bool) {
        self.surface.extend_moved(&other.surface, this_from_other);
        if let Some(of) = other.free.as_ref().filter(|_| free_space) {
            self.free.get_or_insert_with(|| VoxelKeys::new(of.voxel_m)).extend_moved(of, this_from_other);
        }
    }

    /// The marked surface keys, sorted (the saved form: the same set always writes the same bytes).
    pub fn sorted_keys(&self) -> Vec<u64> {
        self.surface.sorted()
    }

    /// The free-space keys, sorted, when recorded.
    pub fn sorted_free_keys(&self) -> Option<Vec<u64>> {
        self.free.as_ref().map(VoxelKeys::sorted)
    }

    /// A set from saved keys; `what` names the source in errors.
    pub fn from_keys(voxel_m: f64, keys: &[u64], what: &str) -> Result<Self, SlamError> {
        Ok(Self { surface: VoxelKeys::from_keys(voxel_m, keys, what)?, free: None })
    }

    /// The same set with saved free-space keys of side `free_voxel_m`.
    pub fn with_free_keys(mut self, free_voxel_m: f64, keys: &[u64], what: &str) -> Result<Self, SlamError> {
        self.free = Some(VoxelKeys::from_keys(free_voxel_m, keys, what)?);
        Ok(self)
    }
}

/// Tensor names of set `i` in a safetensors file (docs/formats.md §Run folder).
fn tensor_names(i: usize) -> (String, String) {
    (format!("surface_voxels.{i}.keys"), format!("surface_voxels.{i}.voxel_m"))
}

/// Tensor names of set `i`'s free-space voxels.
fn free_tensor_names(i: usize) -> (String, String) {
    (format!("surface_voxels.{i}.free_keys"), format!("surface_voxels.{i}.free_voxel_m"))
}

/// The sets (`None` where a submap has none) as safetensors tensors: per set `i` its sorted keys
/// (`surface_voxels.I.keys`, U64) and its voxel side (`surface_voxels.I.voxel_m`, F64, one value),
/// and when free space is recorded the same for it (`surface_voxels.I.free_keys`,
/// `surface_voxels.I.free_voxel_m`).
pub fn to_tensors(sets: &[Option<&SurfaceVoxels>]) -> Vec<(String, safetensors::Dtype, Vec<usize>, Vec<u8>)> {
    let mut out = Vec::new();
    for (i, set) in sets.iter().enumerate() {
        let Some(set) = set else { continue };
        let (keys_name, side_name) = tensor_names(i);
        let mut push = |keys_name: String, side_name: String, keys: Vec<u64>, side_m: f64| {
            let bytes = keys.iter().flat_map(|k| k.to_le_bytes()).collect();
            out.push((keys_name, safetensors::Dtype::U64, vec![keys.len()], bytes));
            out.push((side_name, safetensors::Dtype::F64, vec![1], side_m.to_le_bytes().to_vec()));
        };
        push(keys_name, side_name, set.sorted_keys(), set.voxel_m());
        if let (Some(keys), Some(side_m)) = (set.sorted_free_keys(), set.free_voxel_m()) {
            let (keys_name, side_name) = free_tensor_names(i);
            push(keys_name, side_name, keys, side_m);
        }
    }
    out
}

/// Reads `count` sets written by [`to_tensors`] from `st` (`None` for a set not there); errors name
/// `path`.
pub fn from_tensors(
    st: &safetensors::SafeTensors<'_>,
    count: usize,
    path: &std::path::Path,
) -> Result<Vec<Option<SurfaceVoxels>>, SlamError> {
    let what = path.display().to_string();
    let bad = |msg: String| SlamError::model("surface voxels", format!("{what}: {msg}"));
    // One key list and its voxel side; `None` when the keys are not there.
    let read = |(keys_name, side_name): (String, String)| -> Result<Option<(f64, Vec<u64>, String)>, SlamError> {
        let Ok(keys) = st.tensor(&keys_name) else { return Ok(None) };
        let side = st.tensor(&side_name).map_err(|e| bad(format!("tensor `{side_name}`: {e}")))?;
        if keys.dtype() != safetensors::Dtype::U64 || keys.shape().len() != 1 {
            return Err(bad(format!("tensor `{keys_name}`: {:?} {:?}, expected U64 [n]", keys.dtype(), keys.shape())));
        }
        if side.dtype() != safetensors::Dtype::F64 || side.shape() != [1] {
            return Err(bad(format!("tensor `{side_name}`: {:?} {:?}, expected F64 [1]", side.dtype(), side.shape())));
        }
        let mut b = [0u8; 8];
        b.copy_from_slice(side.data());
        let k: Vec<u64> = keys
            .data()
            .chunks_exact(8)
            .map(|c| u64::from_le_bytes([c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]]))
            .collect();
        Ok(Some((f64::from_le_bytes(b), k, format!("{what}: `{keys_name}`"))))
    };
    (0..count)
        .map(|i| {
            let Some((side_m, keys, name)) = read(tensor_names(i))? else { return Ok(None) };
            let set = SurfaceVoxels::from_keys(side_m, &keys, &name)?;
            match read(free_tensor_names(i))? {
                Some((side_m, keys, name)) => set.with_free_keys(side_m, &keys, &name).map(Some),
                None => Ok(Some(set)),
            }
        })
        .collect()
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use s3slam_math::So3;

    #[test]
    fn moved_marks_land_on_the_voxel_of_their_moved_centre() {
        let mut other = SurfaceVoxels::new(0.05);
        for p in [Vec3::new(1.23, -4.56, 0.01), Vec3::new(-0.2, 0.0, 3.0), Vec3::new(7.0, 7.0, -7.0)] {
            other.mark(&p);
        }
        let mut copy = SurfaceVoxels::new(0.05);
        copy.mark_moved(&other, None, true);
        assert_eq!(copy, other);
        let t = Se3::new(So3::exp(&Vec3::new(0.1, -0.2, 0.7)), Vec3::new(0.3, -1.2, 0.05));
        let mut moved = SurfaceVoxels::new(0.05);
        moved.mark_moved(&other, Some(&t), true);
        assert_eq!(moved.len(), other.len());
        for c in other.surface.centres() {
            let m = t.transform_point(&c);
            assert!(moved.near([m.x as f32, m.y as f32, m.z as f32]));
            // The voxel centre itself is marked, not only a neighbour.
            let i = moved.surface.index([m.x, m.y, m.z]).unwrap();
            assert!(moved.surface.keys.contains(&VoxelKeys::key(i)));
        }
        // Centres decode to the voxel they came from.
        for c in other.surface.centres() {
            let i = other.surface.index([c.x, c.y, c.z]).unwrap();
            assert!(other.surface.keys.contains(&VoxelKeys::key(i)));
        }
    }

    #[test]
    fn marked_points_are_near_themselves_and_their_neighbours_only() {
        let mut s = SurfaceVoxels::new(0.05);
        let p = Vec3::new(1.23, -4.56, 0.01);
        s.mark(&p);
        s.mark(&p);
        assert_eq!(s.len(), 1);
        let f = |x: f64, y: f64, z: f64| [x as f32, y as f32, z as f32];
        assert!(s.near(f(1.23, -4.56, 0.01)));
        // The voxel is [1.20, 1.25) × [-4.60, -4.55) × [0.00, 0.05): one voxel beyond each face is near,
        // two are not.
        assert!(s.near(f(1.16, -4.56, 0.01)) && s.near(f(1.29, -4.56, 0.01)));
        assert!(!s.near(f(1.14, -4.56, 0.01)) && !s.near(f(1.31, -4.56, 0.01)));
        assert!(s.near(f(1.23, -4.64, -0.04)) && !s.near(f(1.23, -4.56, 0.11)));
        assert!(!s.near([f32::NAN, 0.0, 0.0]) && !s.near([1e9, 0.0, 0.0]));
    }

    #[test]
    fn keys_round_trip_and_bad_ones_are_errors() {
        let mut s = SurfaceVoxels::new(0.1);
        for p in [Vec3::new(-3.0, 2.0, 0.5), Vec3::new(1e4, -1e4, 7.0), Vec3::new(0.0, 0.0, 0.0)] {
            s.mark(&p);
        }
        let keys = s.sorted_keys();
        assert!(keys.windows(2).all(|w| w[0] < w[1]));
        assert_eq!(SurfaceVoxels::from_keys(0.1, &keys, "t").unwrap(), s);
        assert!(SurfaceVoxels::from_keys(0.0, &keys, "t").unwrap_err().to_string().contains("voxel side"));
        assert!(SurfaceVoxels::from_keys(0.1, &[u64::MAX], "t").unwrap_err().to_string().contains("out of range"));
    }

    /// Sets written as tensors read back equal, `None` stays `None`, and a wrong dtype names the tensor.
    #[test]
    fn sets_round_trip_through_safetensors() {
        let mut a = SurfaceVoxels::new(0.05).with_free_space(0.1);
        a.mark(&Vec3::new(1.0, 2.0, 3.0));
        a.mark(&Vec3::new(-1.0, 0.0, 0.5));
        let cam = PinholeCamera { width: 32, height: 24, fx: 26.0, fy: 26.0, cx: 15.5, cy: 11.5 };
        a.mark_free_space(&[2.0; 32 * 24], 32, &cam, &Se3::identity(), 10.0, 0.1);
        assert!(a.free_len() > 0);
        let b = SurfaceVoxels::new(0.1);
        let tensors = to_tensors(&[Some(&a), None, Some(&b)]);
        let views: Vec<(String, safetensors::tensor::TensorView<'_>)> = tensors
            .iter()
            .map(|(n, dt, shape, bytes)| {
                (n.clone(), safetensors::tensor::TensorView::new(*dt, shape.clone(), bytes).unwrap())
            })
            .collect();
        let bytes = safetensors::serialize(views, None).unwrap();
        let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
        let path = std::path::Path::new("x.safetensors");
        let back = from_tensors(&st, 4, path).unwrap();
        assert_eq!(back, vec![Some(a), None, Some(b), None]);

        let wrong = [0u8; 8];
        let views = vec![
            (
                "surface_voxels.0.keys".to_string(),
                safetensors::tensor::TensorView::new(safetensors::Dtype::F64, vec![1], &wrong).unwrap(),
            ),
            (
                "surface_voxels.0.voxel_m".to_string(),
                safetensors::tensor::TensorView::new(safetensors::Dtype::F64, vec![1], &wrong).unwrap(),
            ),
        ];
        let bytes = safetensors::serialize(views, None).unwrap();
        let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
        let e = from_tensors(&st, 1, path).unwrap_err().to_string();
        assert!(e.contains("x.safetensors") && e.contains("surface_voxels.0.keys"), "{e}");
    }

    /// The point at depth `d` of pixel (`u`, `v`) of `cam` posed at `mapped_from_cam`.
    fn pixel_point(cam: &PinholeCamera, mapped_from_cam: &Se3, u: f64, v: f64, d: f64) -> [f32; 3] {
        let q = mapped_from_cam.transform_point(&cam.backproject(u, v, d));
        [q.x as f32, q.y as f32, q.z as f32]
    }

    /// A frame of a wall 3 m ahead marks as free space only whole voxels at least the margin in front
    /// of the wall, along the rays of its pixels with depth.
    #[test]
    fn a_frame_marks_the_free_space_in_front_of_what_it_measured() {
        let cam = PinholeCamera { width: 320, height: 240, fx: 262.5, fy: 262.5, cx: 159.5, cy: 119.5 };
        let (wall_m, margin_m, side_m) = (3.0, 0.1, 0.1);
        let pose = Se3::new(So3::exp(&Vec3::new(0.1, -0.4, 0.2)), Vec3::new(1.0, 0.5, -1.0));
        let mut depth = vec![wall_m as f32; 320 * 240];
        // The left half has no depth: nothing is known there.
        for row in depth.chunks_exact_mut(320) {
            row[..160].fill(0.0);
        }
        let mut s = SurfaceVoxels::new(0.05).with_free_space(side_m);
        s.mark_free_space(&depth, 320, &cam, &pose, 10.0, margin_m);
        assert!(s.free_len() > 1000, "{}", s.free_len());
        let free = s.free.as_ref().unwrap();
        let cam_from_mapped = pose.inverse();
        for c in free.centres() {
            for corner in 0..8 {
                let offset = |bit: u32| if corner >> bit & 1 == 1 { 0.5 * side_m } else { -0.5 * side_m };
                let q = cam_from_mapped.transform_point(&(c + Vec3::new(offset(0), offset(1), offset(2))));
                assert!(q.z < wall_m - margin_m, "a free voxel reaches {} m of the {wall_m} m wall", q.z);
            }
        }
        let at = |u: f64, v: f64, d: f64| pixel_point(&cam, &pose, u, v, d);
        for (u, v) in [(200.0, 30.0), (240.5, 119.5), (310.0, 230.0)] {
            assert!(s.seen_free(at(u, v, 1.5)), "({u}, {v}) halfway to the wall");
            assert!(!s.seen_free(at(u, v, 2.95)) && !s.seen_free(at(u, v, 3.3)), "({u}, {v}) at or behind the wall");
        }
        assert!(!s.seen_free(at(60.0, 119.5, 1.5)), "no depth, no free space");
        // Marking free space marks no surface, and a set without free space records none.
        assert!(s.is_empty());
        let mut none = SurfaceVoxels::new(0.05);
        none.mark_free_space(&depth, 320, &cam, &pose, 10.0, margin_m);
        assert_eq!((none.free_len(), none.seen_free(at(240.5, 119.5, 1.5))), (0, false));
        // A union takes the free space with the surfaces, moved.
        let mut union = SurfaceVoxels::new(0.05);
        union.mark_moved(&s, None, true);
        assert_eq!((union.free_voxel_m(), union.free_len()), (Some(side_m), s.free_len()));
        assert!(union.seen_free(at(240.5, 119.5, 1.5)));
        let mut surfaces_only = SurfaceVoxels::new(0.05);
        surfaces_only.mark_moved(&s, None, false);
        assert_eq!(surfaces_only.free_voxel_m(), None);
    }

    /// A frame of a wall 2 m ahead marks the wall's voxels under the frame's pose and nothing off it.
    #[test]
    fn a_frame_marks_the_surface_it_measured() {
        let cam = PinholeCamera { width: 320, height: 240, fx: 262.5, fy: 262.5, cx: 159.5, cy: 119.5 };
        let mut depth = vec![2.0f32; 320 * 240];
        depth[0] = 0.0;
        depth[2] = f32::NAN;
        let pose = Se3::new(So3::exp(&Vec3::new(0.0, 0.3, 0.0)), Vec3::new(1.0, 0.0, -1.0));
        let mut s = SurfaceVoxels::new(0.05);
        s.mark_frame(&depth, 320, &cam, &pose, 10.0);
        assert!(!s.is_empty());
        let on_wall = |u: f64, v: f64, d: f64| pixel_point(&cam, &pose, u, v, d);
        for (u, v) in [(10.0, 10.0), (159.5, 119.5), (300.0, 230.0)] {
            assert!(s.near(on_wall(u, v, 2.0)), "({u}, {v})");
            assert!(!s.near(on_wall(u, v, 2.3)) && !s.near(on_wall(u, v, 1.7)), "({u}, {v}) off the wall");
        }
        // Depth beyond the limit marks nothing.
        let mut far = SurfaceVoxels::new(0.05);
        far.mark_frame(&depth, 320, &cam, &pose, 1.5);
        assert!(far.is_empty());
    }
}
