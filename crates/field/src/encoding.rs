//! Multi-resolution sparse tri-plane encoding (paper §3.1–3.2, eq. 1–2; DESIGN §4.2): three 2D grids
//! (xy, xz, yz) per level, dense or hashed tables of F features per vertex, bilinear interpolation.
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

use crate::config::{EncodingLayout, FieldConfig, PLANE_AXES};
use crate::grads::TableGrads;
use crate::hugemem::{huge_copy, huge_vec};
use crate::simd::TILE;
use crate::FieldError;

/// Entries per accumulation block of the sparse table gradients (one 64-byte line for F = 2).
pub(crate) const BLOCK_ENTRIES: usize = 8;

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
    pub(crate) fn encode_tile(&self, pts: &[f32], feat: &mut [f32], mut dfeat: Option<&mut [f32]>) {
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
    /// bilinear weights into the sparse accumulator, for lanes with `active[s]`. Consecutive samples in
    /// the same cell (the common case along a ray at coarse levels) are combined in registers first.
    pub(crate) fn backward_tile_table(
        &self,
        pts: &[f32],
        active: &[bool],
        d_feat: &[f32],
        grads: &mut TableGrads,
    ) {
        let f_n = self.layout.features;
        for (l, lv) in self.layout.levels.iter().enumerate() {
            let scale = (lv.resolution - 1) as f32;
            let max_cell = lv.resolution - 2;
            for (p, &(a, b)) in PLANE_AXES.iter().enumerate() {
                let k0 = (l * 3 + p) * f_n;
                let plane_off = lv.offset + p * lv.entries_per_plane;
                let (pu, pv) = (&pts[a * TILE..(a + 1) * TILE], &pts[b * TILE..(b + 1) * TILE]);
                let mut cur: Option<(u32, u32)> = None;
                let mut acc = [[0.0f32; 8]; 4];
                for s in 0..TILE {
                    if !active[s] {
                        continue;
                    }
                    let (u, v) = (pu[s] * scale, pv[s] * scale);
                    let iu = (u as u32).min(max_cell);
                    let iv = (v as u32).min(max_cell);
                    let (fu, fv) = (u - iu as f32, v - iv as f32);
                    if cur != Some((iu, iv)) {
                        if let Some((cu, cv)) = cur {
                            let e = corner_entries(&self.layout, lv.hashed, lv.resolution, plane_off, cu, cv);
                            grads.add_corners(&e, &acc, f_n);
                        }
                        cur = Some((iu, iv));
                        acc = [[0.0; 8]; 4];
                    }
                    let w = [(1.0 - fu) * (1.0 - fv), fu * (1.0 - fv), (1.0 - fu) * fv, fu * fv];
                    for f in 0..f_n {
                        let g = d_feat[(k0 + f) * TILE + s];
                        for c in 0..4 {
                            acc[c][f] += w[c] * g;
                        }
                    }
                }
                if let Some((cu, cv)) = cur {
                    let e = corner_entries(&self.layout, lv.hashed, lv.resolution, plane_off, cu, cv);
                    grads.add_corners(&e, &acc, f_n);
                }
            }
        }
    }
}

/// Table entries of the 4 corners (00, 10, 01, 11) of cell (iu, iv) of one plane.
#[inline(always)]
fn corner_entries(
    layout: &EncodingLayout,
    hashed: bool,
    n: u32,
    plane_off: usize,
    iu: u32,
    iv: u32,
) -> [usize; 4] {
    if hashed {
        let h = |u: u32, v: u32| plane_off + ((u ^ v.wrapping_mul(crate::config::HASH_PRIME)) & layout.hash_mask) as usize;
        [h(iu, iv), h(iu + 1, iv), h(iu, iv + 1), h(iu + 1, iv + 1)]
    } else {
        let e = plane_off + (iu + iv * n) as usize;
        let n = n as usize;
        [e, e + 1, e + n, e + n + 1]
    }
}
