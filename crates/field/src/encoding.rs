//! Multi-resolution sparse tri-plane encoding (paper §3.1–3.2, eq. 1–2; docs/model.md §Encoding): three 2D
//! grids (xy, xz, yz) per level, dense or hashed tables of F features per vertex, bilinear interpolation.
//!
//! Two implementations share the table layout:
//! - a scalar f64 reference per point (`encode_ref`, `backward_table_ref`), the ground truth of the
//!   finite-difference tests;
//! - level-major f32 tile kernels over [`TILE`] samples in structure-of-arrays layout
//!   (`encode_tile`, `backward_tile_table`), the fast path, tested equal to the reference.
//!
//! Points enter in normalised coordinates `x = (p − box.min) / largest_side` (cells square in metres).
//! Vertex `i` of a level with `N` vertices per side sits at `x = i / (N − 1)`; a coordinate in cell `i`
//! (the floor, clamped to `N − 2` so that `x = 1` lands in the last cell) uses vertices `i`, `i + 1`.

use s3slam_math::Rng;

use crate::FieldError;
use crate::config::{EncodingLayout, FieldConfig, PLANE_AXES};
use crate::grads::{BLOCK_ENTRIES, TableGrads, f32_nonzero, mark_nonzero_blocks};
use crate::hugemem::{huge_copy, huge_vec, release_zero_pages};
use crate::simd::{Isa, TILE};

/// One multi-resolution sparse tri-plane encoding: layout plus its feature table.
#[derive(Debug)]
pub struct TriPlaneEncoding {
    pub(crate) layout: EncodingLayout,
    /// `total_entries · F` features; entry `e` holds features `e·F .. e·F + F`.
    pub(crate) table: Vec<f32>,
}

impl Clone for TriPlaneEncoding {
    fn clone(&self) -> Self {
        Self { layout: self.layout.clone(), table: huge_copy(&self.table) }
    }
}

/// Cell index and fraction of coordinate `pos` (≥ 0) on a grid with `n` vertices per side.
#[inline(always)]
fn cell_f64(pos: f64, n: u32) -> (u32, f64) {
    let i = (pos.floor().max(0.0) as u32).min(n - 2);
    (i, pos - i as f64)
}

impl TriPlaneEncoding {
    /// A table of uniform ±`cfg.init_scale` features drawn from `rng`.
    pub fn new(cfg: &FieldConfig, side_m: f64, rng: &mut Rng) -> Result<Self, FieldError> {
        let layout = EncodingLayout::new(cfg, side_m)?;
        let s = cfg.init_scale;
        let mut table = huge_vec(layout.param_count(), 0.0f32);
        for v in &mut table {
            *v = rng.uniform_f32(-s, s);
        }
        Ok(Self { layout, table })
    }

    /// Moves the table into fresh memory on ordinary pages and hands back to the OS the pages that hold
    /// only zeros ([`release_zero_pages`]). The values stay bit for bit. For a table that is only read
    /// from now on (a frozen field): with zero-initialised tables its resident memory then follows the
    /// area the samples reached, not the box. (Huge pages would keep a whole 2 MiB page for one value.)
    pub(crate) fn compact(&mut self) {
        let mut table = self.table.clone();
        release_zero_pages(&mut table);
        self.table = table;
    }

    /// Bitset over blocks of `BLOCK_ENTRIES` table entries: set where some feature is not zero.
    pub(crate) fn nonzero_block_marks(&self) -> Vec<u64> {
        let mut marks = vec![0u64; self.layout.total_entries.div_ceil(BLOCK_ENTRIES).div_ceil(64)];
        mark_nonzero_blocks(&self.table, self.layout.features, &mut marks, f32_nonzero);
        marks
    }

    /// Entries a checkpoint stores: those in blocks of `BLOCK_ENTRIES` that hold a non-zero feature. With
    /// the default zero initialisation a block no sample has reached stays zero and is not stored
    /// (docs/formats.md §Checkpoint).
    pub fn stored_entries(&self) -> usize {
        let mut n = 0;
        TableGrads::for_each_block(&self.nonzero_block_marks(), self.layout.total_entries, |_, k| n += k);
        n
    }

    /// The level layout.
    pub fn layout(&self) -> &EncodingLayout {
        &self.layout
    }

    /// The feature table (entries · F floats).
    pub fn table(&self) -> &[f32] {
        &self.table
    }

    /// Output length L·3·F.
    pub fn dim(&self) -> usize {
        self.layout.levels.len() * 3 * self.layout.features
    }

    /// Reference encoding of one normalised point in f64. Writes the L·3·F features into `feat` and,
    /// if given, their Jacobian with respect to the normalised point into `jac` (row k = ∂feat_k/∂x).
    pub fn encode_ref(&self, x: [f64; 3], feat: &mut [f64], mut jac: Option<&mut [[f64; 3]]>) {
        let f_n = self.layout.features;
        for (l, lv) in self.layout.levels.iter().enumerate() {
            let scale = (lv.resolution - 1) as f64;
            for (p, &(a, b)) in PLANE_AXES.iter().enumerate() {
                let (iu, fu) = cell_f64(x[a] * scale, lv.resolution);
                let (iv, fv) = cell_f64(x[b] * scale, lv.resolution);
                let e = [
                    self.layout.entry(l, p, iu, iv),
                    self.layout.entry(l, p, iu + 1, iv),
                    self.layout.entry(l, p, iu, iv + 1),
                    self.layout.entry(l, p, iu + 1, iv + 1),
                ];
                for f in 0..f_n {
                    let c = e.map(|e| self.table[e * f_n + f] as f64);
                    let k = (l * 3 + p) * f_n + f;
                    let lo = c[0] + fu * (c[1] - c[0]);
                    let hi = c[2] + fu * (c[3] - c[2]);
                    feat[k] = lo + fv * (hi - lo);
                    if let Some(jac) = jac.as_deref_mut() {
                        jac[k] = [0.0; 3];
                        jac[k][a] = ((1.0 - fv) * (c[1] - c[0]) + fv * (c[3] - c[2])) * scale;
                        jac[k][b] = (hi - lo) * scale;
                    }
                }
            }
        }
    }

    /// Reference backward to the table: adds `d_feat · ∂feat/∂table` into the dense `grad_table`.
    pub fn backward_table_ref(&self, x: [f64; 3], d_feat: &[f64], grad_table: &mut [f64]) {
        let f_n = self.layout.features;
        for (l, lv) in self.layout.levels.iter().enumerate() {
            let scale = (lv.resolution - 1) as f64;
            for (p, &(a, b)) in PLANE_AXES.iter().enumerate() {
                let (iu, fu) = cell_f64(x[a] * scale, lv.resolution);
                let (iv, fv) = cell_f64(x[b] * scale, lv.resolution);
                let corners = [
                    (iu, iv, (1.0 - fu) * (1.0 - fv)),
                    (iu + 1, iv, fu * (1.0 - fv)),
                    (iu, iv + 1, (1.0 - fu) * fv),
                    (iu + 1, iv + 1, fu * fv),
                ];
                for (u, v, w) in corners {
                    let e = self.layout.entry(l, p, u, v);
                    for f in 0..f_n {
                        grad_table[e * f_n + f] += w * d_feat[(l * 3 + p) * f_n + f];
                    }
                }
            }
        }
    }

    /// Fast path: encodes a tile of [`TILE`] normalised points (`pts`: 3 rows of TILE, inside points
    /// only; outside lanes must hold any in-box value, e.g. 0) into `feat` (D rows of TILE). With
    /// `dfeat` (2·D rows), also stores ∂feat_k/∂x_u and ∂feat_k/∂x_v (rows 2k, 2k+1): the derivatives
    /// with respect to the normalised coordinates of the plane's two axes, for the point gradient.
    pub(crate) fn encode_tile(&self, isa: Isa, pts: &[f32], feat: &mut [f32], dfeat: Option<&mut [f32]>) {
        let d = self.dim();
        // Soundness guards of the unchecked SIMD stores (internal invariants, not user input).
        assert!(pts.len() >= 3 * TILE && feat.len() >= d * TILE);
        assert!(dfeat.as_ref().is_none_or(|df| df.len() >= 2 * d * TILE));
        #[cfg(target_arch = "x86_64")]
        if isa == Isa::Avx512 && self.layout.features == 2 {
            // SAFETY: AVX-512F was detected at runtime (Isa); buffer sizes checked above; every
            // gathered index is clamped into the table inside the kernel and fits its i32 lane
            // (FieldConfig::validate bounds an F = 2 table to 2^31 entries).
            unsafe { encode_tiles_avx512_f2::<1>(&self.layout, [&self.table], pts, [feat], dfeat.map(|d| [d])) };
            return;
        }
        #[cfg(target_arch = "x86_64")]
        if isa == Isa::Avx2 && self.layout.features == 2 {
            // SAFETY: AVX2 and FMA were detected at runtime (Isa); buffer sizes checked above; the
            // gathered entries are in range by construction (clamped cells) and fit their i32 lane
            // (FieldConfig::validate bounds an F = 2 table to 2^31 entries).
            unsafe { encode_tiles_avx2_f2::<1>(&self.layout, [&self.table], pts, [feat], dfeat.map(|d| [d])) };
            return;
        }
        let _ = isa;
        self.encode_tile_portable(pts, feat, dfeat);
    }

