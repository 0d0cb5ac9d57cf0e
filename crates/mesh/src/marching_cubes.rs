//! Marching cubes over a batch-evaluated SDF (docs/model.md §Meshing): the zero level set of the field on a
//! regular grid over the scene box, visiting only observed cells, with welded vertices and vertex
//! colours from a batch colour function.
//!
//! The grid is swept in slabs of `chunk_cells` cell layers along z; each slab is cut into
//! `chunk_cells`² tiles along x and y that are meshed in parallel. Memory is one slab of corner
//! values, O(nx·ny·chunk_cells), plus the output. Every needed corner is evaluated exactly once:
//! a slab's top corner plane is carried into the next slab, and tiles of a slab read one shared
//! value array. Vertices live on grid edges (one per crossed edge, keyed by the edge), so the
//! merge, done in fixed tile order, welds tile and slab seams through a small map of seam edges.
//! Output order depends only on the grid and `chunk_cells`, never on the thread count.

use crate::MeshError;
use crate::grid::MeshGrid;
use crate::mc_table::{
    CENTRE_CODE, CaseTable, case_table, corner_offset, edge_lower_corner, face_corner, faces_join_inside,
};
use rayon::prelude::*;
use s3slam_math::{Aabb, TriMesh};
use std::collections::HashMap;

/// Corners per block of the slab's corner array handed to one SDF call (fewer when some are not
/// needed). Large batches keep the neural field efficient; small enough to split over threads.
const SDF_BLOCK: usize = 32 * 1024;
/// Vertices per colour call.
const COLOR_BLOCK: usize = 16 * 1024;
/// Largest `chunk_cells`: a tile's edge map is 12·(n+1)³ bytes (25 MB at 128).
pub const MAX_CHUNK_CELLS: usize = 128;
/// Key of a vertex that no other tile can share.
const NOT_SEAM: u64 = u64::MAX;

/// Batch signed distance: writes `out[i]` = SDF at `points[i]` (metres, negative inside).
pub type SdfBatchFn<'a> = dyn Fn(&[[f32; 3]], &mut [f32]) + Sync + 'a;
/// Observation test of a world point (a cell is meshed when its centre passes).
pub type ObservedFn<'a> = dyn Fn([f32; 3]) -> bool + Sync + 'a;
/// Batch colour: writes `out[i]` = RGB at `points[i]`.
pub type ColorBatchFn<'a> = dyn Fn(&[[f32; 3]], &mut [[u8; 3]]) + Sync + 'a;

/// Settings of mesh extraction.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct MeshingConfig {
    /// Cell side, in metres (docs/model.md §Meshing: 2 cm).
    pub voxel_size_m: f64,
    /// Cells per side of a parallel work unit (and slab thickness), 1..=[`MAX_CHUNK_CELLS`].
    pub chunk_cells: usize,
}

impl Default for MeshingConfig {
    fn default() -> Self {
        Self { voxel_size_m: 0.02, chunk_cells: 32 }
    }
}

impl MeshingConfig {
    /// Checks the chunk size (the voxel size is checked with the box by [`MeshGrid::new`]).
    pub fn validate(&self) -> Result<(), MeshError> {
        if self.chunk_cells == 0 || self.chunk_cells > MAX_CHUNK_CELLS {
            return Err(MeshError::InvalidMeshing(format!(
                "chunk_cells = {} must be in 1..={MAX_CHUNK_CELLS}",
                self.chunk_cells
            )));
        }
        Ok(())
    }
}

/// Counters of one extraction (for timing reports).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct MeshingStats {
    /// Grid cells along x, y, z.
    pub cells: [usize; 3],
    /// Cells whose centre was observed (all cells without an `observed` test).
    pub cells_visited: usize,
    /// Visited cells that produced triangles.
    pub surface_cells: usize,
    /// Points passed to the SDF (each needed corner exactly once).
    pub sdf_evaluations: usize,
    /// Calls of the SDF closure.
    pub sdf_calls: usize,
    /// Points passed to the colour closure (one per vertex when colouring).
    pub color_evaluations: usize,
}

/// Extracts the zero level set of `sdf` over `bounds` (see [`extract_mesh_with_stats`]).
pub fn extract_mesh(
    bounds: &Aabb,
    cfg: &MeshingConfig,
    sdf: &SdfBatchFn<'_>,
    observed: Option<&ObservedFn<'_>>,
    color: Option<&ColorBatchFn<'_>>,
) -> Result<TriMesh, MeshError> {
    extract_mesh_with_stats(bounds, cfg, sdf, observed, color).map(|(mesh, _)| mesh)
}

