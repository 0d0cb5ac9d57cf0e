//! Adam for the field (paper appendix A; docs/model.md §Optimisation): dense on the decoders; lazy (sparse)
//! on the tables, where only entries with a non-zero gradient in this step are updated, each with its own
//! step count for the bias correction. Dense Adam on the tables (every entry, one global step) is the
//! reference.
//!
//! Update of one parameter with gradient g at step t:
//! `m = β₁m + (1−β₁)g`, `v = β₂v + (1−β₂)g²`, `θ −= lr · (m/(1−β₁ᵗ)) / (√(v/(1−β₂ᵗ)) + ε)`.

use rayon::prelude::*;

use crate::FieldError;
use crate::encoding::TriPlaneEncoding;
use crate::field::Field;
use crate::grads::{BLOCK_ENTRIES, FieldGrads, TableGrads};
use crate::hugemem::huge_vec;
use crate::mlp::Mlp;

/// How the tables are updated.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum TableAdamMode {
    /// Only entries touched this step, with per-entry step counts (the default).
    Lazy,
    /// Every entry every step, one global step count (the reference; slow on large tables).
    Dense,
}

#[derive(Clone, Copy, Debug)]
struct Hyper {
    lr: f32,
    beta1: f32,
    beta2: f32,
    eps: f32,
}

impl Hyper {
    #[inline(always)]
    fn update(&self, p: &mut f32, m: &mut f32, v: &mut f32, g: f32, bc1: f32, bc2: f32) {
        *m = self.beta1 * *m + (1.0 - self.beta1) * g;
        *v = self.beta2 * *v + (1.0 - self.beta2) * g * g;
        *p -= self.lr * (*m / bc1) / ((*v / bc2).sqrt() + self.eps);
    }

    fn corrections(&self, t: u32) -> (f32, f32) {
        let t = t.min(i32::MAX as u32) as i32;
        (1.0 - self.beta1.powi(t), 1.0 - self.beta2.powi(t))
    }
}

/// Adam moments of one table.
#[derive(Clone, Debug)]
pub(crate) struct TableState {
    pub(crate) m: Vec<f32>,
    pub(crate) v: Vec<f32>,
    /// Per-entry step counts (lazy mode); the dense mode uses `global_step`.
    pub(crate) steps: Vec<u32>,
    pub(crate) global_step: u32,
    /// Bias corrections by step count (index t), for the betas in `bc_betas`; extended as steps grow
    /// and no longer once both corrections round to 1 (every later t reads as (1, 1)).
    bc_table: Vec<(f32, f32)>,
    bc_betas: (f32, f32),
}

impl TableState {
    fn new(enc: &TriPlaneEncoding) -> Self {
        let n = enc.table.len();
        Self {
            m: huge_vec(n, 0.0),
            v: huge_vec(n, 0.0),
            steps: huge_vec(enc.layout.total_entries, 0),
            global_step: 0,
            bc_table: Vec::new(),
            bc_betas: (f32::NAN, f32::NAN),
        }
    }

    /// Makes `bc_table` cover steps up to `global_step` (or up to saturation) for the betas of `h`:
    /// per-entry `powi` calls were the lazy step's largest cost.
    fn extend_corrections(&mut self, h: Hyper) {
        if self.bc_betas != (h.beta1, h.beta2) {
            self.bc_table.clear();
            self.bc_betas = (h.beta1, h.beta2);
        }
        if self.bc_table.is_empty() {
            self.bc_table.push((f32::NAN, f32::NAN)); // t = 0 is never used
        }
        while self.bc_table.len() <= self.global_step as usize {
            if self.bc_table.last() == Some(&(1.0, 1.0)) {
                break;
            }
            let t = self.bc_table.len() as u32;
            self.bc_table.push(h.corrections(t));
        }
    }

    /// Entries per parallel work item: a whole number of mark words.
    const GROUP_ENTRIES: usize = 64 * BLOCK_ENTRIES * 16;

    fn step_lazy(&mut self, table: &mut [f32], grads: &TableGrads, h: Hyper) {
        let f_n = grads.features;
        let group = Self::GROUP_ENTRIES;
        let words = group / (64 * BLOCK_ENTRIES);
        self.global_step += 1;
        self.extend_corrections(h);
        let bc_table = &self.bc_table;
        table
            .par_chunks_mut(group * f_n)
            .zip(self.m.par_chunks_mut(group * f_n))
            .zip(self.v.par_chunks_mut(group * f_n))
            .zip(self.steps.par_chunks_mut(group))
            .zip(grads.marks.par_chunks(words))
            .zip(grads.g.par_chunks(group * f_n))
            .for_each(|(((((p, m), v), steps), marks), g)| {
                TableGrads::for_each_block(marks, steps.len(), |first, n| {
                    for e in first..first + n {
                        let r = e * f_n..(e + 1) * f_n;
                        if g[r.clone()].iter().all(|&x| x == 0.0) {
                            continue;
                        }
                        steps[e] += 1;
                        let (bc1, bc2) = bc_table.get(steps[e] as usize).copied().unwrap_or((1.0, 1.0));
                        for i in r {
                            h.update(&mut p[i], &mut m[i], &mut v[i], g[i], bc1, bc2);
                        }
                    }
                });
            });
    }

    fn step_dense(&mut self, table: &mut [f32], grads: &TableGrads, h: Hyper) {
        self.global_step += 1;
        let (bc1, bc2) = h.corrections(self.global_step);
        for s in self.steps.iter_mut() {
            *s = self.global_step;
        }
        for i in 0..table.len() {
            h.update(&mut table[i], &mut self.m[i], &mut self.v[i], grads.g[i], bc1, bc2);
        }
    }
}

