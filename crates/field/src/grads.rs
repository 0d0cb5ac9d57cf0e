//! Gradient accumulators of the field's parameters (the backward of paper eq. 1–2 and §3.3): sparse
//! table gradients that never zero a whole table, and dense decoder gradients; deterministic merging.
//!
//! A table accumulator is a dense f32 buffer the size of the table plus a bitset over blocks of
//! [`BLOCK_ENTRIES`] entries. The buffer is written in full once, when it is made (every page resident
//! from then on, advised as huge pages, crates/field/NOTES.md "Huge pages"); after that, scatters set the
//! block's bit unconditionally (no branch), and clearing, merging and the lazy Adam visit only marked
//! blocks. Gradients are sums over samples (the caller scales by its loss normalisation).

use crate::FieldError;
use crate::hugemem::{huge_copy, huge_vec};

/// Entries per accumulation block of the sparse table gradients (one 64-byte line for F = 2).
pub(crate) const BLOCK_ENTRIES: usize = 8;

/// Sparse gradient accumulator of one encoding's table.
#[derive(Debug)]
pub(crate) struct TableGrads {
    pub(crate) features: usize,
    /// Dense gradient buffer (entries · F).
    pub(crate) g: Vec<f32>,
    /// One bit per block of `BLOCK_ENTRIES` entries: set if any entry of the block may be non-zero.
    pub(crate) marks: Vec<u64>,
}

/// Sets the bit of `entry`'s block in a `TableGrads::marks` bitset (for loops that hold the slice
/// rather than the `TableGrads`).
#[inline(always)]
pub(crate) fn mark_block(marks: &mut [u64], entry: usize) {
    let b = entry / BLOCK_ENTRIES;
    marks[b >> 6] |= 1u64 << (b & 63);
}

/// Sets the bit of every block of [`BLOCK_ENTRIES`] entries (`per_entry` values each) in which some value
/// is not zero, as `nonzero` judges (the checkpoint's block-sparse tables, docs/formats.md §Checkpoint).
pub(crate) fn mark_nonzero_blocks<T: Copy>(
    values: &[T],
    per_entry: usize,
    marks: &mut [u64],
    nonzero: impl Fn(T) -> bool,
) {
    for (b, block) in values.chunks(BLOCK_ENTRIES * per_entry).enumerate() {
        if block.iter().any(|&v| nonzero(v)) {
            mark_block(marks, b * BLOCK_ENTRIES);
        }
    }
}

/// True unless every bit of `v` is zero: −0.0 counts as a value, so that storing only non-zero blocks
/// round-trips bit for bit.
#[inline]
pub(crate) fn f32_nonzero(v: f32) -> bool {
    v.to_bits() != 0
}

impl Clone for TableGrads {
    fn clone(&self) -> Self {
        Self { features: self.features, g: huge_copy(&self.g), marks: self.marks.clone() }
    }
}

impl TableGrads {
    pub(crate) fn new(entries: usize, features: usize) -> Self {
        let blocks = entries.div_ceil(BLOCK_ENTRIES);
        Self { features, g: huge_vec(entries * features, 0.0), marks: vec![0; blocks.div_ceil(64)] }
    }

    /// Adds `acc[c][f]` to feature `f` of entry `e[c]` for the 4 corners.
    #[inline(always)]
    pub(crate) fn add_corners<const F: usize>(&mut self, e: &[usize; 4], acc: &[[f32; F]; 4]) {
        for c in 0..4 {
            let base = e[c] * F;
            for f in 0..F {
                self.g[base + f] += acc[c][f];
            }
            self.mark(e[c]);
        }
    }

    /// Marks the block of `entry` as possibly non-zero (every scatter calls this, without a branch).
    #[inline(always)]
    pub(crate) fn mark(&mut self, entry: usize) {
        mark_block(&mut self.marks, entry);
    }

    /// Calls `visit(first_entry, entry_count)` for every marked block, in increasing order.
    pub(crate) fn for_each_block(marks: &[u64], entries: usize, mut visit: impl FnMut(usize, usize)) {
        for (w, &word) in marks.iter().enumerate() {
            let mut bits = word;
            while bits != 0 {
                let b = w * 64 + bits.trailing_zeros() as usize;
                bits &= bits - 1;
                let first = b * BLOCK_ENTRIES;
                visit(first, BLOCK_ENTRIES.min(entries - first));
            }
        }
    }

    pub(crate) fn entries(&self) -> usize {
        self.g.len() / self.features
    }

    fn merge(&mut self, other: &TableGrads) {
        let f_n = self.features;
        let (g, og) = (&mut self.g, &other.g);
        Self::for_each_block(&other.marks, other.entries(), |first, n| {
            for i in first * f_n..(first + n) * f_n {
                g[i] += og[i];
            }
        });
        for (a, b) in self.marks.iter_mut().zip(&other.marks) {
            *a |= *b;
        }
    }

    pub(crate) fn clear(&mut self) {
        let f_n = self.features;
        let entries = self.entries();
        let g = &mut self.g;
        Self::for_each_block(&self.marks, entries, |first, n| g[first * f_n..(first + n) * f_n].fill(0.0));
        self.marks.fill(0);
    }

    /// True when every touched entry's gradient is finite (visits only marked blocks).
    fn is_finite(&self) -> bool {
        let f_n = self.features;
        let mut finite = true;
        Self::for_each_block(&self.marks, self.entries(), |first, n| {
            finite &= self.g[first * f_n..(first + n) * f_n].iter().all(|v| v.is_finite());
        });
        finite
    }