/// Marching cubes of `sdf` on the grid of `cfg.voxel_size_m` cells covering `bounds`.
///
/// - `sdf(points, out)` writes the signed distance of each point (negative inside, positive in
///   free space). It must be a function of the point alone (the same point gives the same value in
///   any batch). A non-finite value at any corner of a cell skips that cell.
/// - `observed(p)`: a cell is visited only if its centre is observed; unvisited cells produce
///   nothing and their corners are not evaluated unless a visited cell needs them. `None` visits all.
/// - `color(points, out)`: vertex colours, evaluated once per output vertex; `None` leaves
///   `colors` empty.
///
/// The result is watertight wherever the visited cells enclose the surface (each grid edge carries
/// at most one vertex, shared by all cells around it), and faces wind counter-clockwise seen from
/// positive SDF, so normals point into free space. Ambiguous faces are resolved with the asymptotic
/// decider, the same way in both cells that share them.
pub fn extract_mesh_with_stats(
    bounds: &Aabb,
    cfg: &MeshingConfig,
    sdf: &SdfBatchFn<'_>,
    observed: Option<&ObservedFn<'_>>,
    color: Option<&ColorBatchFn<'_>>,
) -> Result<(TriMesh, MeshingStats), MeshError> {
    cfg.validate()?;
    let grid = MeshGrid::new(bounds, cfg.voxel_size_m)?;
    let [nx, ny, nz] = grid.cells;
    let [px, py, _] = grid.corners();
    let plane = px * py;
    let n = cfg.chunk_cells;
    let table = case_table();
    let mut stats = MeshingStats { cells: grid.cells, ..Default::default() };
    let mut mesh = TriMesh::default();
    let mut seam: HashMap<u64, u32> = HashMap::new();
    // Values of the previous slab's top corner plane, and which of them were evaluated.
    let mut carried_values = vec![f32::NAN; plane];
    let mut carried_have = vec![false; plane];

    for z0 in (0..nz).step_by(n) {
        let z1 = (z0 + n).min(nz);
        let tz = z1 - z0;

        let mut visited = vec![true; nx * ny * tz];
        if let Some(observed) = observed {
            visited.par_chunks_mut(nx).enumerate().for_each(|(row, out)| {
                let (z, y) = (z0 + row / ny, row % ny);
                for (x, o) in out.iter_mut().enumerate() {
                    *o = observed(grid.cell_center_m([x, y, z]).map(|c| c as f32));
                }
            });
        }
        stats.cells_visited += visited.iter().filter(|&&v| v).count();

        // Corners some visited cell needs, less those carried from the slab below.
        let mut need = corners_touching(&visited, [nx, ny, tz]);
        need[..plane].iter_mut().zip(&carried_have).for_each(|(n, &have)| *n &= !have);

        let mut values = vec![f32::NAN; plane * (tz + 1)];
        values[..plane].copy_from_slice(&carried_values);
        let (evals, calls) = values
            .par_chunks_mut(SDF_BLOCK)
            .zip(need.par_chunks(SDF_BLOCK))
            .enumerate()
            .map(|(block, (vals, needed))| {
                let mut points = Vec::new();
                let mut slots = Vec::new();
                for (i, _) in needed.iter().enumerate().filter(|(_, m)| **m) {
                    let g = block * SDF_BLOCK + i;
                    let (zl, rest) = (g / plane, g % plane);
                    points.push(grid.corner_m([rest % px, rest / px, z0 + zl]).map(|c| c as f32));
                    slots.push(i);
                }
                if points.is_empty() {
                    return (0, 0);
                }
                let mut out = vec![f32::NAN; points.len()];
                sdf(&points, &mut out);
                for (&i, v) in slots.iter().zip(out) {
                    vals[i] = v;
                }
                (points.len(), 1)
            })
            .reduce(|| (0, 0), |a, b| (a.0 + b.0, a.1 + b.1));
        stats.sdf_evaluations += evals;
        stats.sdf_calls += calls;

        let tiles: Vec<TileRange> = (0..ny)
            .step_by(n)
            .flat_map(|y0| {
                (0..nx).step_by(n).map(move |x0| TileRange {
                    x0,
                    x1: (x0 + n).min(nx),
                    y0,
                    y1: (y0 + n).min(ny),
                    z0,
                    z1,
                })
            })
            .collect();
        let slab = Slab { grid: &grid, table, values: &values, visited: &visited };
        let meshes: Vec<TileMesh> = tiles.par_iter().map(|t| slab.mesh_tile(t)).collect();
        for tile in meshes {
            stats.surface_cells += tile.surface_cells;
            merge_tile(&mut mesh, &mut seam, tile)?;
        }
        // Only edges in the top corner plane (x and y edges at z = z1) can meet later slabs.
        seam.retain(|&key, _| key % 3 != 2 && key / 3 / plane as u64 == z1 as u64);
        carried_values.copy_from_slice(&values[tz * plane..]);
        carried_have.copy_from_slice(&need[tz * plane..]);
    }

    if let Some(color) = color {
        let mut colors = vec![[0u8; 3]; mesh.positions.len()];
        colors
            .par_chunks_mut(COLOR_BLOCK)
            .zip(mesh.positions.par_chunks(COLOR_BLOCK))
            .for_each(|(out, points)| color(points, out));
        stats.color_evaluations = colors.len();
        mesh.colors = colors;
    }
    Ok((mesh, stats))
}