/// Adam moments of one decoder.
#[derive(Clone, Debug)]
pub(crate) struct DenseState {
    pub(crate) m: Vec<f32>,
    pub(crate) v: Vec<f32>,
    pub(crate) step: u32,
}

impl DenseState {
    fn new(mlp: &Mlp) -> Self {
        Self { m: vec![0.0; mlp.param_count()], v: vec![0.0; mlp.param_count()], step: 0 }
    }

    fn step(&mut self, params: &mut [f32], g: &[f32], h: Hyper) {
        self.step += 1;
        let (bc1, bc2) = h.corrections(self.step);
        for i in 0..params.len() {
            h.update(&mut params[i], &mut self.m[i], &mut self.v[i], g[i], bc1, bc2);
        }
    }
}

/// Adam over every field parameter (learning rates and betas from the [`crate::FieldConfig`]).
#[derive(Clone, Debug)]
pub struct FieldOptimizer {
    /// Table update mode (lazy by default).
    pub mode: TableAdamMode,
    pub(crate) geo: TableState,
    pub(crate) col: TableState,
    pub(crate) sdf: DenseState,
    pub(crate) colour: DenseState,
}

impl FieldOptimizer {
    /// Zero moments shaped for `field`, lazy tables.
    pub fn new(field: &Field) -> Self {
        Self {
            mode: TableAdamMode::Lazy,
            geo: TableState::new(&field.geometry),
            col: TableState::new(&field.colour),
            sdf: DenseState::new(&field.sdf_mlp),
            colour: DenseState::new(&field.colour_mlp),
        }
    }

    pub(crate) fn check_shape(&self, field: &Field) -> Result<(), FieldError> {
        let ok = self.geo.m.len() == field.geometry.table.len()
            && self.col.m.len() == field.colour.table.len()
            && self.sdf.m.len() == field.sdf_mlp.param_count()
            && self.colour.m.len() == field.colour_mlp.param_count();
        if ok { Ok(()) } else { Err(FieldError::Incompatible { what: "FieldOptimizer" }) }
    }

    /// Bytes of the optimiser state: both moments of every parameter and the tables' step counts.
    pub fn memory_bytes(&self) -> usize {
        let table = |t: &TableState| (t.m.capacity() + t.v.capacity() + t.steps.capacity()) * size_of::<f32>();
        let dense = |d: &DenseState| (d.m.capacity() + d.v.capacity()) * size_of::<f32>();
        table(&self.geo) + table(&self.col) + dense(&self.sdf) + dense(&self.colour)
    }

    /// Steps taken.
    pub fn steps(&self) -> u32 {
        self.sdf.step
    }

    /// One Adam step of every parameter from `grads` (sums over the batch). Does not clear `grads`.
    /// Refuses (with [`FieldError::NonFiniteGradient`], nothing changed) when a gradient is not finite.
    /// The lazy table update runs in parallel on the current rayon pool (entries are independent, so
    /// the result does not depend on the thread count).
    pub fn step(&mut self, field: &mut Field, grads: &FieldGrads) -> Result<(), FieldError> {
        self.check_shape(field)?;
        grads.check_shape(&field.grad_shape())?;
        // A non-finite gradient would poison the parameters and both moments for good: refuse the
        // whole step before touching anything, so the caller keeps the last good state.
        if !grads.is_finite() {
            return Err(FieldError::NonFiniteGradient);
        }
        let c = &field.cfg;
        let enc = Hyper { lr: c.lr_encoding, beta1: c.beta1, beta2: c.beta2, eps: c.eps_encoding };
        let dec = Hyper { lr: c.lr_decoder, beta1: c.beta1, beta2: c.beta2, eps: c.eps_decoder };
        for (state, table, g) in [
            (&mut self.geo, &mut field.geometry.table, &grads.geo),
            (&mut self.col, &mut field.colour.table, &grads.col),
        ] {
            match self.mode {
                TableAdamMode::Lazy => state.step_lazy(table, g, enc),
                TableAdamMode::Dense => state.step_dense(table, g, enc),
            }
        }
        self.sdf.step(&mut field.sdf_mlp.params, &grads.sdf_mlp, dec);
        self.colour.step(&mut field.colour_mlp.params, &grads.col_mlp, dec);
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The cached bias corrections equal the direct ones, saturate at exactly (1, 1), and follow a
    /// change of betas.
    #[test]
    fn correction_table_matches_direct_formula() {
        let cfg = crate::FieldConfig::default();
        let h = Hyper { lr: 1e-2, beta1: cfg.beta1, beta2: cfg.beta2, eps: 1e-15 };
        let mut st = TableState {
            m: Vec::new(),
            v: Vec::new(),
            steps: Vec::new(),
            global_step: 100_000,
            bc_table: Vec::new(),
            bc_betas: (f32::NAN, f32::NAN),
        };
        st.extend_corrections(h);
        assert!(st.bc_table.len() < 100_000, "saturates early");
        assert_eq!(st.bc_table.last(), Some(&(1.0, 1.0)));
        for t in 1..100_000u32 {
            let cached = st.bc_table.get(t as usize).copied().unwrap_or((1.0, 1.0));
            // black_box: a constant-folded powi may round differently from the runtime one.
            assert_eq!(cached, h.corrections(std::hint::black_box(t)), "t = {t}");
        }
        let h2 = Hyper { beta2: 0.999, ..h };
        st.global_step = 10;
        st.extend_corrections(h2);
        assert_eq!(st.bc_table.len(), 11);
        assert_eq!(st.bc_table[10], h2.corrections(std::hint::black_box(10)));
    }
}