    /// Bytes allocated (all resident: the buffer is written in full when made).
    fn allocated_bytes(&self) -> usize {
        self.g.capacity() * size_of::<f32>() + self.marks.capacity() * size_of::<u64>()
    }

    /// Entries with a non-zero gradient.
    fn nonzero_entries(&self) -> usize {
        let f_n = self.features;
        let mut count = 0;
        Self::for_each_block(&self.marks, self.entries(), |first, n| {
            count += (first..first + n).filter(|e| self.g[e * f_n..(e + 1) * f_n].iter().any(|&v| v != 0.0)).count();
        });
        count
    }
}

/// Sizes of a field's gradient buffers: what [`FieldGrads::zeros`] needs.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct GradShape {
    /// Entries of the geometry table.
    pub geometry_entries: usize,
    /// Entries of the colour table.
    pub colour_entries: usize,
    /// Features per table entry F (both tables).
    pub features: usize,
    /// Parameters of the SDF decoder.
    pub sdf_decoder_params: usize,
    /// Parameters of the colour decoder.
    pub colour_decoder_params: usize,
}

/// Gradients of every field parameter: sparse for both tables, dense for both decoders.
///
/// Make one per thread ([`crate::Field::new_grads`]) (or, for results independent of the thread count, one per fixed chunk group),
/// pass it to [`Field::backward`], then [`FieldGrads::merge`] them in a fixed order and hand the sum
/// to [`crate::FieldOptimizer::step`]. [`FieldGrads::clear`] costs O(touched entries).
#[derive(Clone, Debug)]
pub struct FieldGrads {
    pub(crate) geo: TableGrads,
    pub(crate) col: TableGrads,
    pub(crate) sdf_mlp: Vec<f32>,
    pub(crate) col_mlp: Vec<f32>,
}

impl FieldGrads {
    /// Zero gradients of the given shape (for a field's, [`crate::Field::new_grads`]).
    pub fn zeros(shape: &GradShape) -> Self {
        Self {
            geo: TableGrads::new(shape.geometry_entries, shape.features),
            col: TableGrads::new(shape.colour_entries, shape.features),
            sdf_mlp: vec![0.0; shape.sdf_decoder_params],
            col_mlp: vec![0.0; shape.colour_decoder_params],
        }
    }

    /// The sizes of these accumulators.
    pub fn shape(&self) -> GradShape {
        GradShape {
            geometry_entries: self.geo.entries(),
            colour_entries: self.col.entries(),
            features: self.geo.features,
            sdf_decoder_params: self.sdf_mlp.len(),
            colour_decoder_params: self.col_mlp.len(),
        }
    }

    /// `Incompatible` unless these accumulators have shape `want` (the field's, for a backward pass or
    /// an optimiser step).
    pub(crate) fn check_shape(&self, want: &GradShape) -> Result<(), FieldError> {
        if self.shape() == *want { Ok(()) } else { Err(FieldError::Incompatible { what: "FieldGrads" }) }
    }

    /// Adds `other` into `self`. Merging a fixed list in a fixed order is deterministic.
    pub fn merge(&mut self, other: &FieldGrads) -> Result<(), FieldError> {
        if self.shape() != other.shape() {
            return Err(FieldError::Incompatible { what: "FieldGrads in merge" });
        }
        self.geo.merge(&other.geo);
        self.col.merge(&other.col);
        for (a, b) in self.sdf_mlp.iter_mut().zip(&other.sdf_mlp) {
            *a += b;
        }
        for (a, b) in self.col_mlp.iter_mut().zip(&other.col_mlp) {
            *a += b;
        }
        Ok(())
    }

    /// Zeroes everything; visits only touched table blocks.
    pub fn clear(&mut self) {
        self.geo.clear();
        self.col.clear();
        self.sdf_mlp.fill(0.0);
        self.col_mlp.fill(0.0);
    }

    /// True when every gradient is finite: the optimiser refuses a step otherwise. Costs
    /// O(touched entries + decoder parameters).
    pub fn is_finite(&self) -> bool {
        self.geo.is_finite()
            && self.col.is_finite()
            && self.sdf_mlp.iter().all(|v| v.is_finite())
            && self.col_mlp.iter().all(|v| v.is_finite())
    }

    /// Bytes allocated by the accumulators, all of them resident (the table buffers are written in
    /// full when made).
    pub fn allocated_bytes(&self) -> usize {
        self.geo.allocated_bytes()
            + self.col.allocated_bytes()
            + (self.sdf_mlp.capacity() + self.col_mlp.capacity()) * size_of::<f32>()
    }

    /// Table entries (geometry + colour) with a non-zero gradient.
    pub fn touched_entries(&self) -> usize {
        self.geo.nonzero_entries() + self.col.nonzero_entries()
    }

    /// Dense view of the geometry table gradient (entries · F), for tests and diagnostics.
    pub fn geometry_table(&self) -> &[f32] {
        &self.geo.g
    }

    /// Dense view of the colour table gradient (entries · F).
    pub fn colour_table(&self) -> &[f32] {
        &self.col.g
    }

    /// SDF decoder gradient (flat, parameter layout of [`crate::Mlp`]).
    pub fn sdf_decoder(&self) -> &[f32] {
        &self.sdf_mlp
    }

    /// Colour decoder gradient.
    pub fn colour_decoder(&self) -> &[f32] {
        &self.col_mlp
    }
}