/// For each corner of a block of `dims` cells (index `(z·(ny+1) + y)·(nx+1) + x`): does a visited
/// cell touch it? The 2×2×2 dilation of the cell mask, done as three separable passes (x, y, z),
/// each in parallel over rows.
fn corners_touching(visited: &[bool], dims: [usize; 3]) -> Vec<bool> {
    let [nx, ny, nz] = dims;
    let (px, py) = (nx + 1, ny + 1);
    // Along x: cell rows (z, y) → corner rows.
    let mut along_x = vec![false; nz * ny * px];
    along_x.par_chunks_mut(px).zip(visited.par_chunks(nx)).for_each(|(out, cells)| {
        for (x, o) in out.iter_mut().enumerate() {
            *o = (x > 0 && cells[x - 1]) || (x < nx && cells[x]);
        }
    });
    // Along y: layers of ny rows → layers of ny + 1 rows.
    let mut along_y = vec![false; nz * py * px];
    along_y.par_chunks_mut(py * px).zip(along_x.par_chunks(ny * px)).for_each(|(out, layer)| {
        for (y, row) in out.chunks_mut(px).enumerate() {
            for (x, o) in row.iter_mut().enumerate() {
                *o = (y > 0 && layer[(y - 1) * px + x]) || (y < ny && layer[y * px + x]);
            }
        }
    });
    // Along z: nz layers → nz + 1 layers.
    let plane = py * px;
    let mut out = vec![false; (nz + 1) * plane];
    out.par_chunks_mut(plane).enumerate().for_each(|(z, layer)| {
        for (i, o) in layer.iter_mut().enumerate() {
            *o = (z > 0 && along_y[(z - 1) * plane + i]) || (z < nz && along_y[z * plane + i]);
        }
    });
    out
}

/// Cells `[x0, x1) × [y0, y1) × [z0, z1)` (global cell indices) meshed by one task.
#[derive(Clone, Copy, Debug)]
struct TileRange {
    x0: usize,
    x1: usize,
    y0: usize,
    y1: usize,
    z0: usize,
    z1: usize,
}

/// A cell being meshed: global x, y, slab-local z, its tile, and its corner values.
struct CellAt<'a> {
    t: &'a TileRange,
    /// Corner-local dimensions of the tile.
    local: [usize; 3],
    x: usize,
    y: usize,
    zl: usize,
    v: &'a [f32; 8],
}

/// One tile's triangles over its own vertex list.
#[derive(Default)]
struct TileMesh {
    positions: Vec<[f32; 3]>,
    /// Global edge key of each vertex on the tile's boundary, [`NOT_SEAM`] for interior ones.
    keys: Vec<u64>,
    faces: Vec<[u32; 3]>,
    surface_cells: usize,
}

/// What every tile of a slab reads.
struct Slab<'a> {
    grid: &'a MeshGrid,
    table: &'a CaseTable,
    /// Corner values, slab-local layer `zl` = global `z0 + zl`, index `(zl·py + y)·px + x`.
    values: &'a [f32],
    /// Cell visits, index `(zl·ny + y)·nx + x`.
    visited: &'a [bool],
}