    /// Encodes one tile with two encodings of the same layout (geometry and colour): with AVX-512 or
    /// AVX2 and F = 2 the corners and weights are computed once and both tables gathered; otherwise
    /// [`TriPlaneEncoding::encode_tile`] per encoding. Arguments as there, one per encoding.
    pub(crate) fn encode_tile_pair(
        isa: Isa,
        encs: [&TriPlaneEncoding; 2],
        pts: &[f32],
        feats: [&mut [f32]; 2],
        dfeats: Option<[&mut [f32]; 2]>,
    ) {
        let d = encs[0].dim();
        #[cfg(target_arch = "x86_64")]
        if isa == Isa::Avx512 && encs[0].layout.features == 2 && encs[0].layout == encs[1].layout {
            // Soundness guards of the unchecked SIMD stores (internal invariants, not user input).
            assert!(pts.len() >= 3 * TILE && feats.iter().all(|f| f.len() >= d * TILE));
            assert!(dfeats.as_ref().is_none_or(|df| df.iter().all(|x| x.len() >= 2 * d * TILE)));
            // SAFETY: AVX-512F detected at runtime; sizes checked above; gathered indices are
            // clamped into the (equal-sized) tables inside the kernel.
            unsafe {
                encode_tiles_avx512_f2::<2>(&encs[0].layout, [&encs[0].table, &encs[1].table], pts, feats, dfeats)
            };
            return;
        }
        #[cfg(target_arch = "x86_64")]
        if isa == Isa::Avx2 && encs[0].layout.features == 2 && encs[0].layout == encs[1].layout {
            assert!(pts.len() >= 3 * TILE && feats.iter().all(|f| f.len() >= d * TILE));
            assert!(dfeats.as_ref().is_none_or(|df| df.iter().all(|x| x.len() >= 2 * d * TILE)));
            // SAFETY: AVX2 and FMA detected at runtime; sizes checked above; gathered entries are in
            // range by construction in the (equal-sized) tables.
            unsafe { encode_tiles_avx2_f2::<2>(&encs[0].layout, [&encs[0].table, &encs[1].table], pts, feats, dfeats) };
            return;
        }
        let _ = d;
        let [fa, fb] = feats;
        let (da, db) = match dfeats {
            Some([a, b]) => (Some(a), Some(b)),
            None => (None, None),
        };
        encs[0].encode_tile(isa, pts, fa, da);
        encs[1].encode_tile(isa, pts, fb, db);
    }

    /// Portable tile encoding (any F); the reference of the SIMD kernel.
    pub(crate) fn encode_tile_portable(&self, pts: &[f32], feat: &mut [f32], mut dfeat: Option<&mut [f32]>) {
        let f_n = self.layout.features;
        let table = &self.table[..];
        for (l, lv) in self.layout.levels.iter().enumerate() {
            let scale = (lv.resolution - 1) as f32;
            let max_cell = lv.resolution - 2;
            for (p, &(a, b)) in PLANE_AXES.iter().enumerate() {
                let k0 = (l * 3 + p) * f_n;
                let plane_off = lv.offset + p * lv.entries_per_plane;
                let (pu, pv) = (&pts[a * TILE..(a + 1) * TILE], &pts[b * TILE..(b + 1) * TILE]);
                for s in 0..TILE {
                    let (u, v) = (pu[s] * scale, pv[s] * scale);
                    let iu = (u as u32).min(max_cell);
                    let iv = (v as u32).min(max_cell);
                    let (fu, fv) = (u - iu as f32, v - iv as f32);
                    let e = corner_entries(&self.layout, lv.hashed, lv.resolution, plane_off, iu, iv);
                    for f in 0..f_n {
                        let c = e.map(|e| table[e * f_n + f]);
                        let lo = c[0] + fu * (c[1] - c[0]);
                        let hi = c[2] + fu * (c[3] - c[2]);
                        let k = k0 + f;
                        feat[k * TILE + s] = lo + fv * (hi - lo);
                        if let Some(df) = dfeat.as_deref_mut() {
                            df[2 * k * TILE + s] = ((c[1] - c[0]) + fv * ((c[3] - c[2]) - (c[1] - c[0]))) * scale;
                            df[(2 * k + 1) * TILE + s] = (hi - lo) * scale;
                        }
                    }
                }
            }
        }
    }

    /// Fast path backward to the table for one tile: scatters `d_feat` (D rows of TILE) through the
    /// bilinear weights into the sparse accumulator, for lanes with `active[s]`.
    ///
    /// With AVX-512 or AVX2 and F = 2 this is the run-compacting kernel of [`scatter_runs_f2`]. Otherwise,
    /// per level-plane, a vector stage computes every sample's cell, corner entries and weights and
    /// prefetches the touched gradient lines one level-plane ahead; the scalar stage then combines
    /// consecutive samples in the same cell (the common case along a ray) before each read-modify-write,
    /// so its branches no longer stall on cache misses. With `Isa::Scalar` it is the reference of both.
    pub(crate) fn backward_tile_table(
        &self,
        isa: Isa,
        pts: &[f32],
        active: &[bool],
        d_feat: &[f32],
        grads: &mut TableGrads,
    ) {
        #[cfg(target_arch = "x86_64")]
        if runs_kernel_serves(isa, &self.layout) {
            scatter_runs(isa, [self], pts, active, [d_feat], [grads]);
            return;
        }
        backward_tiles_shared_cells(isa, [self], pts, active, [d_feat], [grads]);
    }

    /// Cells, corner entries and bilinear weights of level-plane `lp` for a tile; with AVX-512 or
    /// AVX2 also prefetches the corners' lines in every accumulator buffer of `grads`.
    fn cells<const N: usize>(&self, isa: Isa, lp: usize, pts: &[f32], out: &mut CellBatch, grads: [&[f32]; N]) {
        let (l, p) = (lp / 3, lp % 3);
        let lv = &self.layout.levels[l];
        let (a, b) = PLANE_AXES[p];
        let plane_off = lv.offset + p * lv.entries_per_plane;
        #[cfg(target_arch = "x86_64")]
        if isa == Isa::Avx512 || isa == Isa::Avx2 {
            // SAFETY: the ISA was detected at runtime; `pts` holds 3 rows of TILE (checked by the
            // caller's encode path invariant, re-checked here), and prefetches never fault.
            assert!(pts.len() >= 3 * TILE);
            let (pu, pv) = (&pts[a * TILE..], &pts[b * TILE..]);
            unsafe {
                if isa == Isa::Avx512 {
                    cells_avx512(&self.layout, l, plane_off, pu, pv, out);
                } else {
                    cells_avx2(&self.layout, l, plane_off, pu, pv, out);
                }
            }
            prefetch_corners(out, self.layout.features, grads);
            return;
        }
        let _ = (isa, grads);
        let scale = (lv.resolution - 1) as f32;
        let max_cell = lv.resolution - 2;
        for s in 0..TILE {
            let (u, v) = (pts[a * TILE + s] * scale, pts[b * TILE + s] * scale);
            let iu = (u as u32).min(max_cell);
            let iv = (v as u32).min(max_cell);
            let (fu, fv) = (u - iu as f32, v - iv as f32);
            let e = corner_entries(&self.layout, lv.hashed, lv.resolution, plane_off, iu, iv);
            let w = [(1.0 - fu) * (1.0 - fv), fu * (1.0 - fv), (1.0 - fu) * fv, fu * fv];
            out.iu[s] = iu;
            out.iv[s] = iv;
            for c in 0..4 {
                out.e[c][s] = e[c] as u32;
                out.w[c][s] = w[c];
            }
        }
    }
}

/// Table backward of one tile for two encodings with the same layout (geometry and colour: same
/// points, hence same cells, corners and weights; only the tables differ). With AVX-512 and F = 2 the
/// fused kernel computes cells once for both; otherwise each encoding runs
/// [`TriPlaneEncoding::backward_tile_table`] (the reference of the fused kernel).
pub(crate) fn backward_tile_tables_pair(
    isa: Isa,
    encs: [&TriPlaneEncoding; 2],
    pts: &[f32],
    active: &[bool],
    d_feats: [&[f32]; 2],
    grads: [&mut TableGrads; 2],
) {
    #[cfg(target_arch = "x86_64")]
    if runs_kernel_serves(isa, &encs[0].layout) && encs[0].layout == encs[1].layout {
        scatter_runs(isa, encs, pts, active, d_feats, grads);
        return;
    }
    let [ga, gb] = grads;
    if encs[0].layout == encs[1].layout {
        backward_tiles_shared_cells(isa, encs, pts, active, d_feats, [ga, gb]);
    } else {
        encs[0].backward_tile_table(isa, pts, active, d_feats[0], ga);
        encs[1].backward_tile_table(isa, pts, active, d_feats[1], gb);
    }
}

