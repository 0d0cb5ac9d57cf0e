//! The voxels where some frame measured a surface (docs/model.md §Meshing, step 2): every mapped
//! frame's depth points, a few per voxel, marked in its submap's mapped frame. Meshing visits the
//! cells within one voxel of a marked one besides the keyframes' cells, since the frames between
//! keyframes measure surfaces no keyframe sees (the floor scene has 55 keyframes for 2 000 frames).
//! With `mesh.measured_surfaces_only` it visits only those, so surfaces the field grew where no frame
//! measured anything (a second floor under the real one, sheets past the edges of what was seen) are
//! not meshed. Not in the paper.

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

/// A set of surface voxels of side `voxel_m`, in one submap's mapped frame.
#[derive(Clone, Debug, PartialEq)]
pub struct SurfaceVoxels {
    voxel_m: f64,
    keys: HashSet<u64, BuildHasherDefault<KeyHasher>>,
}

impl SurfaceVoxels {
    /// An empty set of voxels of side `voxel_m` (> 0).
    pub fn new(voxel_m: f64) -> Self {
        Self { voxel_m, keys: HashSet::default() }
    }

    /// The voxel side, metres.
    pub fn voxel_m(&self) -> f64 {
        self.voxel_m
    }

    /// Number of marked voxels.
    pub fn len(&self) -> usize {
        self.keys.len()
    }

    /// No voxel marked.
    pub fn is_empty(&self) -> bool {
        self.keys.is_empty()
    }

    /// Bytes the set holds: its capacity in keys plus one control byte each (the standard hash
    /// table's layout).
    pub fn memory_bytes(&self) -> usize {
        self.keys.capacity() * (size_of::<u64>() + 1)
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

    /// Marks the voxel holding `p`.
    pub fn mark(&mut self, p: &Vec3) {
        if let Some(i) = self.index([p.x, p.y, p.z]) {
            self.keys.insert(Self::key(i));
        }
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
        let w = width as usize;
        for (row, line) in depth_m.chunks_exact(w.max(1)).enumerate().step_by(stride) {
            for (col, &d) in line.iter().enumerate().step_by(stride) {
                if is_valid_depth(d, depth_max_m) {
                    let p = cam.backproject(col as f64, row as f64, d as f64);
                    self.mark(&mapped_from_cam.transform_point(&p));
                }
            }
        }
    }

    /// Whether a voxel within one voxel of `p` (its own or one of the 26 around it) is marked.
    pub fn near(&self, p: [f32; 3]) -> bool {
        let Some(i) = self.index(p.map(f64::from)) else { return false };
        (-1..=1).any(|dx| {
            (-1..=1).any(|dy| (-1..=1).any(|dz| self.keys.contains(&Self::key([i[0] + dx, i[1] + dy, i[2] + dz]))))
        })
    }

    /// The centres of the marked voxels, in no particular order.
    fn centres(&self) -> impl Iterator<Item = Vec3> + '_ {
        self.keys.iter().map(|&k| {
            let c = |shift: u32| ((k >> shift) & AXIS_MASK) as i64 - AXIS_OFFSET;
            let [x, y, z] = [c(2 * AXIS_BITS), c(AXIS_BITS), c(0)].map(|i| (i as f64 + 0.5) * self.voxel_m);
            Vec3::new(x, y, z)
        })
    }