impl Slab<'_> {
    fn mesh_tile(&self, t: &TileRange) -> TileMesh {
        let [nx, ny, _] = self.grid.cells;
        let [px, py, _] = self.grid.corners();
        let tz = t.z1 - t.z0;
        // Corner-local dimensions of the tile; slot of edge (local corner, axis) in `edge_vertex`.
        let local = [t.x1 - t.x0 + 1, t.y1 - t.y0 + 1, tz + 1];
        let mut edge_vertex = vec![u32::MAX; 3 * local[0] * local[1] * local[2]];
        let mut out = TileMesh::default();
        for zl in 0..tz {
            for y in t.y0..t.y1 {
                for x in t.x0..t.x1 {
                    if !self.visited[(zl * ny + y) * nx + x] {
                        continue;
                    }
                    let v: [f32; 8] = std::array::from_fn(|c| {
                        let o = corner_offset(c);
                        self.values[((zl + o[2]) * py + y + o[1]) * px + x + o[0]]
                    });
                    if v.iter().any(|x| !x.is_finite()) {
                        continue;
                    }
                    let case = (0..8).fold(0u8, |acc, c| acc | u8::from(v[c] < 0.0) << c);
                    if case == 0 || case == 255 {
                        continue;
                    }
                    let mut bits = 0usize;
                    for (j, &f) in self.table.ambiguous_faces(case).iter().enumerate() {
                        let f = f as usize;
                        let q =
                            [face_corner(f, 0, 0), face_corner(f, 1, 0), face_corner(f, 1, 1), face_corner(f, 0, 1)];
                        if faces_join_inside(q.map(|c| v[c])) {
                            bits |= 1 << j;
                        }
                    }
                    out.surface_cells += 1;
                    let cell = CellAt { t, local, x, y, zl, v: &v };
                    // Centre vertices of star-triangulated loops (rare: ambiguous faces crossed twice).
                    let mut centres = [0u32; 12];
                    for (k, lp) in self.table.centre_loops(case, bits).enumerate() {
                        let mut sum = [0f64; 3];
                        for &e in lp {
                            let id = self.edge_vertex_id(&cell, e, &mut edge_vertex, &mut out);
                            let p = out.positions[id as usize];
                            (0..3).for_each(|a| sum[a] += f64::from(p[a]));
                        }
                        centres[k] = out.positions.len() as u32;
                        out.positions.push(sum.map(|c| (c / lp.len() as f64) as f32));
                        out.keys.push(NOT_SEAM);
                    }
                    for tri in self.table.triangles(case, bits) {
                        let face = tri.map(|code| match code.checked_sub(CENTRE_CODE) {
                            Some(k) => centres[k as usize],
                            None => self.edge_vertex_id(&cell, code, &mut edge_vertex, &mut out),
                        });
                        out.faces.push(face);
                    }
                }
            }
        }
        out
    }

    /// The tile-local vertex on edge `e` of `cell`, created on first use.
    fn edge_vertex_id(&self, cell: &CellAt, e: u8, edge_vertex: &mut [u32], out: &mut TileMesh) -> u32 {
        let [px, py, _] = self.grid.corners();
        let (t, local) = (cell.t, cell.local);
        let (c, axis) = edge_lower_corner(e as usize);
        let o = corner_offset(c);
        let l = [cell.x - t.x0 + o[0], cell.y - t.y0 + o[1], cell.zl + o[2]];
        let slot = 3 * ((l[2] * local[1] + l[1]) * local[0] + l[0]) + axis;
        if edge_vertex[slot] == u32::MAX {
            edge_vertex[slot] = out.positions.len() as u32;
            let g = [cell.x + o[0], cell.y + o[1], t.z0 + cell.zl + o[2]];
            out.positions.push(self.edge_vertex_position(g, axis, cell.v[c], cell.v[c | 1 << axis]));
            let on_seam = (0..3).filter(|&a| a != axis).any(|a| l[a] == 0 || l[a] == local[a] - 1);
            out.keys.push(if on_seam { ((g[2] * py + g[1]) * px + g[0]) as u64 * 3 + axis as u64 } else { NOT_SEAM });
        }
        edge_vertex[slot]
    }

    /// Linear interpolation of the zero crossing on the edge from corner `g` along `axis`, where
    /// the values are `v0` at `g` and `v1` at the far end (of opposite inside/outside sign). Always
    /// computed from the lower corner, so every tile gets the same bits for a shared edge.
    fn edge_vertex_position(&self, g: [usize; 3], axis: usize, v0: f32, v1: f32) -> [f32; 3] {
        let (v0, v1) = (f64::from(v0), f64::from(v1));
        let t = v0 / (v0 - v1);
        let mut p = self.grid.corner_m(g);
        p[axis] += t * self.grid.voxel_size_m;
        p.map(|c| c as f32)
    }
}