/// Table backward of one tile for `N` encodings of the same layout: per level-plane, a vector stage
/// computes every sample's cell, corner entries and weights once for all of them and prefetches the
/// touched gradient lines one level-plane ahead; the scalar stage then combines consecutive samples in
/// the same cell (the common case along a ray) before each read-modify-write, so its branches no longer
/// stall on cache misses. Each encoding's accumulator sees the same adds in the same order as alone.
fn backward_tiles_shared_cells<const N: usize>(
    isa: Isa,
    encs: [&TriPlaneEncoding; N],
    pts: &[f32],
    active: &[bool],
    d_feats: [&[f32]; N],
    mut grads: [&mut TableGrads; N],
) {
    let enc = encs[0];
    let f_n = enc.layout.features;
    let n_lp = enc.layout.levels.len() * 3;
    // Double buffer on the stack (no allocation per call): level-plane lp uses bufs[lp % 2].
    let mut bufs = [CellBatch::default(), CellBatch::default()];
    enc.cells(isa, 0, pts, &mut bufs[0], grads.each_ref().map(|g| &g.g[..]));
    for lp in 0..n_lp {
        let (b0, b1) = bufs.split_at_mut(1);
        let (cur, next) = if lp % 2 == 0 { (&b0[0], &mut b1[0]) } else { (&b1[0], &mut b0[0]) };
        if lp + 1 < n_lp {
            enc.cells(isa, lp + 1, pts, next, grads.each_ref().map(|g| &g.g[..]));
        }
        let k0 = lp * f_n;
        for (d_feat, g) in d_feats.iter().zip(grads.iter_mut()) {
            // One instantiation per F (validated 1..=8) so the accumulators live in registers.
            match f_n {
                1 => scatter_cells::<1>(cur, k0, active, d_feat, g),
                2 => scatter_cells::<2>(cur, k0, active, d_feat, g),
                3 => scatter_cells::<3>(cur, k0, active, d_feat, g),
                4 => scatter_cells::<4>(cur, k0, active, d_feat, g),
                5 => scatter_cells::<5>(cur, k0, active, d_feat, g),
                6 => scatter_cells::<6>(cur, k0, active, d_feat, g),
                7 => scatter_cells::<7>(cur, k0, active, d_feat, g),
                _ => scatter_cells::<8>(cur, k0, active, d_feat, g),
            }
        }
    }
}

/// Whether [`scatter_runs`] serves `isa` and `layout` (AVX-512 or AVX2, F = 2).
#[cfg(target_arch = "x86_64")]
fn runs_kernel_serves(isa: Isa, layout: &EncodingLayout) -> bool {
    (isa == Isa::Avx512 || isa == Isa::Avx2) && layout.features == 2
}

/// Checks the invariants the SIMD run kernels' unchecked loads rely on, packs `active` into a lane mask
/// and runs [`scatter_runs_f2`] for `N` encodings of one layout (F = 2 and `isa` AVX-512 or AVX2,
/// detected at runtime: the callers check all three).
#[cfg(target_arch = "x86_64")]
fn scatter_runs<const N: usize>(
    isa: Isa,
    encs: [&TriPlaneEncoding; N],
    pts: &[f32],
    active: &[bool],
    d_feats: [&[f32]; N],
    grads: [&mut TableGrads; N],
) {
    let d = encs[0].dim();
    // Soundness guards of the unchecked SIMD loads (internal invariants, not user input).
    assert!(isa == Isa::Avx512 || isa == Isa::Avx2);
    assert!(encs[0].layout.features == 2);
    // Not a soundness guard (every gradient store is bounds-checked) and a per-tile Vec compare, so
    // debug builds only: the pair caller compares the layouts before it dispatches here.
    debug_assert!(encs.iter().all(|e| e.layout == encs[0].layout));
    assert!(pts.len() >= 3 * TILE && active.len() >= TILE);
    assert!(d_feats.iter().all(|df| df.len() >= d * TILE));
    assert!(grads.iter().zip(&encs).all(|(g, e)| g.g.len() == e.table.len()));
    let mut act = 0u64;
    for (s, &a) in active[..TILE].iter().enumerate() {
        act |= (a as u64) << s;
    }
    // SAFETY: `isa` was detected at runtime (the callers dispatch on it); buffer sizes checked above;
    // corner entries are in range by construction (clamped cells) and the gradient stores are
    // bounds-checked.
    unsafe { scatter_runs_f2(isa, &encs[0].layout, pts, act, d_feats, grads) };
}

/// Runs of equal cells of one level-plane of a tile, compacted: corner entries and, per encoding,
/// the run's summed weighted gradients (index `enc·8 + corner·2 + feature`; up to two encodings).
struct RunBatch {
    n: usize,
    e: [[u32; TILE]; 4],
    sum: [[f32; TILE]; 16],
}

impl Default for RunBatch {
    fn default() -> Self {
        Self { n: 0, e: [[0; TILE]; 4], sum: [[0.0; TILE]; 16] }
    }
}

/// SIMD table backward (F = 2) of `N` ≤ 2 encodings of one layout for one tile (geometry alone, colour
/// alone, or both fused). Per level-plane and vector of samples (16 with AVX-512, 8 with AVX2): cells and
/// corner weights once; a head flag where the cell changes (or a lane is inactive); a segmented inclusive
/// scan (log2(lanes) shift-and-masked-add steps) of the 8·N weighted-gradient vectors sums each run into
/// its last lane; a compress-store (AVX2: a permutation from [`COMPRESS8`]) keeps one record per run.
/// Then one read-modify-write per run and corner, branch-free apart from the loop. Level-plane lp+1 is
/// summarised (and its lines prefetched) before lp is written back, as in the portable path. The sums
/// within a run are a tree, not the portable path's left-to-right order, so the gradients agree with it
/// to rounding.
///
/// # Safety
/// `isa` must be AVX-512 or AVX2 and detected on this CPU; the buffers must hold what
/// [`scatter_runs`] checks.
#[cfg(target_arch = "x86_64")]
unsafe fn scatter_runs_f2<const N: usize>(
    isa: Isa,
    layout: &EncodingLayout,
    pts: &[f32],
    act: u64,
    d_feats: [&[f32]; N],
    mut grads: [&mut TableGrads; N],
) {
    const { assert!(N >= 1 && N <= 2) };
    let n_lp = layout.levels.len() * 3;
    let mut bufs = [RunBatch::default(), RunBatch::default()];
    let inputs = RunInputs { layout, pts, act, d_feats };
    let runs = |lp: usize, out: &mut RunBatch, g: [&[f32]; N]| unsafe {
        if isa == Isa::Avx512 {
            runs_avx512_f2(&inputs, lp, out, g);
        } else {
            runs_avx2_f2(&inputs, lp, out, g);
        }
    };
    runs(0, &mut bufs[0], grads.each_ref().map(|g| &g.g[..]));
    for lp in 0..n_lp {
        let (b0, b1) = bufs.split_at_mut(1);
        let (cur, next) = if lp % 2 == 0 { (&b0[0], &mut b1[0]) } else { (&b1[0], &mut b0[0]) };
        if lp + 1 < n_lp {
            runs(lp + 1, next, grads.each_ref().map(|g| &g.g[..]));
        }
        // The slices are taken once per level-plane so their pointers and lengths stay in registers.
        let mut acc = grads.each_mut().map(|g| (&mut g.g[..], &mut g.marks[..]));
        for r in 0..cur.n {
            for c in 0..4 {
                let e = cur.e[c][r] as usize;
                for (k, (g, marks)) in acc.iter_mut().enumerate() {
                    let pair = &mut g[2 * e..2 * e + 2];
                    pair[0] += cur.sum[8 * k + 2 * c][r];
                    pair[1] += cur.sum[8 * k + 2 * c + 1][r];
                    crate::grads::mark_block(marks, e);
                }
            }
        }
    }
}

/// What the run stages read for one tile: the layout, the tile's normalised points (3 rows of TILE), its
/// active lanes as a bit mask, and each encoding's feature gradients.
#[cfg(target_arch = "x86_64")]
#[derive(Clone, Copy)]
struct RunInputs<'a, const N: usize> {
    layout: &'a EncodingLayout,
    pts: &'a [f32],
    act: u64,
    d_feats: [&'a [f32]; N],
}

/// Prefetches the gradient lines of a run batch's corners in every accumulator.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
fn prefetch_runs<const N: usize>(out: &RunBatch, grads: [&[f32]; N]) {
    use std::arch::x86_64::*;
    for g in grads {
        let gp = g.as_ptr();
        for r in 0..out.n {
            for c in 0..4 {
                // wrapping_add: a prefetch address is never dereferenced, and entries are in range.
                // SAFETY: SSE is part of x86_64; a prefetch never faults.
                unsafe { _mm_prefetch::<_MM_HINT_T0>(gp.wrapping_add(out.e[c][r] as usize * 2) as *const i8) };
            }
        }
    }
}

/// Lane compaction for AVX2, which has no compress-store: row m lists the set bits of m in increasing
/// order (then zeros), so a `vpermd` by it moves the lanes of m to the front.
#[cfg(target_arch = "x86_64")]
static COMPRESS8: [[i32; 8]; 256] = {
    let mut t = [[0i32; 8]; 256];
    let mut m = 0;
    while m < 256 {
        let (mut k, mut i) = (0usize, 0i32);
        while i < 8 {
            if m & (1 << i) != 0 {
                t[m][k] = i;
                k += 1;
            }
            i += 1;
        }
        m += 1;
    }
    t
};