    /// Marks `other`'s voxels too, moved into this set's frame by `this_from_other`, each voxel by its
    /// centre (`None`: the same frame, keys copied as they are).
    pub fn mark_moved(&mut self, other: &SurfaceVoxels, this_from_other: Option<&Se3>) {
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

    /// The marked keys, sorted (the saved form: the same set always writes the same bytes).
    pub fn sorted_keys(&self) -> Vec<u64> {
        let mut k: Vec<u64> = self.keys.iter().copied().collect();
        k.sort_unstable();
        k
    }

    /// A set from saved keys; `what` names the source in errors.
    pub fn from_keys(voxel_m: f64, keys: &[u64], what: &str) -> Result<Self, SlamError> {
        if !(voxel_m.is_finite() && voxel_m > 0.0) {
            return Err(SlamError::model("surface voxels", format!("{what}: voxel side {voxel_m} m (must be > 0)")));
        }
        if let Some(k) = keys.iter().find(|&&k| k >> (3 * AXIS_BITS) != 0) {
            return Err(SlamError::model("surface voxels", format!("{what}: voxel key {k:#x} is out of range")));
        }
        Ok(Self { voxel_m, keys: keys.iter().copied().collect() })
    }
}

/// Tensor names of set `i` in a safetensors file (docs/formats.md §Run folder).
fn tensor_names(i: usize) -> (String, String) {
    (format!("surface_voxels.{i}.keys"), format!("surface_voxels.{i}.voxel_m"))
}

/// The sets (`None` where a submap has none) as safetensors tensors: per set `i` its sorted keys
/// (`surface_voxels.I.keys`, U64) and its voxel side (`surface_voxels.I.voxel_m`, F64, one value).
pub fn to_tensors(sets: &[Option<&SurfaceVoxels>]) -> Vec<(String, safetensors::Dtype, Vec<usize>, Vec<u8>)> {
    let mut out = Vec::new();
    for (i, set) in sets.iter().enumerate() {
        let Some(set) = set else { continue };
        let (keys_name, side_name) = tensor_names(i);
        let keys = set.sorted_keys();
        let bytes = keys.iter().flat_map(|k| k.to_le_bytes()).collect();
        out.push((keys_name, safetensors::Dtype::U64, vec![keys.len()], bytes));
        out.push((side_name, safetensors::Dtype::F64, vec![1], set.voxel_m.to_le_bytes().to_vec()));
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
    (0..count)
        .map(|i| {
            let (keys_name, side_name) = tensor_names(i);
            let Ok(keys) = st.tensor(&keys_name) else { return Ok(None) };
            let side = st.tensor(&side_name).map_err(|e| bad(format!("tensor `{side_name}`: {e}")))?;
            if keys.dtype() != safetensors::Dtype::U64 || keys.shape().len() != 1 {
                return Err(bad(format!(
                    "tensor `{keys_name}`: {:?} {:?}, expected U64 [n]",
                    keys.dtype(),
                    keys.shape()
                )));
            }
            if side.dtype() != safetensors::Dtype::F64 || side.shape() != [1] {
                return Err(bad(format!(
                    "tensor `{side_name}`: {:?} {:?}, expected F64 [1]",
                    side.dtype(),
                    side.shape()
                )));
            }
            let mut b = [0u8; 8];
            b.copy_from_slice(side.data());
            let k: Vec<u64> = keys
                .data()
                .chunks_exact(8)
                .map(|c| u64::from_le_bytes([c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]]))
                .collect();
            SurfaceVoxels::from_keys(f64::from_le_bytes(b), &k, &format!("{what}: `{keys_name}`")).map(Some)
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
        copy.mark_moved(&other, None);
        assert_eq!(copy, other);
        let t = Se3::new(So3::exp(&Vec3::new(0.1, -0.2, 0.7)), Vec3::new(0.3, -1.2, 0.05));
        let mut moved = SurfaceVoxels::new(0.05);
        moved.mark_moved(&other, Some(&t));
        assert_eq!(moved.len(), other.len());
        for c in other.centres() {
            let m = t.transform_point(&c);
            assert!(moved.near([m.x as f32, m.y as f32, m.z as f32]));
            // The voxel centre itself is marked, not only a neighbour.
            let i = moved.index([m.x, m.y, m.z]).unwrap();
            assert!(moved.keys.contains(&SurfaceVoxels::key(i)));
        }
        // Centres decode to the voxel they came from.
        for c in other.centres() {
            let i = other.index([c.x, c.y, c.z]).unwrap();
            assert!(other.keys.contains(&SurfaceVoxels::key(i)));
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
        let mut a = SurfaceVoxels::new(0.05);
        a.mark(&Vec3::new(1.0, 2.0, 3.0));
        a.mark(&Vec3::new(-1.0, 0.0, 0.5));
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
        let on_wall = |u: f64, v: f64, d: f64| {
            let q = pose.transform_point(&cam.backproject(u, v, d));
            [q.x as f32, q.y as f32, q.z as f32]
        };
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