/// Appends a tile, reusing the vertex of every seam edge another tile already created.
fn merge_tile(mesh: &mut TriMesh, seam: &mut HashMap<u64, u32>, tile: TileMesh) -> Result<(), MeshError> {
    if mesh.positions.len() + tile.positions.len() >= u32::MAX as usize {
        return Err(MeshError::InvalidMeshing(format!(
            "more than {} vertices: use a coarser voxel or a smaller box",
            u32::MAX - 1
        )));
    }
    let positions = &mut mesh.positions;
    let remap: Vec<u32> = tile
        .positions
        .iter()
        .zip(&tile.keys)
        .map(|(p, &key)| {
            let fresh = positions.len() as u32;
            let id = if key == NOT_SEAM { fresh } else { *seam.entry(key).or_insert(fresh) };
            if id == fresh {
                positions.push(*p);
            }
            id
        })
        .collect();
    mesh.faces.extend(tile.faces.iter().map(|f| f.map(|i| remap[i as usize])));
    Ok(())
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use s3slam_math::{Rng, Vec3};
    use std::collections::HashMap;

    const CENTER: [f64; 3] = [0.013, -0.007, 0.0041];

    fn sphere_sdf(radius: f64) -> impl Fn(&[[f32; 3]], &mut [f32]) + Sync {
        move |p: &[[f32; 3]], out: &mut [f32]| {
            for (o, q) in out.iter_mut().zip(p) {
                let d = Vec3::new(q[0] as f64 - CENTER[0], q[1] as f64 - CENTER[1], q[2] as f64 - CENTER[2]);
                *o = (d.norm() - radius) as f32;
            }
        }
    }

    /// Torus about z through CENTER: major radius `big`, tube radius `small`.
    fn torus_sdf(big: f64, small: f64) -> impl Fn(&[[f32; 3]], &mut [f32]) + Sync {
        move |p: &[[f32; 3]], out: &mut [f32]| {
            for (o, q) in out.iter_mut().zip(p) {
                let d = [q[0] as f64 - CENTER[0], q[1] as f64 - CENTER[1], q[2] as f64 - CENTER[2]];
                let ring = (d[0] * d[0] + d[1] * d[1]).sqrt() - big;
                *o = ((ring * ring + d[2] * d[2]).sqrt() - small) as f32;
            }
        }
    }

    fn cfg(chunk_cells: usize) -> MeshingConfig {
        MeshingConfig { voxel_size_m: 0.02, chunk_cells }
    }

    fn box_m(half: f64) -> Aabb {
        Aabb::cube(Vec3::zeros(), 2.0 * half)
    }

    /// Undirected edge → number of faces using it; and the check that every directed edge occurs
    /// once (consistent winding).
    fn edge_use(mesh: &TriMesh) -> (HashMap<(u32, u32), usize>, bool) {
        let mut undirected = HashMap::new();
        let mut directed = std::collections::HashSet::new();
        let mut consistent = true;
        for f in &mesh.faces {
            for k in 0..3 {
                let (a, b) = (f[k], f[(k + 1) % 3]);
                *undirected.entry((a.min(b), a.max(b))).or_insert(0) += 1;
                consistent &= directed.insert((a, b));
            }
        }
        (undirected, consistent)
    }

    /// Closed, consistently wound 2-manifold edges; returns the Euler characteristic V − E + F.
    fn assert_watertight(mesh: &TriMesh) -> i64 {
        assert!(mesh.validate().is_ok());
        assert!(!mesh.faces.is_empty());
        let (edges, consistent) = edge_use(mesh);
        let bad = edges.values().filter(|&&n| n != 2).count();
        assert_eq!(bad, 0, "{bad} of {} edges not shared by exactly two faces", edges.len());
        assert!(consistent, "a directed edge repeats: inconsistent winding");
        let mut used = vec![false; mesh.positions.len()];
        mesh.faces.iter().flatten().for_each(|&i| used[i as usize] = true);
        assert!(used.iter().all(|&u| u), "unreferenced vertex");
        mesh.positions.len() as i64 - edges.len() as i64 + mesh.faces.len() as i64
    }

    /// Signed volume by the divergence theorem: positive when normals point out of the solid.
    fn signed_volume(mesh: &TriMesh) -> f64 {
        (0..mesh.faces.len())
            .map(|f| {
                let [a, b, c] = mesh.triangle(f);
                a.dot(&b.cross(&c)) / 6.0
            })
            .sum()
    }

    /// Order-independent form: sorted vertices, faces re-indexed, rotated to start at their
    /// smallest index (keeping winding) and sorted.
    fn canonical(mesh: &TriMesh) -> (Vec<[u32; 3]>, Vec<[u32; 3]>) {
        let mut order: Vec<usize> = (0..mesh.positions.len()).collect();
        let bits = |i: usize| mesh.positions[i].map(f32::to_bits);
        order.sort_by_key(|&i| bits(i));
        let mut rank = vec![0u32; order.len()];
        for (r, &i) in order.iter().enumerate() {
            rank[i] = r as u32;
        }
        let mut faces: Vec<[u32; 3]> = mesh
            .faces
            .iter()
            .map(|f| {
                let g = f.map(|i| rank[i as usize]);
                let k = (0..3).min_by_key(|&k| g[k]).unwrap_or(0);
                [g[k], g[(k + 1) % 3], g[(k + 2) % 3]]
            })
            .collect();
        faces.sort();
        (order.iter().map(|&i| bits(i)).collect(), faces)
    }

    #[test]
    fn sphere_is_watertight_accurate_and_outward() {
        let radius = 0.5;
        let (mesh, stats) = extract_mesh_with_stats(&box_m(0.6), &cfg(16), &sphere_sdf(radius), None, None).unwrap();
        assert_eq!(stats.cells, [60, 60, 60]);
        // Every corner evaluated exactly once.
        assert_eq!(stats.sdf_evaluations, 61 * 61 * 61);
        assert_eq!(assert_watertight(&mesh), 2, "sphere has Euler characteristic 2");

        // Distance to the analytic sphere. Along an edge f(s) = |p(s) − c| − R has f'' ≤ 1/r, and
        // r ≥ R − √3·h near the surface, so the linear interpolant's root is within
        // h²/(8(R − √3h)) = 1.08e-4 m (0.54 % of h) of the sphere; f32 storage adds ~1e-7.
        let h = 0.02;
        let bound = h * h / (8.0 * (radius - 3f64.sqrt() * h)) + 1e-6;
        let c = Vec3::from(CENTER);
        let errs: Vec<f64> = (0..mesh.num_vertices()).map(|i| ((mesh.vertex(i) - c).norm() - radius).abs()).collect();
        let max_err = errs.iter().cloned().fold(0.0, f64::max);
        assert!(max_err < bound, "max distance {max_err} m ≥ bound {bound} m");
        // The bound is not vacuous: the error is of that order.
        assert!(max_err > 0.05 * bound, "max distance {max_err} m suspiciously small");

        // Outward normals, face by face and globally.
        for f in 0..mesh.num_faces() {
            let [a, b, cc] = mesh.triangle(f);
            let n = (b - a).cross(&(cc - a));
            let centroid = (a + b + cc) / 3.0;
            assert!(n.dot(&(centroid - c)) > 0.0, "face {f} points inward");
        }
        let vol = signed_volume(&mesh);
        let want = 4.0 / 3.0 * std::f64::consts::PI * radius.powi(3);
        assert!((vol - want).abs() < 0.01 * want, "volume {vol} vs {want}");
        let area = mesh.area();
        let want_area = 4.0 * std::f64::consts::PI * radius * radius;
        assert!((area - want_area).abs() < 0.01 * want_area, "area {area} vs {want_area}");
    }

    #[test]
    fn torus_has_genus_one() {
        let mesh = extract_mesh(&box_m(0.6), &cfg(16), &torus_sdf(0.35, 0.12), None, None).unwrap();
        assert_eq!(assert_watertight(&mesh), 0, "torus has Euler characteristic 0");
        assert!(signed_volume(&mesh) > 0.0);
    }

    #[test]
    fn chunk_seams_are_welded() {
        let sdf = sphere_sdf(0.45);
        let whole = extract_mesh(&box_m(0.6), &cfg(64), &sdf, None, None).unwrap();
        for chunk in [8, 7, 1] {
            let chunked = extract_mesh(&box_m(0.6), &cfg(chunk), &sdf, None, None).unwrap();
            assert_eq!(chunked.num_vertices(), whole.num_vertices(), "chunk {chunk}: duplicated seam vertices");
            assert_eq!(canonical(&chunked), canonical(&whole), "chunk {chunk}");
        }
    }

    /// The separable dilation equals the direct "any of the eight cells around the corner" test.
    #[test]
    fn corner_mask_equals_direct_test() {
        let mut rng = Rng::new(3);
        for dims in [[5usize, 4, 3], [1, 1, 1], [7, 1, 2]] {
            let [nx, ny, nz] = dims;
            let visited: Vec<bool> = (0..nx * ny * nz).map(|_| rng.next_f64() < 0.2).collect();
            let fast = corners_touching(&visited, dims);
            for z in 0..=nz {
                for y in 0..=ny {
                    for x in 0..=nx {
                        let mut want = false;
                        for (cx, cy, cz) in (0..8).map(|c| (x + (c & 1), y + (c >> 1 & 1), z + (c >> 2 & 1))) {
                            // Cell (cx − 1, cy − 1, cz − 1) in range and visited.
                            if cx >= 1 && cy >= 1 && cz >= 1 && cx <= nx && cy <= ny && cz <= nz {
                                want |= visited[((cz - 1) * ny + cy - 1) * nx + cx - 1];
                            }
                        }
                        assert_eq!(fast[(z * (ny + 1) + y) * (nx + 1) + x], want, "{dims:?} corner {x},{y},{z}");
                    }
                }
            }
        }
    }

    /// Every corner is evaluated once, across tile and slab seams alike, and the stats say so.
    #[test]
    fn each_corner_is_evaluated_once() {
        let sphere = sphere_sdf(0.45);
        let seen = std::sync::Mutex::new(Vec::new());
        let sdf = |p: &[[f32; 3]], out: &mut [f32]| {
            seen.lock().unwrap().extend(p.iter().map(|q| q.map(f32::to_bits)));
            sphere(p, out);
        };
        let (_, stats) = extract_mesh_with_stats(&box_m(0.6), &cfg(7), &sdf, None, None).unwrap();
        let mut points = seen.into_inner().unwrap();
        assert_eq!(points.len(), 61 * 61 * 61);
        assert_eq!(stats.sdf_evaluations, points.len());
        points.sort();
        points.dedup();
        assert_eq!(points.len(), 61 * 61 * 61, "a corner was evaluated twice");
    }

    #[test]
    fn same_output_for_any_thread_count() {
        let sdf = torus_sdf(0.3, 0.1);
        let color = |p: &[[f32; 3]], out: &mut [[u8; 3]]| {
            for (o, q) in out.iter_mut().zip(p) {
                *o = q.map(|x| ((x + 1.0) * 100.0) as u8);
            }
        };
        let run = |threads: usize| {
            let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
            pool.install(|| extract_mesh(&box_m(0.5), &cfg(8), &sdf, None, Some(&color)).unwrap())
        };
        let one = run(1);
        assert!(one.num_faces() > 1000);
        assert_eq!(one, run(2));
        assert_eq!(one, run(3));
    }

    #[test]
    fn colours_come_from_the_colour_function_at_vertices() {
        let color = |p: &[[f32; 3]], out: &mut [[u8; 3]]| {
            for (o, q) in out.iter_mut().zip(p) {
                *o = [u8::from(q[0] > 0.0) * 255, 7, u8::from(q[2] > 0.1) * 200];
            }
        };
        let (mesh, stats) =
            extract_mesh_with_stats(&box_m(0.3), &cfg(8), &sphere_sdf(0.2), None, Some(&color)).unwrap();
        assert_eq!(mesh.colors.len(), mesh.num_vertices());
        assert_eq!(stats.color_evaluations, mesh.num_vertices());
        for (p, c) in mesh.positions.iter().zip(&mesh.colors) {
            assert_eq!(*c, [if p[0] > 0.0 { 255 } else { 0 }, 7, if p[2] > 0.1 { 200 } else { 0 }]);
        }
        let plain = extract_mesh(&box_m(0.3), &cfg(8), &sphere_sdf(0.2), None, None).unwrap();
        assert!(plain.colors.is_empty());
        assert_eq!(plain.positions, mesh.positions);
    }

    #[test]
    fn unobserved_half_space_makes_nothing() {
        let sdf = sphere_sdf(0.45);
        // The box starts at −0.6, so x = 0 is a cell boundary (cell 30).
        let observed = |p: [f32; 3]| p[0] < 0.0;
        let (half, stats) = extract_mesh_with_stats(&box_m(0.6), &cfg(16), &sdf, Some(&observed), None).unwrap();
        let full = extract_mesh(&box_m(0.6), &cfg(16), &sdf, None, None).unwrap();
        assert_eq!(stats.cells_visited, 30 * 60 * 60);
        // Only corners of visited cells are evaluated: x indices 0..=30.
        assert_eq!(stats.sdf_evaluations, 31 * 61 * 61);
        assert!(half.positions.iter().all(|p| p[0] <= 0.0), "vertex in the unobserved half");
        let n_half = half.num_faces() as f64;
        assert!((n_half / full.num_faces() as f64 - 0.5).abs() < 0.02, "{n_half} of {} faces", full.num_faces());
        // Boundary edges (used once) lie on the cut plane x = 0; every other edge is shared twice.
        let (edges, consistent) = edge_use(&half);
        assert!(consistent);
        let mut n_boundary = 0;
        for (&(a, b), &n) in &edges {
            if n == 1 {
                n_boundary += 1;
                assert!(half.positions[a as usize][0].abs() < 1e-6 && half.positions[b as usize][0].abs() < 1e-6);
            } else {
                assert_eq!(n, 2);
            }
        }
        assert!(n_boundary > 50);
    }

    #[test]
    fn nan_values_skip_cells() {
        let sphere = sphere_sdf(0.45);
        let sdf = |p: &[[f32; 3]], out: &mut [f32]| {
            sphere(p, out);
            for (o, q) in out.iter_mut().zip(p) {
                if q[2] > 0.2 {
                    *o = f32::NAN;
                }
            }
        };
        let mesh = extract_mesh(&box_m(0.6), &cfg(16), &sdf, None, None).unwrap();
        assert!(mesh.validate().is_ok());
        assert!(mesh.num_faces() > 1000);
        // A cell with a corner above 0.2 is skipped, so nothing lies above the last full cell.
        assert!(mesh.positions.iter().all(|p| p[2] <= 0.2), "vertex in the NaN region");
        assert!(mesh.positions.iter().any(|p| p[2] > 0.15));
    }

    /// Random values on a grid whose outer corners are positive: every configuration, ambiguous
    /// faces included, must close up into consistently wound surfaces, and chunking must not matter.
    #[test]
    fn random_fields_give_closed_surfaces() {
        let n = 9; // corners per side
        for seed in 0..20u64 {
            let mut rng = Rng::new(seed);
            let vals: Vec<f32> = (0..n * n * n)
                .map(|i| {
                    let (x, y, z) = (i % n, i / n % n, i / (n * n));
                    let border = [x, y, z].iter().any(|&c| c == 0 || c == n - 1);
                    if border { 1.0 } else { rng.uniform_f32(-1.0, 1.0) }
                })
                .collect();
            let h = 0.1;
            let sdf = |p: &[[f32; 3]], out: &mut [f32]| {
                for (o, q) in out.iter_mut().zip(p) {
                    let idx = q.map(|c| (c as f64 / h).round() as usize);
                    *o = vals[(idx[2] * n + idx[1]) * n + idx[0]];
                }
            };
            let bounds = Aabb::new(Vec3::zeros(), Vec3::repeat(h * (n - 1) as f64));
            let c = MeshingConfig { voxel_size_m: h, chunk_cells: 3 };
            let mesh = extract_mesh(&bounds, &c, &sdf, None, None).unwrap();
            if mesh.faces.is_empty() {
                continue;
            }
            let (edges, consistent) = edge_use(&mesh);
            assert!(consistent, "seed {seed}: inconsistent winding");
            assert!(edges.values().all(|&k| k == 2), "seed {seed}: open or non-manifold edge");
            assert!(signed_volume(&mesh) > 0.0, "seed {seed}: inward normals");
            let whole =
                extract_mesh(&bounds, &MeshingConfig { voxel_size_m: h, chunk_cells: 8 }, &sdf, None, None).unwrap();
            assert_eq!(canonical(&mesh), canonical(&whole), "seed {seed}");
        }
    }

    #[test]
    fn rejects_bad_config() {
        let sdf = sphere_sdf(0.2);
        let b = box_m(0.3);
        for c in [
            MeshingConfig { voxel_size_m: 0.0, chunk_cells: 8 },
            MeshingConfig { voxel_size_m: f64::NAN, chunk_cells: 8 },
            MeshingConfig { voxel_size_m: 0.02, chunk_cells: 0 },
            MeshingConfig { voxel_size_m: 0.02, chunk_cells: MAX_CHUNK_CELLS + 1 },
            MeshingConfig { voxel_size_m: 1e-7, chunk_cells: 8 },
        ] {
            assert!(matches!(extract_mesh(&b, &c, &sdf, None, None), Err(MeshError::InvalidMeshing(_))), "{c:?}");
        }
        let inverted = Aabb::new(Vec3::repeat(1.0), Vec3::zeros());
        assert!(extract_mesh(&inverted, &cfg(8), &sdf, None, None).is_err());
    }

    #[test]
    fn empty_and_degenerate_boxes() {
        // A field with no zero crossing gives an empty mesh, not an error.
        let far = |_: &[[f32; 3]], out: &mut [f32]| out.fill(1.0);
        let m = extract_mesh(&box_m(0.3), &cfg(8), &far, None, None).unwrap();
        assert!(m.faces.is_empty() && m.positions.is_empty());
        // A flat box gets one cell layer.
        let flat = Aabb::new(Vec3::new(-0.3, -0.3, 0.0), Vec3::new(0.3, 0.3, 0.0));
        let (_, stats) = extract_mesh_with_stats(&flat, &cfg(8), &sphere_sdf(0.2), None, None).unwrap();
        assert_eq!(stats.cells, [30, 30, 1]);
    }
}