/// The AVX2 twin of [`runs_avx512_f2`]: run records of level-plane `lp`, 8 samples per step (a run
/// also ends at every eighth lane), the scan's masked adds as blends, the compress-store as a permute
/// and a full store (lanes past the runs are overwritten by the next step or never read).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn runs_avx2_f2<const N: usize>(inputs: &RunInputs<N>, lp: usize, out: &mut RunBatch, grads: [&[f32]; N]) {
    use std::arch::x86_64::*;
    let RunInputs { layout, pts, act, d_feats } = *inputs;
    let (lv, (a, b), plane_off) = layout.level_plane(lp);
    let scale = _mm256_set1_ps((lv.resolution - 1) as f32);
    let one = _mm256_set1_ps(1.0);
    // Lane i takes lane i − 1 (lane 0 is always a head, so its own value is never used).
    let prev_idx = _mm256_setr_epi32(0, 0, 1, 2, 3, 4, 5, 6);
    let shift_idx = [1, 2, 4].map(|d: i32| _mm256_setr_epi32(0, 1 - d, 2 - d, 3 - d, 4 - d, 5 - d, 6 - d, 7 - d));
    let shift_idx = shift_idx.map(|x| _mm256_max_epi32(x, _mm256_setzero_si256()));
    let lane_bit = _mm256_setr_epi32(1, 2, 4, 8, 16, 32, 64, 128);
    // Lanes whose bit is set in `m`, as an all-ones/all-zeros blend mask.
    let lanes = |m: u32| {
        let bits = _mm256_and_si256(_mm256_set1_epi32(m as i32), lane_bit);
        _mm256_castsi256_ps(_mm256_cmpeq_epi32(bits, lane_bit))
    };
    // Bit i set where lane i differs from lane i − 1.
    let differs = |x: __m256i| {
        let same = _mm256_cmpeq_epi32(x, _mm256_permutevar8x32_epi32(x, prev_idx));
        !(_mm256_movemask_ps(_mm256_castsi256_ps(same)) as u32) & 0xFF
    };
    let pp = pts.as_ptr();
    let mut n = 0usize;
    for v0 in (0..TILE).step_by(8) {
        unsafe {
            let u = _mm256_mul_ps(_mm256_loadu_ps(pp.add(a * TILE + v0)), scale);
            let v = _mm256_mul_ps(_mm256_loadu_ps(pp.add(b * TILE + v0)), scale);
            let (e, fu, fv, iu, iv) = corners8(layout, lv, plane_off, u, v);
            let (gu, gv) = (_mm256_sub_ps(one, fu), _mm256_sub_ps(one, fv));
            let w = [_mm256_mul_ps(gu, gv), _mm256_mul_ps(fu, gv), _mm256_mul_ps(gu, fv), _mm256_mul_ps(fu, fv)];
            let act8 = ((act >> v0) & 0xFF) as u32;
            // Heads: lane 0, a cell change, an inactive lane or the lane after one.
            let heads = (differs(iu) | differs(iv) | 1 | !act8 | (!act8 << 1)) & 0xFF;
            let ends = ((heads >> 1) | 0x80) & act8;
            if ends == 0 {
                continue;
            }
            let mut vals = [_mm256_setzero_ps(); 16];
            for (k, df) in d_feats.iter().enumerate() {
                for f in 0..2 {
                    let g = _mm256_loadu_ps(df.as_ptr().add((2 * lp + f) * TILE + v0));
                    for c in 0..4 {
                        vals[8 * k + 2 * c + f] = _mm256_mul_ps(w[c], g);
                    }
                }
            }
            let mut flags = heads;
            for (step, &d) in [1u32, 2, 4].iter().enumerate() {
                let add = lanes(!flags & (0xFF << d) & 0xFF);
                for x in vals[..8 * N].iter_mut() {
                    let sh = _mm256_permutevar8x32_ps(*x, shift_idx[step]);
                    *x = _mm256_blendv_ps(*x, _mm256_add_ps(*x, sh), add);
                }
                flags |= (flags << d) & 0xFF;
            }
            // SAFETY: `ends` < 256; n ≤ v0 before this step, so the 8-lane stores end within TILE.
            let idx = _mm256_loadu_si256(COMPRESS8[ends as usize].as_ptr() as *const __m256i);
            for c in 0..4 {
                let packed = _mm256_permutevar8x32_epi32(e[c], idx);
                _mm256_storeu_si256(out.e[c].as_mut_ptr().add(n) as *mut __m256i, packed);
            }
            for (k, x) in vals[..8 * N].iter().enumerate() {
                _mm256_storeu_ps(out.sum[k].as_mut_ptr().add(n), _mm256_permutevar8x32_ps(*x, idx));
            }
            n += ends.count_ones() as usize;
        }
    }
    out.n = n;
    prefetch_runs(out, grads);
}

/// Run records of level-plane `lp` (see [`scatter_runs_f2`]), with prefetches of their gradient lines
/// in every accumulator.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx2,fma")]
unsafe fn runs_avx512_f2<const N: usize>(inputs: &RunInputs<N>, lp: usize, out: &mut RunBatch, grads: [&[f32]; N]) {
    use std::arch::x86_64::*;
    let RunInputs { layout, pts, act, d_feats } = *inputs;
    let (lv, (a, b), plane_off) = layout.level_plane(lp);
    let scale = _mm512_set1_ps((lv.resolution - 1) as f32);
    let one = _mm512_set1_ps(1.0);
    // Lane i takes lane i − 1 (lane 0 is always a head, so its own value is never used).
    let prev_idx = _mm512_setr_epi32(0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14);
    let shift_idx = [1, 2, 4, 8].map(|d: i32| {
        let mut ix = [0i32; 16];
        for (i, v) in ix.iter_mut().enumerate() {
            *v = (i as i32 - d).max(0);
        }
        // SAFETY: 16 i32 read from a 16-element array.
        unsafe { _mm512_loadu_si512(ix.as_ptr() as *const __m512i) }
    });
    let pp = pts.as_ptr();
    let mut n = 0usize;
    for v0 in (0..TILE).step_by(16) {
        unsafe {
            let u = _mm512_mul_ps(_mm512_loadu_ps(pp.add(a * TILE + v0)), scale);
            let v = _mm512_mul_ps(_mm512_loadu_ps(pp.add(b * TILE + v0)), scale);
            let (e, fu, fv, iu, iv) = corners16(layout, lv, plane_off, u, v);
            let (gu, gv) = (_mm512_sub_ps(one, fu), _mm512_sub_ps(one, fv));
            let w = [_mm512_mul_ps(gu, gv), _mm512_mul_ps(fu, gv), _mm512_mul_ps(gu, fv), _mm512_mul_ps(fu, fv)];
            let act16 = ((act >> v0) & 0xFFFF) as u32;
            let changed = _mm512_cmpneq_epi32_mask(iu, _mm512_permutexvar_epi32(prev_idx, iu))
                | _mm512_cmpneq_epi32_mask(iv, _mm512_permutexvar_epi32(prev_idx, iv));
            // Heads: lane 0, a cell change, an inactive lane or the lane after one.
            let heads = (changed as u32 | 1 | !act16 | (!act16 << 1)) & 0xFFFF;
            let ends = ((heads >> 1) | 0x8000) & act16;
            if ends == 0 {
                continue;
            }
            let mut vals = [_mm512_setzero_ps(); 16];
            for (k, df) in d_feats.iter().enumerate() {
                for f in 0..2 {
                    let g = _mm512_loadu_ps(df.as_ptr().add((2 * lp + f) * TILE + v0));
                    for c in 0..4 {
                        vals[8 * k + 2 * c + f] = _mm512_mul_ps(w[c], g);
                    }
                }
            }
            let mut flags = heads;
            for (step, &d) in [1u32, 2, 4, 8].iter().enumerate() {
                let add = (!flags & (0xFFFF << d) & 0xFFFF) as __mmask16;
                for x in vals[..8 * N].iter_mut() {
                    let sh = _mm512_permutexvar_ps(shift_idx[step], *x);
                    *x = _mm512_mask_add_ps(*x, add, *x, sh);
                }
                flags |= (flags << d) & 0xFFFF;
            }
            let m = ends as __mmask16;
            for c in 0..4 {
                _mm512_mask_compressstoreu_epi32(out.e[c].as_mut_ptr().add(n) as *mut _, m, e[c]);
            }
            for (k, x) in vals[..8 * N].iter().enumerate() {
                _mm512_mask_compressstoreu_ps(out.sum[k].as_mut_ptr().add(n) as *mut _, m, *x);
            }
            n += ends.count_ones() as usize;
        }
    }
    out.n = n;
    prefetch_runs(out, grads);
}

/// Scalar stage of the table backward for one level-plane: combine runs of samples in the same cell,
/// then one read-modify-write per corner and run.
#[inline(always)]
fn scatter_cells<const F: usize>(cur: &CellBatch, k0: usize, active: &[bool], d_feat: &[f32], grads: &mut TableGrads) {
    let mut cur_cell: Option<(u32, u32)> = None;
    let mut cur_e = [0usize; 4];
    let mut acc = [[0.0f32; F]; 4];
    for s in 0..TILE {
        if !active[s] {
            continue;
        }
        let cell = (cur.iu[s], cur.iv[s]);
        if cur_cell != Some(cell) {
            if cur_cell.is_some() {
                grads.add_corners::<F>(&cur_e, &acc);
            }
            cur_cell = Some(cell);
            cur_e = [0, 1, 2, 3].map(|c| cur.e[c][s] as usize);
            acc = [[0.0; F]; 4];
        }
        for f in 0..F {
            let g = d_feat[(k0 + f) * TILE + s];
            for c in 0..4 {
                acc[c][f] += cur.w[c][s] * g;
            }
        }
    }
    if cur_cell.is_some() {
        grads.add_corners::<F>(&cur_e, &acc);
    }
}

