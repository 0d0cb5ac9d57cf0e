//! The meshing grid over the scene box (docs/model.md §Meshing): corner `(i, j, k)` sits at
//! `min + (i, j, k)·voxel`, cell `(i, j, k)` spans corners `(i..=i+1, …)`. Marching cubes and the
//! observed-cell bitmap share this one definition so their cells line up exactly.

use crate::MeshError;
use s3slam_math::Aabb;

/// Largest number of cells along one axis: keeps every corner index, edge key and per-slab buffer
/// within `u32`/`u64` arithmetic with room to spare.
pub const MAX_CELLS_PER_AXIS: usize = 1 << 16;

/// A regular grid of cubic cells covering a box (the last cell may stick out past `max`).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct MeshGrid {
    /// Corner (0, 0, 0), in metres (the box's `min`).
    pub origin_m: [f64; 3],
    /// Cell side, in metres.
    pub voxel_size_m: f64,
    /// Number of cells along x, y, z (corners are one more).
    pub cells: [usize; 3],
}

impl MeshGrid {
    /// The grid of `voxel_size_m` cells covering `bounds`: `ceil(size / voxel)` cells per axis, at
    /// least one. Rejects a non-finite or inverted box, a non-positive or non-finite voxel size, and
    /// grids past [`MAX_CELLS_PER_AXIS`].
    pub fn new(bounds: &Aabb, voxel_size_m: f64) -> Result<Self, MeshError> {
        if !bounds.is_valid() {
            return Err(MeshError::InvalidMeshing(format!(
                "box min {:?} max {:?} is not finite with min <= max",
                bounds.min.as_slice(),
                bounds.max.as_slice()
            )));
        }
        if !(voxel_size_m.is_finite() && voxel_size_m > 0.0) {
            return Err(MeshError::InvalidMeshing(format!("voxel_size_m = {voxel_size_m} must be finite and > 0")));
        }
        let size = bounds.size();
        let mut cells = [0usize; 3];
        for a in 0..3 {
            // The small slack keeps 6.0 / 0.02 = 299.99999999999994 at 300 cells, not 301.
            let n = (size[a] / voxel_size_m - 1e-9).ceil().max(1.0);
            if n > MAX_CELLS_PER_AXIS as f64 {
                return Err(MeshError::InvalidMeshing(format!(
                    "{n} cells along axis {a} (box side {} m at voxel {voxel_size_m} m) exceeds {MAX_CELLS_PER_AXIS}",
                    size[a]
                )));
            }
            cells[a] = n as usize;
        }
        Ok(Self { origin_m: [bounds.min.x, bounds.min.y, bounds.min.z], voxel_size_m, cells })
    }

    /// Number of corners along each axis.
    pub fn corners(&self) -> [usize; 3] {
        self.cells.map(|n| n + 1)
    }

    /// Total number of cells.
    pub fn num_cells(&self) -> usize {
        self.cells.iter().product()
    }

    /// Position of corner `(i, j, k)`, in metres.
    pub fn corner_m(&self, ijk: [usize; 3]) -> [f64; 3] {
        std::array::from_fn(|a| self.origin_m[a] + ijk[a] as f64 * self.voxel_size_m)
    }

    /// Centre of cell `(i, j, k)`, in metres.
    pub fn cell_center_m(&self, ijk: [usize; 3]) -> [f64; 3] {
        std::array::from_fn(|a| self.origin_m[a] + (ijk[a] as f64 + 0.5) * self.voxel_size_m)
    }

    /// The cell containing `p_world` (half-open cells), or `None` outside the grid or for NaN.
    pub fn cell_of(&self, p_world: [f64; 3]) -> Option<[usize; 3]> {
        let mut ijk = [0usize; 3];
        let inv = 1.0 / self.voxel_size_m;
        for a in 0..3 {
            let x = ((p_world[a] - self.origin_m[a]) * inv).floor();
            if !(x >= 0.0 && x < self.cells[a] as f64) {
                return None;
            }
            ijk[a] = x as usize;
        }
        Some(ijk)
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use s3slam_math::Vec3;

    #[test]
    fn cell_counts_and_positions() {
        let g = MeshGrid::new(&Aabb::new(Vec3::new(-3.0, -3.0, -3.0), Vec3::new(3.0, 3.0, 3.0)), 0.02).unwrap();
        assert_eq!(g.cells, [300, 300, 300]);
        let g = MeshGrid::new(&Aabb::new(Vec3::new(0.0, 0.0, 0.0), Vec3::new(1.0, 0.05, 0.0)), 0.02).unwrap();
        assert_eq!(g.cells, [50, 3, 1]);
        assert_eq!(g.corner_m([1, 2, 0]), [0.02, 0.04, 0.0]);
        assert_eq!(g.cell_of([0.031, 0.0, 0.0]), Some([1, 0, 0]));
        assert_eq!(g.cell_of([g.cell_center_m([7, 2, 0])[0], 0.045, 0.01]), Some([7, 2, 0]));
        assert_eq!(g.cell_of([-0.001, 0.0, 0.0]), None);
        assert_eq!(g.cell_of([f64::NAN, 0.0, 0.0]), None);
    }

    #[test]
    fn rejects_bad_grids() {
        let b = Aabb::cube(Vec3::zeros(), 1.0);
        for v in [0.0, -0.1, f64::NAN, f64::INFINITY] {
            assert!(matches!(MeshGrid::new(&b, v), Err(MeshError::InvalidMeshing(_))), "voxel {v}");
        }
        let inverted = Aabb::new(Vec3::new(1.0, 0.0, 0.0), Vec3::new(0.0, 1.0, 1.0));
        assert!(MeshGrid::new(&inverted, 0.1).is_err());
        assert!(MeshGrid::new(&Aabb::empty(), 0.1).is_err());
        assert!(MeshGrid::new(&b, 1e-6).is_err());
    }
}