/// Per-sample cells of one level-plane of a tile (see [`TriPlaneEncoding::backward_tile_table`]).
#[derive(Clone)]
struct CellBatch {
    iu: [u32; TILE],
    iv: [u32; TILE],
    /// Corner entries 00, 10, 01, 11.
    e: [[u32; TILE]; 4],
    /// Bilinear weights of the corners.
    w: [[f32; TILE]; 4],
}

impl Default for CellBatch {
    fn default() -> Self {
        Self { iu: [0; TILE], iv: [0; TILE], e: [[0; TILE]; 4], w: [[0.0; TILE]; 4] }
    }
}

/// Clamped cells, fractions and corner entries (00, 10, 01, 11) of 16 samples at one level-plane.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
unsafe fn corners16(
    layout: &EncodingLayout,
    lv: &crate::config::LevelInfo,
    plane_off: usize,
    u: std::arch::x86_64::__m512,
    v: std::arch::x86_64::__m512,
) -> (
    [std::arch::x86_64::__m512i; 4],
    std::arch::x86_64::__m512,
    std::arch::x86_64::__m512,
    std::arch::x86_64::__m512i,
    std::arch::x86_64::__m512i,
) {
    use std::arch::x86_64::*;
    unsafe {
        let one = _mm512_set1_epi32(1);
        let zero = _mm512_setzero_si512();
        let max_cell = _mm512_set1_epi32((lv.resolution - 2) as i32);
        let off = _mm512_set1_epi32(plane_off as i32);
        // Truncation = floor for u ≥ 0; NaN/negative give ≤ 0 and are clamped to cell 0.
        let iu = _mm512_min_epi32(_mm512_max_epi32(_mm512_cvttps_epi32(u), zero), max_cell);
        let iv = _mm512_min_epi32(_mm512_max_epi32(_mm512_cvttps_epi32(v), zero), max_cell);
        let fu = _mm512_sub_ps(u, _mm512_cvtepi32_ps(iu));
        let fv = _mm512_sub_ps(v, _mm512_cvtepi32_ps(iv));
        let iu1 = _mm512_add_epi32(iu, one);
        let e = if lv.hashed {
            let prime = _mm512_set1_epi32(crate::config::HASH_PRIME as i32);
            let mask = _mm512_set1_epi32(layout.hash_mask as i32);
            let h0 = _mm512_mullo_epi32(iv, prime);
            let h1 = _mm512_mullo_epi32(_mm512_add_epi32(iv, one), prime);
            let h = |x: __m512i, y: __m512i| _mm512_add_epi32(_mm512_and_si512(_mm512_xor_si512(x, y), mask), off);
            [h(iu, h0), h(iu1, h0), h(iu, h1), h(iu1, h1)]
        } else {
            let n_i = _mm512_set1_epi32(lv.resolution as i32);
            let e00 = _mm512_add_epi32(off, _mm512_add_epi32(iu, _mm512_mullo_epi32(iv, n_i)));
            let e01 = _mm512_add_epi32(e00, n_i);
            [e00, _mm512_add_epi32(e00, one), e01, _mm512_add_epi32(e01, one)]
        };
        (e, fu, fv, iu, iv)
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn cells_avx512(
    layout: &EncodingLayout,
    l: usize,
    plane_off: usize,
    pu: &[f32],
    pv: &[f32],
    out: &mut CellBatch,
) {
    use std::arch::x86_64::*;
    let lv = &layout.levels[l];
    let scale = _mm512_set1_ps((lv.resolution - 1) as f32);
    let one = _mm512_set1_ps(1.0);
    for v0 in (0..TILE).step_by(16) {
        unsafe {
            let u = _mm512_mul_ps(_mm512_loadu_ps(pu.as_ptr().add(v0)), scale);
            let v = _mm512_mul_ps(_mm512_loadu_ps(pv.as_ptr().add(v0)), scale);
            let (e, fu, fv, iu, iv) = corners16(layout, lv, plane_off, u, v);
            let (gu, gv) = (_mm512_sub_ps(one, fu), _mm512_sub_ps(one, fv));
            let w = [_mm512_mul_ps(gu, gv), _mm512_mul_ps(fu, gv), _mm512_mul_ps(gu, fv), _mm512_mul_ps(fu, fv)];
            _mm512_storeu_si512(out.iu.as_mut_ptr().add(v0) as *mut __m512i, iu);
            _mm512_storeu_si512(out.iv.as_mut_ptr().add(v0) as *mut __m512i, iv);
            for c in 0..4 {
                _mm512_storeu_si512(out.e[c].as_mut_ptr().add(v0) as *mut __m512i, e[c]);
                _mm512_storeu_ps(out.w[c].as_mut_ptr().add(v0), w[c]);
            }
        }
    }
}

/// The AVX2 twin of [`cells_avx512`], 8 samples per step, same arithmetic.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn cells_avx2(layout: &EncodingLayout, l: usize, plane_off: usize, pu: &[f32], pv: &[f32], out: &mut CellBatch) {
    use std::arch::x86_64::*;
    let lv = &layout.levels[l];
    let scale = _mm256_set1_ps((lv.resolution - 1) as f32);
    let one = _mm256_set1_ps(1.0);
    for v0 in (0..TILE).step_by(8) {
        unsafe {
            let u = _mm256_mul_ps(_mm256_loadu_ps(pu.as_ptr().add(v0)), scale);
            let v = _mm256_mul_ps(_mm256_loadu_ps(pv.as_ptr().add(v0)), scale);
            let (e, fu, fv, iu, iv) = corners8(layout, lv, plane_off, u, v);
            let (gu, gv) = (_mm256_sub_ps(one, fu), _mm256_sub_ps(one, fv));
            let w = [_mm256_mul_ps(gu, gv), _mm256_mul_ps(fu, gv), _mm256_mul_ps(gu, fv), _mm256_mul_ps(fu, fv)];
            _mm256_storeu_si256(out.iu.as_mut_ptr().add(v0) as *mut __m256i, iu);
            _mm256_storeu_si256(out.iv.as_mut_ptr().add(v0) as *mut __m256i, iv);
            for c in 0..4 {
                _mm256_storeu_si256(out.e[c].as_mut_ptr().add(v0) as *mut __m256i, e[c]);
                _mm256_storeu_ps(out.w[c].as_mut_ptr().add(v0), w[c]);
            }
        }
    }
}

/// Prefetches each distinct corner line once per run of equal cells, in every accumulator buffer.
#[cfg(target_arch = "x86_64")]
fn prefetch_corners<const N: usize>(cells: &CellBatch, f_n: usize, grads: [&[f32]; N]) {
    use std::arch::x86_64::*;
    let mut prev = u32::MAX;
    for s in 0..TILE {
        let e00 = cells.e[0][s];
        if e00 != prev {
            prev = e00;
            for g in grads {
                for c in 0..4 {
                    // wrapping_add: a prefetch address is never dereferenced, and entries are in range.
                    // SAFETY: SSE is part of x86_64; a prefetch never faults.
                    unsafe {
                        _mm_prefetch::<_MM_HINT_T0>(g.as_ptr().wrapping_add(cells.e[c][s] as usize * f_n) as *const i8)
                    };
                }
            }
        }
    }
}

/// Table entries of the 4 corners (00, 10, 01, 11) of cell (iu, iv) of one plane.
#[inline(always)]
fn corner_entries(layout: &EncodingLayout, hashed: bool, n: u32, plane_off: usize, iu: u32, iv: u32) -> [usize; 4] {
    if hashed {
        let h =
            |u: u32, v: u32| plane_off + ((u ^ v.wrapping_mul(crate::config::HASH_PRIME)) & layout.hash_mask) as usize;
        [h(iu, iv), h(iu + 1, iv), h(iu, iv + 1), h(iu + 1, iv + 1)]
    } else {
        let e = plane_off + (iu + iv * n) as usize;
        let n = n as usize;
        [e, e + 1, e + n, e + n + 1]
    }
}

/// AVX-512 tile encoding for F = 2, 16 samples per step: clamped cell indices, dense or hashed corner
/// entries, four 64-bit gathers per 8 samples (an entry's two features in one element), bilinear
/// interpolation in the interleaved (f0, f1) layout, one deinterleave per output pair. As in
/// [`encode_tiles_avx2_f2`], the corners of level-plane lp + 1 are computed, and its large tables
/// prefetched, before lp is interpolated.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn encode_tiles_avx512_f2<const N: usize>(
    layout: &EncodingLayout,
    tables: [&[f32]; N],
    pts: &[f32],
    feats: [&mut [f32]; N],
    dfeats: Option<[&mut [f32]; N]>,
) {
    use std::arch::x86_64::*;
    let bases = tables.map(|t| t.as_ptr() as *const i64);
    let fps = feats.map(|f| f.as_mut_ptr());
    let dps = dfeats.map(|d| d.map(|x| x.as_mut_ptr()));
    let even = _mm512_setr_epi32(0, 2, 4, 6, 8, 10, 12, 14, 16, 18, 20, 22, 24, 26, 28, 30);
    let odd = _mm512_setr_epi32(1, 3, 5, 7, 9, 11, 13, 15, 17, 19, 21, 23, 25, 27, 29, 31);
    let dup_lo = _mm512_setr_epi32(0, 0, 1, 1, 2, 2, 3, 3, 4, 4, 5, 5, 6, 6, 7, 7);
    let dup_hi = _mm512_setr_epi32(8, 8, 9, 9, 10, 10, 11, 11, 12, 12, 13, 13, 14, 14, 15, 15);
    let each_plane = |lp: usize, cur: &PlaneCorners16| {
        let scale = _mm512_set1_ps((layout.levels[lp / 3].resolution - 1) as f32);
        let k0 = lp * 2;
        for g in 0..TILE / 16 {
            let v0 = 16 * g;
            unsafe {
                let ld = |c: usize| _mm512_loadu_si512(cur.ix[g][c].as_ptr() as *const __m512i);
                let [e00, e10, e01, e11] = [ld(0), ld(1), ld(2), ld(3)];
                let (fu, fv) = (cur.fu[g], cur.fv[g]);
                let wus = [_mm512_permutexvar_ps(dup_lo, fu), _mm512_permutexvar_ps(dup_hi, fu)];
                let wvs = [_mm512_permutexvar_ps(dup_lo, fv), _mm512_permutexvar_ps(dup_hi, fv)];
                // Same corners and weights for every table: only the gathers differ.
                for t in 0..N {
                    let base = bases[t];
                    let fp = fps[t];
                    let gather = |e: __m512i| -> (__m512, __m512) {
                        let lo = _mm512_i32gather_epi64::<8>(_mm512_castsi512_si256(e), base);
                        let hi = _mm512_i32gather_epi64::<8>(_mm512_extracti64x4_epi64::<1>(e), base);
                        (_mm512_castsi512_ps(lo), _mm512_castsi512_ps(hi))
                    };
                    let (c00, c10, c01, c11) = (gather(e00), gather(e10), gather(e01), gather(e11));
                    let halves =
                        [(c00.0, c10.0, c01.0, c11.0, wus[0], wvs[0]), (c00.1, c10.1, c01.1, c11.1, wus[1], wvs[1])];
                    let mut f = [_mm512_setzero_ps(); 2];
                    let mut du = [_mm512_setzero_ps(); 2];
                    let mut dv = [_mm512_setzero_ps(); 2];
                    for (i, &(a00, a10, a01, a11, wu, wv)) in halves.iter().enumerate() {
                        let d_lo = _mm512_sub_ps(a10, a00);
                        let d_hi = _mm512_sub_ps(a11, a01);
                        let lo = _mm512_fmadd_ps(wu, d_lo, a00);
                        let hi = _mm512_fmadd_ps(wu, d_hi, a01);
                        let dlh = _mm512_sub_ps(hi, lo);
                        f[i] = _mm512_fmadd_ps(wv, dlh, lo);
                        du[i] = _mm512_mul_ps(_mm512_fmadd_ps(wv, _mm512_sub_ps(d_hi, d_lo), d_lo), scale);
                        dv[i] = _mm512_mul_ps(dlh, scale);
                    }
                    _mm512_storeu_ps(fp.add(k0 * TILE + v0), _mm512_permutex2var_ps(f[0], even, f[1]));
                    _mm512_storeu_ps(fp.add((k0 + 1) * TILE + v0), _mm512_permutex2var_ps(f[0], odd, f[1]));
                    if let Some(dps) = dps {
                        let dp = dps[t];
                        _mm512_storeu_ps(dp.add(2 * k0 * TILE + v0), _mm512_permutex2var_ps(du[0], even, du[1]));
                        _mm512_storeu_ps(dp.add((2 * k0 + 1) * TILE + v0), _mm512_permutex2var_ps(dv[0], even, dv[1]));
                        _mm512_storeu_ps(dp.add((2 * k0 + 2) * TILE + v0), _mm512_permutex2var_ps(du[0], odd, du[1]));
                        _mm512_storeu_ps(dp.add((2 * k0 + 3) * TILE + v0), _mm512_permutex2var_ps(dv[0], odd, dv[1]));
                    }
                }
            }
        }
    };
    unsafe { for_each_plane_avx512(layout, pts, bases, each_plane) };
}

/// Clamped cells, fractions and corner entries (00, 10, 01, 11) of 8 samples at one level-plane: the
/// AVX2 twin of [`corners16`], same arithmetic.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
unsafe fn corners8(
    layout: &EncodingLayout,
    lv: &crate::config::LevelInfo,
    plane_off: usize,
    u: std::arch::x86_64::__m256,
    v: std::arch::x86_64::__m256,
) -> (
    [std::arch::x86_64::__m256i; 4],
    std::arch::x86_64::__m256,
    std::arch::x86_64::__m256,
    std::arch::x86_64::__m256i,
    std::arch::x86_64::__m256i,
) {
    use std::arch::x86_64::*;
    unsafe {
        let one = _mm256_set1_epi32(1);
        let zero = _mm256_setzero_si256();
        let max_cell = _mm256_set1_epi32((lv.resolution - 2) as i32);
        let off = _mm256_set1_epi32(plane_off as i32);
        // Truncation = floor for u ≥ 0; NaN/negative give ≤ 0 and are clamped to cell 0.
        let iu = _mm256_min_epi32(_mm256_max_epi32(_mm256_cvttps_epi32(u), zero), max_cell);
        let iv = _mm256_min_epi32(_mm256_max_epi32(_mm256_cvttps_epi32(v), zero), max_cell);
        let fu = _mm256_sub_ps(u, _mm256_cvtepi32_ps(iu));
        let fv = _mm256_sub_ps(v, _mm256_cvtepi32_ps(iv));
        let iu1 = _mm256_add_epi32(iu, one);
        let e = if lv.hashed {
            let prime = _mm256_set1_epi32(crate::config::HASH_PRIME as i32);
            let mask = _mm256_set1_epi32(layout.hash_mask as i32);
            let h0 = _mm256_mullo_epi32(iv, prime);
            let h1 = _mm256_mullo_epi32(_mm256_add_epi32(iv, one), prime);
            let h = |x: __m256i, y: __m256i| _mm256_add_epi32(_mm256_and_si256(_mm256_xor_si256(x, y), mask), off);
            [h(iu, h0), h(iu1, h0), h(iu, h1), h(iu1, h1)]
        } else {
            let n_i = _mm256_set1_epi32(lv.resolution as i32);
            let e00 = _mm256_add_epi32(off, _mm256_add_epi32(iu, _mm256_mullo_epi32(iv, n_i)));
            let e01 = _mm256_add_epi32(e00, n_i);
            [e00, _mm256_add_epi32(e00, one), e01, _mm256_add_epi32(e01, one)]
        };
        (e, fu, fv, iu, iv)
    }
}

/// Tables of a level-plane at least this large (bytes, one table) are prefetched a level-plane ahead in
/// the SIMD forwards: they miss the 512 KB L2 of the AMD Zen 3 hosts this was tuned on; smaller ones stay
/// cached.
#[cfg(target_arch = "x86_64")]
const PREFETCH_MIN_PLANE_BYTES: usize = 256 << 10;

/// Defines a per-ISA pair of a corner batch (corner entries 00, 10, 01, 11 and fractions of the
/// `TILE / lanes` groups of one tile at one level-plane: what the forward kernels compute one
/// level-plane ahead) and the function that fills it and, if the level's tables are large, prefetches
/// their lines in every table. One body for AVX2 and AVX-512; only the vector width and intrinsics differ.
macro_rules! corners_plane_fn {
    ($batch:ident, $name:ident, $each:ident, $isa:literal, $lanes:literal, $vf:ident, $vi:ident, $corners:ident,
     $set1:ident, $loadu:ident, $mul:ident, $store_si:ident) => {
        #[cfg(target_arch = "x86_64")]
        #[derive(Clone, Copy)]
        struct $batch {
            ix: [[[i32; $lanes]; 4]; TILE / $lanes],
            fu: [std::arch::x86_64::$vf; TILE / $lanes],
            fv: [std::arch::x86_64::$vf; TILE / $lanes],
        }

        #[cfg(target_arch = "x86_64")]
        #[target_feature(enable = $isa)]
        #[inline]
        unsafe fn $name<const N: usize>(
            layout: &EncodingLayout,
            lp: usize,
            pts: &[f32],
            bases: [*const i64; N],
            out: &mut $batch,
        ) {
            use std::arch::x86_64::*;
            let (lv, (a, b), plane_off) = layout.level_plane(lp);
            let scale = $set1((lv.resolution - 1) as f32);
            let prefetch = lv.entries_per_plane * 8 >= PREFETCH_MIN_PLANE_BYTES;
            let pp = pts.as_ptr();
            for g in 0..TILE / $lanes {
                // SAFETY: `pts` holds 3 rows of TILE (the kernels' callers check it).
                unsafe {
                    let u = $mul($loadu(pp.add(a * TILE + $lanes * g)), scale);
                    let v = $mul($loadu(pp.add(b * TILE + $lanes * g)), scale);
                    let (e, fu, fv, _, _) = $corners(layout, lv, plane_off, u, v);
                    for (dst, e) in out.ix[g].iter_mut().zip(e) {
                        $store_si(dst.as_mut_ptr() as *mut $vi, e);
                    }
                    out.fu[g] = fu;
                    out.fv[g] = fv;
                    if prefetch {
                        prefetch_corner_lines(&out.ix[g], lv.hashed, bases);
                    }
                }
            }
        }

        /// Runs `body(lp, corners of lp)` over every level-plane, with the corners of lp + 1 computed
        /// (and their lines prefetched) before lp's body, in a double buffer.
        #[cfg(target_arch = "x86_64")]
        #[target_feature(enable = $isa)]
        #[inline]
        unsafe fn $each<const N: usize>(
            layout: &EncodingLayout,
            pts: &[f32],
            bases: [*const i64; N],
            mut body: impl FnMut(usize, &$batch),
        ) {
            let n_lp = layout.levels.len() * 3;
            // SAFETY: all-zero bits are valid i32 and float vectors.
            let mut bufs: [$batch; 2] = unsafe { std::mem::zeroed() };
            unsafe { $name(layout, 0, pts, bases, &mut bufs[0]) };
            for lp in 0..n_lp {
                let (b0, b1) = bufs.split_at_mut(1);
                let (cur, next) = if lp % 2 == 0 { (&b0[0], &mut b1[0]) } else { (&b1[0], &mut b0[0]) };
                if lp + 1 < n_lp {
                    unsafe { $name(layout, lp + 1, pts, bases, next) };
                }
                body(lp, cur);
            }
        }
    };
}

corners_plane_fn!(
    PlaneCorners8,
    corners_plane_avx2,
    for_each_plane_avx2,
    "avx2,fma",
    8,
    __m256,
    __m256i,
    corners8,
    _mm256_set1_ps,
    _mm256_loadu_ps,
    _mm256_mul_ps,
    _mm256_storeu_si256
);
corners_plane_fn!(
    PlaneCorners16,
    corners_plane_avx512,
    for_each_plane_avx512,
    "avx512f",
    16,
    __m512,
    __m512i,
    corners16,
    _mm512_set1_ps,
    _mm512_loadu_ps,
    _mm512_mul_ps,
    _mm512_storeu_si512
);

/// Prefetches the table lines of one group of samples' corner entries in every table. Dense levels
/// fetch corners 00 and 01 only: 10 and 11 are the next entries, usually on the same line.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
fn prefetch_corner_lines<const L: usize, const N: usize>(ix: &[[i32; L]; 4], hashed: bool, bases: [*const i64; N]) {
    use std::arch::x86_64::*;
    let corners: &[usize] = if hashed { &[0, 1, 2, 3] } else { &[0, 2] };
    for &c in corners {
        for &i in &ix[c] {
            for base in bases {
                // SAFETY: a prefetch never faults; wrapping_add keeps the address computation defined.
                unsafe { _mm_prefetch::<_MM_HINT_T0>(base.wrapping_add(i as usize) as *const i8) };
            }
        }
    }
}

/// AVX2 tile encoding for F = 2, 8 samples per step: clamped cell indices, dense or hashed corner
/// entries, each corner's two features loaded as one 64-bit element per sample (scalar loads: AMD Zen
/// microcodes `vpgatherdq`; crates/field/NOTES.md, "Scalar corner loads"), bilinear interpolation in the
/// interleaved (f0, f1) layout with each sample's weights duplicated, one de-interleave per output pair.
/// The corners of level-plane lp + 1 are computed, and its large tables prefetched, before lp is
/// interpolated. The arithmetic is that of [`encode_tiles_avx512_f2`].
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn encode_tiles_avx2_f2<const N: usize>(
    layout: &EncodingLayout,
    tables: [&[f32]; N],
    pts: &[f32],
    feats: [&mut [f32]; N],
    dfeats: Option<[&mut [f32]; N]>,
) {
    use std::arch::x86_64::*;
    let bases = tables.map(|t| t.as_ptr() as *const i64);
    let fps = feats.map(|f| f.as_mut_ptr());
    let dps = dfeats.map(|d| d.map(|x| x.as_mut_ptr()));
    let dup_lo = _mm256_setr_epi32(0, 0, 1, 1, 2, 2, 3, 3);
    let dup_hi = _mm256_setr_epi32(4, 4, 5, 5, 6, 6, 7, 7);
    let split = _mm256_setr_epi32(0, 2, 4, 6, 1, 3, 5, 7);
    // (s0f0 s0f1 .. s3f0 s3f1), (s4f0 .. s7f1) → (f0 of s0..s7), (f1 of s0..s7).
    let deinterleave = |a: __m256, b: __m256| {
        let (a, b) = (_mm256_permutevar8x32_ps(a, split), _mm256_permutevar8x32_ps(b, split));
        (_mm256_permute2f128_ps::<0x20>(a, b), _mm256_permute2f128_ps::<0x31>(a, b))
    };
    let each_plane = |lp: usize, cur: &PlaneCorners8| {
        let scale = _mm256_set1_ps((layout.levels[lp / 3].resolution - 1) as f32);
        let k0 = lp * 2;
        for g in 0..TILE / 8 {
            let v0 = 8 * g;
            let ix = &cur.ix[g];
            let (fu, fv) = (cur.fu[g], cur.fv[g]);
            let wus = [_mm256_permutevar8x32_ps(fu, dup_lo), _mm256_permutevar8x32_ps(fu, dup_hi)];
            let wvs = [_mm256_permutevar8x32_ps(fv, dup_lo), _mm256_permutevar8x32_ps(fv, dup_hi)];
            // Same corners and weights for every table: only the loads differ.
            for t in 0..N {
                let base = bases[t];
                // SAFETY: entries are in range by construction (clamped cells, masked hashes), and a
                // table's f32 storage is only 4-aligned, hence the unaligned reads.
                let ld = |i: i32| unsafe { std::ptr::read_unaligned(base.add(i as usize)) };
                let load = |c: &[i32; 8]| -> [__m256; 2] {
                    let lo = _mm256_setr_epi64x(ld(c[0]), ld(c[1]), ld(c[2]), ld(c[3]));
                    let hi = _mm256_setr_epi64x(ld(c[4]), ld(c[5]), ld(c[6]), ld(c[7]));
                    [_mm256_castsi256_ps(lo), _mm256_castsi256_ps(hi)]
                };
                let (c00, c10, c01, c11) = (load(&ix[0]), load(&ix[1]), load(&ix[2]), load(&ix[3]));
                let mut f = [_mm256_setzero_ps(); 2];
                let mut du = [_mm256_setzero_ps(); 2];
                let mut dv = [_mm256_setzero_ps(); 2];
                for i in 0..2 {
                    let d_lo = _mm256_sub_ps(c10[i], c00[i]);
                    let d_hi = _mm256_sub_ps(c11[i], c01[i]);
                    let lo = _mm256_fmadd_ps(wus[i], d_lo, c00[i]);
                    let hi = _mm256_fmadd_ps(wus[i], d_hi, c01[i]);
                    let dlh = _mm256_sub_ps(hi, lo);
                    f[i] = _mm256_fmadd_ps(wvs[i], dlh, lo);
                    du[i] = _mm256_mul_ps(_mm256_fmadd_ps(wvs[i], _mm256_sub_ps(d_hi, d_lo), d_lo), scale);
                    dv[i] = _mm256_mul_ps(dlh, scale);
                }
                let (f0, f1) = deinterleave(f[0], f[1]);
                // SAFETY: the output slices hold d · TILE (features) and 2 · d · TILE (derivatives)
                // values (checked by the callers).
                unsafe {
                    _mm256_storeu_ps(fps[t].add(k0 * TILE + v0), f0);
                    _mm256_storeu_ps(fps[t].add((k0 + 1) * TILE + v0), f1);
                    if let Some(dps) = dps {
                        let dp = dps[t];
                        let ((du0, du1), (dv0, dv1)) = (deinterleave(du[0], du[1]), deinterleave(dv[0], dv[1]));
                        _mm256_storeu_ps(dp.add(2 * k0 * TILE + v0), du0);
                        _mm256_storeu_ps(dp.add((2 * k0 + 1) * TILE + v0), dv0);
                        _mm256_storeu_ps(dp.add((2 * k0 + 2) * TILE + v0), du1);
                        _mm256_storeu_ps(dp.add((2 * k0 + 3) * TILE + v0), dv1);
                    }
                }
            }
        }
    };
    unsafe { for_each_plane_avx2(layout, pts, bases, each_plane) };
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use s3slam_math::Rng;

    /// On a table of O(1) features (the trained regime; tiny initial features would hide relative
    /// errors) every ISA's tile encoding, alone and paired, equals the portable one to 1e-6 relative:
    /// the SIMD kernels only fuse multiply-adds the portable path rounds twice.
    #[test]
    fn simd_tile_encoding_matches_portable_on_unit_features() {
        let cfg = FieldConfig {
            levels: 6,
            log2_table_size: 10,
            base_resolution: 4,
            finest_cell_m: 0.02,
            ..FieldConfig::default()
        };
        let mut encs = [1u64, 2].map(|seed| TriPlaneEncoding::new(&cfg, 1.0, &mut Rng::new(seed)).unwrap());
        let mut rng = Rng::new(3);
        for enc in &mut encs {
            enc.table.iter_mut().for_each(|v| *v = rng.uniform_f32(-1.0, 1.0));
        }
        assert!(encs[0].layout.levels.iter().any(|l| l.hashed) && encs[0].layout.levels.iter().any(|l| !l.hashed));
        let pts: Vec<f32> = (0..3 * TILE).map(|_| rng.next_f32()).collect();
        let d = encs[0].dim();
        let close = |a: &[f32], r: &[f32], what: &str| {
            for (i, (a, r)) in a.iter().zip(r).enumerate() {
                assert!((a - r).abs() <= 1e-6 * (1.0 + r.abs()) * 8.0, "{what} {i}: {a} vs {r}");
            }
        };
        let refs = encs.each_ref().map(|enc| {
            let (mut f, mut df) = (vec![0.0; d * TILE], vec![0.0; 2 * d * TILE]);
            enc.encode_tile_portable(&pts, &mut f, Some(&mut df));
            (f, df)
        });
        for isa in Isa::available() {
            let (mut fa, mut fb) = (vec![f32::NAN; d * TILE], vec![f32::NAN; d * TILE]);
            let (mut da, mut db) = (vec![f32::NAN; 2 * d * TILE], vec![f32::NAN; 2 * d * TILE]);
            TriPlaneEncoding::encode_tile_pair(
                isa,
                [&encs[0], &encs[1]],
                &pts,
                [&mut fa, &mut fb],
                Some([&mut da, &mut db]),
            );
            close(&fa, &refs[0].0, &format!("{isa:?} pair feat a"));
            close(&fb, &refs[1].0, &format!("{isa:?} pair feat b"));
            // Derivatives carry the level's scale N − 1 (up to 49 here): relative to it.
            close(&da, &refs[0].1, &format!("{isa:?} pair dfeat a"));
            close(&db, &refs[1].1, &format!("{isa:?} pair dfeat b"));
            let mut f = vec![f32::NAN; d * TILE];
            encs[1].encode_tile(isa, &pts, &mut f, None);
            assert_eq!(f, fb, "{isa:?}: the single-table kernel equals the paired one");
        }
    }

    /// Every ISA's tile encoding equals the portable one (features and spatial derivatives), on dense
    /// and hashed levels, including points on the box faces and on cell vertices.
    #[test]
    fn simd_tile_encoding_matches_portable() {
        let cfg = FieldConfig {
            levels: 8,
            log2_table_size: 12,
            base_resolution: 5,
            finest_cell_m: 0.01,
            ..FieldConfig::default()
        };
        let enc = TriPlaneEncoding::new(&cfg, 1.0, &mut Rng::new(1)).unwrap();
        assert!(enc.layout.levels.iter().any(|l| l.hashed));
        let mut rng = Rng::new(2);
        let mut pts = vec![0.0f32; 3 * TILE];
        for v in pts.iter_mut() {
            *v = rng.next_f32();
        }
        pts[0] = 1.0;
        pts[TILE + 1] = 0.0;
        pts[2 * TILE + 2] = 0.5; // a vertex of every even resolution's grid
        let d = enc.dim();
        let mut f_ref = vec![0.0; d * TILE];
        let mut df_ref = vec![0.0; 2 * d * TILE];
        enc.encode_tile_portable(&pts, &mut f_ref, Some(&mut df_ref));
        for isa in Isa::available() {
            let mut f = vec![f32::NAN; d * TILE];
            let mut df = vec![f32::NAN; 2 * d * TILE];
            enc.encode_tile(isa, &pts, &mut f, Some(&mut df));
            for (i, (a, r)) in f.iter().zip(&f_ref).enumerate() {
                assert!((a - r).abs() <= 1e-6, "{isa:?} feat {i}: {a} vs {r}");
            }
            for (i, (a, r)) in df.iter().zip(&df_ref).enumerate() {
                assert!((a - r).abs() <= 1e-5 * (1.0 + r.abs()), "{isa:?} dfeat {i}: {a} vs {r}");
            }
            let mut f2 = vec![f32::NAN; d * TILE];
            enc.encode_tile(isa, &pts, &mut f2, None);
            assert_eq!(f, f2);
        }
        // The two-encoding kernel: each output equals that encoding's own tile encoding.
        let enc_b = TriPlaneEncoding::new(&cfg, 1.0, &mut Rng::new(5)).unwrap();
        let mut fb_ref = vec![0.0; d * TILE];
        let mut dfb_ref = vec![0.0; 2 * d * TILE];
        enc_b.encode_tile_portable(&pts, &mut fb_ref, Some(&mut dfb_ref));
        for isa in Isa::available() {
            for with_df in [false, true] {
                let mut f = [vec![f32::NAN; d * TILE], vec![f32::NAN; d * TILE]];
                let mut df = [vec![0.0; 2 * d * TILE], vec![0.0; 2 * d * TILE]];
                let [fa, fb] = &mut f;
                let [da, db] = &mut df;
                TriPlaneEncoding::encode_tile_pair(
                    isa,
                    [&enc, &enc_b],
                    &pts,
                    [&mut fa[..], &mut fb[..]],
                    with_df.then_some([&mut da[..], &mut db[..]]),
                );
                for (k, (fr, dr)) in [(&f_ref, &df_ref), (&fb_ref, &dfb_ref)].into_iter().enumerate() {
                    for (i, (a, r)) in f[k].iter().zip(fr).enumerate() {
                        assert!((a - r).abs() <= 1e-6, "{isa:?} pair {k} feat {i}: {a} vs {r}");
                    }
                    if with_df {
                        for (i, (a, r)) in df[k].iter().zip(dr).enumerate() {
                            assert!((a - r).abs() <= 1e-5 * (1.0 + r.abs()), "{isa:?} pair {k} dfeat {i}: {a} vs {r}");
                        }
                    }
                }
            }
        }
    }

    /// The fused two-encoding table backward and the one-encoding backward (every ISA) equal each
    /// encoding's portable backward: random points, ray-like runs of samples in the same cell, inactive
    /// lanes between and inside runs, dense and hashed levels. Gradients agree to rounding (1e-5
    /// relative: the run kernels sum a run as a tree), the touched blocks exactly.
    #[test]
    fn table_backward_kernels_match_portable() {
        let cfg = FieldConfig {
            levels: 8,
            log2_table_size: 12,
            base_resolution: 5,
            finest_cell_m: 0.01,
            ..FieldConfig::default()
        };
        let ea = TriPlaneEncoding::new(&cfg, 1.0, &mut Rng::new(1)).unwrap();
        let eb = TriPlaneEncoding::new(&cfg, 1.0, &mut Rng::new(7)).unwrap();
        let d = ea.dim();
        let mut rng = Rng::new(3);
        for case in 0..3 {
            let mut pts = vec![0.0f32; 3 * TILE];
            let o = [0, 1, 2].map(|_| rng.uniform_f32(0.2, 0.8));
            let dir = [0, 1, 2].map(|_| rng.uniform_f32(-1.0, 1.0));
            for s in 0..TILE {
                for a in 0..3 {
                    pts[a * TILE + s] = if case == 0 {
                        rng.next_f32()
                    } else {
                        // Steps of 2 mm along a ray: long runs at coarse levels, short at fine ones.
                        (o[a] + dir[a] * 0.002 * s as f32).clamp(0.0, 1.0)
                    };
                }
            }
            let active: Vec<bool> =
                (0..TILE).map(|s| case != 2 || !(s % 7 == 3 || (20..23).contains(&s) || s == 63)).collect();
            for s in 0..TILE {
                if !active[s] {
                    for a in 0..3 {
                        pts[a * TILE + s] = 0.0;
                    }
                }
            }
            let df: [Vec<f32>; 2] = [0, 1].map(|_| {
                (0..d * TILE).map(|k| if active[k % TILE] { rng.uniform_f32(-1.0, 1.0) } else { 0.0 }).collect()
            });
            let entries = ea.layout.total_entries;
            let mut want = [TableGrads::new(entries, 2), TableGrads::new(entries, 2)];
            ea.backward_tile_table(Isa::Scalar, &pts, &active, &df[0], &mut want[0]);
            eb.backward_tile_table(Isa::Scalar, &pts, &active, &df[1], &mut want[1]);
            for isa in Isa::available() {
                for fused in [true, false] {
                    let mut got = [TableGrads::new(entries, 2), TableGrads::new(entries, 2)];
                    let [g0, g1] = &mut got;
                    // Twice: accumulation adds onto existing gradients.
                    for _ in 0..2 {
                        if fused {
                            let (d, g) = ([&df[0][..], &df[1][..]], [&mut *g0, &mut *g1]);
                            backward_tile_tables_pair(isa, [&ea, &eb], &pts, &active, d, g);
                        } else {
                            ea.backward_tile_table(isa, &pts, &active, &df[0], g0);
                            eb.backward_tile_table(isa, &pts, &active, &df[1], g1);
                        }
                    }
                    for k in 0..2 {
                        assert_eq!(got[k].marks, want[k].marks, "{isa:?} fused {fused} case {case} marks");
                        for (i, (a, w)) in got[k].g.iter().zip(&want[k].g).enumerate() {
                            assert!(
                                (a - 2.0 * w).abs() <= 1e-5 * (1.0 + w.abs()),
                                "{isa:?} fused {fused} case {case} enc {k} entry value {i}: {a} vs 2 x {w}"
                            );
                        }
                    }
                }
            }
        }
    }
}
