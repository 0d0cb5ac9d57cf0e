//! The tiny decoders (paper §3.3, docs/model.md §Decoders): `D → 32 → 32 → O` with ReLU hidden layers and an
//! identity (SDF) or sigmoid (colour) output; forward and backward (weights, biases, inputs).
//!
//! Parameters are one flat vector `[W1 (32×D), b1, W2 (32×32), b2, W3 (O×32), b3]`, weights row-major
//! (row = output unit), so dense Adam and checkpoints treat a decoder as one tensor per piece.
//! The f64 per-sample reference (`forward_ref`, `backward_ref`) is the ground truth of the
//! finite-difference tests; the tile path runs the [`crate::simd`] kernels.

use s3slam_math::Rng;

use crate::config::HIDDEN;
use crate::simd::{Isa, TILE, gemm_tile, wgrad_tiles};

/// Output non-linearity of a decoder.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum OutputActivation {
    /// Raw output (the SDF decoder).
    Identity,
    /// Logistic sigmoid (the colour decoder).
    Sigmoid,
}

/// A 3-layer MLP `input → 32 → 32 → output`.
#[derive(Clone, Debug)]
pub struct Mlp {
    pub(crate) input: usize,
    pub(crate) output: usize,
    pub(crate) activation: OutputActivation,
    /// Flat parameters, see the module docs.
    pub(crate) params: Vec<f32>,
}

/// Offsets of the pieces inside the flat parameter vector.
#[derive(Clone, Copy, Debug)]
pub(crate) struct MlpOffsets {
    pub w1: usize,
    pub b1: usize,
    pub w2: usize,
    pub b2: usize,
    pub w3: usize,
    pub b3: usize,
    pub total: usize,
}

/// Logistic sigmoid in f32 through [`exp_f32`], so tile loops over it vectorise.
#[inline(always)]
pub(crate) fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + exp_f32(-x))
}

/// `e^x` for f32 in plain arithmetic (no libm call, so loops over it vectorise): `x = n·ln 2 + r`
/// with `|r| ≤ ln 2 / 2` (Cody–Waite split of ln 2, so `r` is accurate for large `|x|`), `e^r` by its
/// degree-7 Taylor polynomial (truncation < 1e-8), `2^n` through the exponent bits. `x` is clamped
/// to [−87, 88] (no overflow, no subnormals); NaN stays NaN.
#[inline(always)]
pub(crate) fn exp_f32(x: f32) -> f32 {
    const LN2_HI: f32 = 0.693_359_4; // 0.693359375: few mantissa bits, so n·LN2_HI is exact
    const LN2_LO: f32 = -2.121_944_4e-4;
    let x = x.clamp(-87.0, 88.0);
    let n = (x * std::f32::consts::LOG2_E + 0.5).floor();
    let r = (x - n * LN2_HI) - n * LN2_LO;
    // e^r = Σ r^k / k!, Horner form.
    let mut p = 1.0 / 5040.0;
    for c in [1.0 / 720.0, 1.0 / 120.0, 1.0 / 24.0, 1.0 / 6.0, 0.5, 1.0, 1.0] {
        p = p * r + c;
    }
    // n ∈ [−126, 127] after the clamp; NaN casts to 0 and p is NaN already.
    let scale = f32::from_bits(((n as i32 + 127) as u32) << 23);
    p * scale
}

impl Mlp {
    /// PyTorch-style init: weights and biases uniform in ±1/√fan_in, drawn from `rng`.
    pub fn new(input: usize, output: usize, activation: OutputActivation, rng: &mut Rng) -> Self {
        let mut mlp = Self { input, output, activation, params: Vec::new() };
        let o = mlp.offsets();
        mlp.params = vec![0.0; o.total];
        let ranges = [(o.w1, o.w2, input), (o.w2, o.w3, HIDDEN), (o.w3, o.total, HIDDEN)];
        for (start, end, fan_in) in ranges {
            let bound = 1.0 / (fan_in as f32).sqrt();
            for p in &mut mlp.params[start..end] {
                *p = rng.uniform_f32(-bound, bound);
            }
        }
        mlp
    }

    pub(crate) fn offsets(&self) -> MlpOffsets {
        let w1 = 0;
        let b1 = w1 + HIDDEN * self.input;
        let w2 = b1 + HIDDEN;
        let b2 = w2 + HIDDEN * HIDDEN;
        let w3 = b2 + HIDDEN;
        let b3 = w3 + self.output * HIDDEN;
        MlpOffsets { w1, b1, w2, b2, w3, b3, total: b3 + self.output }
    }

    /// Number of parameters.
    pub fn param_count(&self) -> usize {
        self.params.len()
    }

    /// The flat parameter vector.
    pub fn params(&self) -> &[f32] {
        &self.params
    }

    /// Reference forward of one sample in f64; returns (h1, h2, output) with h post-ReLU and the
    /// output post-activation.
    pub fn forward_ref(&self, x: &[f64]) -> (Vec<f64>, Vec<f64>, Vec<f64>) {
        let o = self.offsets();
        let p = &self.params;
        let layer = |w: usize, b: usize, inp: &[f64], n_out: usize, relu: bool| -> Vec<f64> {
            (0..n_out)
                .map(|m| {
                    let mut acc = p[b + m] as f64;
                    for (k, xk) in inp.iter().enumerate() {
                        acc += p[w + m * inp.len() + k] as f64 * xk;
                    }
                    if relu { acc.max(0.0) } else { acc }
                })
                .collect()
        };
        let h1 = layer(o.w1, o.b1, x, HIDDEN, true);
        let h2 = layer(o.w2, o.b2, &h1, HIDDEN, true);
        let mut out = layer(o.w3, o.b3, &h2, self.output, false);
        if self.activation == OutputActivation::Sigmoid {
            for v in &mut out {
                *v = 1.0 / (1.0 + (-*v).exp());
            }
        }
        (h1, h2, out)
    }

    /// Reference backward of one sample in f64: given dL/d(output) (post-activation), returns dL/dx
    /// and adds dL/dθ into `d_params` (same layout as the parameters).
    pub fn backward_ref(&self, x: &[f64], d_out: &[f64], d_params: &mut [f64]) -> Vec<f64> {
        let o = self.offsets();
        let p = &self.params;
        let (h1, h2, out) = self.forward_ref(x);
        let mut d3: Vec<f64> = d_out.to_vec();
        if self.activation == OutputActivation::Sigmoid {
            for (d, y) in d3.iter_mut().zip(&out) {
                *d *= y * (1.0 - y);
            }
        }
        // One layer back: grads of W, b; returns dL/d(input), masked by the input's ReLU if `mask`.
        let mut back = |w: usize, b: usize, inp: &[f64], d: &[f64], mask: bool| -> Vec<f64> {
            let n_in = inp.len();
            let mut d_in = vec![0.0; n_in];
            for (m, dm) in d.iter().enumerate() {
                d_params[b + m] += dm;
                for k in 0..n_in {
                    d_params[w + m * n_in + k] += dm * inp[k];
                    d_in[k] += dm * p[w + m * n_in + k] as f64;
                }
            }
            if mask {
                for (g, h) in d_in.iter_mut().zip(inp) {
                    if *h <= 0.0 {
                        *g = 0.0;
                    }
                }
            }
            d_in
        };
        let d2 = back(o.w3, o.b3, &h2, &d3, true);
        let d1 = back(o.w2, o.b2, &h1, &d2, true);
        back(o.w1, o.b1, x, &d1, false)
    }

    /// Tile forward: `x` (input rows × TILE) → `h1`, `h2` (32 × TILE, post-ReLU), `out` (O × TILE,
    /// post-activation).
    #[inline(always)]
    pub(crate) fn forward_tile(&self, isa: Isa, x: &[f32], h1: &mut [f32], h2: &mut [f32], out: &mut [f32]) {
        let o = self.offsets();
        let p = &self.params;
        gemm_tile(isa, &p[o.w1..], HIDDEN, self.input, x, h1, Some(&p[o.b1..]), true);
        gemm_tile(isa, &p[o.w2..], HIDDEN, HIDDEN, h1, h2, Some(&p[o.b2..]), true);
        gemm_tile(isa, &p[o.w3..], self.output, HIDDEN, h2, out, Some(&p[o.b3..]), false);
        if self.activation == OutputActivation::Sigmoid {
            for v in &mut out[..self.output * TILE] {
                *v = sigmoid(*v);
            }
        }
    }

    /// The transposed weight matrices `[W1ᵀ (D×32), W2ᵀ (32×32), W3ᵀ (32×O)]` for the input backward.
    pub(crate) fn transposed_weights(&self, out: &mut Vec<f32>) {
        let o = self.offsets();
        out.clear();
        for (w, rows, cols) in [(o.w1, HIDDEN, self.input), (o.w2, HIDDEN, HIDDEN), (o.w3, self.output, HIDDEN)] {
            for c in 0..cols {
                for r in 0..rows {
                    out.push(self.params[w + r * cols + c]);
                }
            }
        }
    }

    /// Tile backward through the layers. `d_out` holds dL/d(output) (O × TILE, post-activation) and is
    /// turned in place into dL/d(pre-activation). Writes `d_h2`, `d_h1` (32 × TILE, w.r.t. the
    /// pre-ReLU values) and, if given, `d_x` (input rows × TILE). `wt` comes from
    /// [`Mlp::transposed_weights`].
    #[allow(clippy::too_many_arguments)]
    #[inline(always)]
    pub(crate) fn backward_tile(
        &self,
        isa: Isa,
        wt: &[f32],
        h1: &[f32],
        h2: &[f32],
        out: &[f32],
        d_out: &mut [f32],
        d_h2: &mut [f32],
        d_h1: &mut [f32],
        d_x: Option<&mut [f32]>,
    ) {
        let n_o = self.output;
        if self.activation == OutputActivation::Sigmoid {
            for (d, y) in d_out[..n_o * TILE].iter_mut().zip(&out[..n_o * TILE]) {
                *d *= y * (1.0 - y);
            }
        }
        let (wt1, rest) = wt.split_at(self.input * HIDDEN);
        let (wt2, wt3) = rest.split_at(HIDDEN * HIDDEN);
        gemm_tile(isa, wt3, HIDDEN, n_o, d_out, d_h2, None, false);
        relu_mask(d_h2, h2);
        gemm_tile(isa, wt2, HIDDEN, HIDDEN, d_h2, d_h1, None, false);
        relu_mask(d_h1, h1);
        if let Some(d_x) = d_x {
            gemm_tile(isa, wt1, self.input, HIDDEN, d_h1, d_x, None, false);
        }
    }

    /// Parameter gradients over `n_tiles` tiles stored consecutively (per tile: `x` input rows, `h1`,
    /// `h2` 32 rows, `d_*` as produced by [`Mlp::backward_tile`]); adds into `d_params`.
    #[allow(clippy::too_many_arguments)]
    #[inline(always)]
    pub(crate) fn param_grads_tiles(
        &self,
        isa: Isa,
        n_tiles: usize,
        x: &[f32],
        h1: &[f32],
        h2: &[f32],
        d_out: &[f32],
        d_h2: &[f32],
        d_h1: &[f32],
        d_params: &mut [f32],
    ) {
        let o = self.offsets();
        let n_o = self.output;
        wgrad_tiles(isa, d_out, n_o, h2, HIDDEN, n_tiles, &mut d_params[o.w3..o.b3]);
        wgrad_tiles(isa, d_h2, HIDDEN, h1, HIDDEN, n_tiles, &mut d_params[o.w2..o.b2]);
        wgrad_tiles(isa, d_h1, HIDDEN, x, self.input, n_tiles, &mut d_params[o.w1..o.b1]);
        for (rows, d, b) in [(n_o, d_out, o.b3), (HIDDEN, d_h2, o.b2), (HIDDEN, d_h1, o.b1)] {
            for t in 0..n_tiles {
                for m in 0..rows {
                    d_params[b + m] += d[(t * rows + m) * TILE..][..TILE].iter().sum::<f32>();
                }
            }
        }
    }
}

/// `d[i] = 0` where the post-ReLU activation `h[i]` is 0 (the ReLU was inactive).
#[inline(always)]
fn relu_mask(d: &mut [f32], h: &[f32]) {
    for (g, a) in d.iter_mut().zip(h) {
        if *a <= 0.0 {
            *g = 0.0;
        }
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    fn tiny_mlp(act: OutputActivation, seed: u64) -> Mlp {
        Mlp::new(6, 3, act, &mut Rng::new(seed))
    }

    /// Finite differences in f64 on the reference: input and every parameter.
    #[test]
    fn reference_backward_matches_finite_differences() {
        for act in [OutputActivation::Identity, OutputActivation::Sigmoid] {
            let mlp = tiny_mlp(act, 5);
            let mut rng = Rng::new(9);
            let x: Vec<f64> = (0..6).map(|_| rng.uniform_f64(-1.0, 1.0)).collect();
            let d_out = [0.3, -0.7, 1.1];
            let loss = |m: &Mlp, x: &[f64]| -> f64 { m.forward_ref(x).2.iter().zip(&d_out).map(|(a, b)| a * b).sum() };
            let mut d_params = vec![0.0; mlp.param_count()];
            let d_x = mlp.backward_ref(&x, &d_out, &mut d_params);
            let h = 1e-6;
            for k in 0..6 {
                let (mut xp, mut xm) = (x.clone(), x.clone());
                xp[k] += h;
                xm[k] -= h;
                let fd = (loss(&mlp, &xp) - loss(&mlp, &xm)) / (2.0 * h);
                assert!((fd - d_x[k]).abs() < 1e-6, "dx[{k}]: fd {fd} vs {}", d_x[k]);
            }
            // Parameters are f32: perturb by a representable step and use the realised step.
            for i in 0..mlp.param_count() {
                let (mut mp, mut mm) = (mlp.clone(), mlp.clone());
                mp.params[i] += 1e-3;
                mm.params[i] -= 1e-3;
                let step = (mp.params[i] - mm.params[i]) as f64;
                let fd = (loss(&mp, &x) - loss(&mm, &x)) / step;
                assert!((fd - d_params[i]).abs() < 1e-5 * (1.0 + fd.abs()), "dθ[{i}]: fd {fd} vs {}", d_params[i]);
            }
        }
    }

    /// The polynomial exp and sigmoid against f64 on a dense sweep of their useful range, the clamps,
    /// and NaN.
    #[test]
    fn exp_f32_matches_f64() {
        let mut worst = 0.0f64;
        for i in 0..=200_000 {
            let x = -87.0 + 175.0 * i as f64 / 200_000.0;
            let got = exp_f32(x as f32) as f64;
            let want = (x as f32 as f64).exp();
            worst = worst.max((got - want).abs() / want);
            let s = sigmoid(x as f32) as f64;
            let s_ref = 1.0 / (1.0 + (-(x as f32 as f64)).exp());
            assert!((s - s_ref).abs() <= 3e-7 * s_ref.max(1e-30) + 1e-30, "sigmoid({x}): {s} vs {s_ref}");
        }
        assert!(worst < 3e-7, "exp_f32 relative error {worst}");
        assert!(exp_f32(1000.0).is_finite() && exp_f32(-1000.0) > 0.0);
        assert!(sigmoid(-1000.0) >= 0.0 && sigmoid(1000.0) == 1.0);
        assert!(exp_f32(f32::NAN).is_nan() && sigmoid(f32::NAN).is_nan());
    }

    /// The tile path (every ISA) equals the f64 reference on forward, input and parameter gradients.
    #[test]
    fn tile_path_matches_reference() {
        let mlp = Mlp::new(96, 3, OutputActivation::Sigmoid, &mut Rng::new(1));
        let mut rng = Rng::new(2);
        let n_tiles = 2;
        let x: Vec<f32> = (0..96 * TILE * n_tiles).map(|_| rng.uniform_f32(-1.0, 1.0)).collect();
        let d_out0: Vec<f32> = (0..3 * TILE * n_tiles).map(|_| rng.uniform_f32(-1.0, 1.0)).collect();
        // Reference per sample.
        let mut ref_out = vec![0.0; 3 * TILE * n_tiles];
        let mut ref_dx = vec![0.0; 96 * TILE * n_tiles];
        let mut ref_dp = vec![0.0; mlp.param_count()];
        for t in 0..n_tiles {
            for s in 0..TILE {
                let xs: Vec<f64> = (0..96).map(|k| x[(t * 96 + k) * TILE + s] as f64).collect();
                let ds: Vec<f64> = (0..3).map(|k| d_out0[(t * 3 + k) * TILE + s] as f64).collect();
                let out = mlp.forward_ref(&xs).2;
                let dx = mlp.backward_ref(&xs, &ds, &mut ref_dp);
                for k in 0..3 {
                    ref_out[(t * 3 + k) * TILE + s] = out[k];
                }
                for k in 0..96 {
                    ref_dx[(t * 96 + k) * TILE + s] = dx[k];
                }
            }
        }
        let mut wt = Vec::new();
        mlp.transposed_weights(&mut wt);
        for isa in Isa::available() {
            let mut h1 = vec![0.0; HIDDEN * TILE * n_tiles];
            let mut h2 = h1.clone();
            let mut out = vec![0.0; 3 * TILE * n_tiles];
            let mut d_out = d_out0.clone();
            let mut d_h1 = h1.clone();
            let mut d_h2 = h1.clone();
            let mut d_x = vec![0.0; 96 * TILE * n_tiles];
            let mut d_p = vec![0.0; mlp.param_count()];
            for t in 0..n_tiles {
                let hs = HIDDEN * TILE;
                let (x_t, h1_t, h2_t) =
                    (&x[t * 96 * TILE..], &mut h1[t * hs..(t + 1) * hs], &mut h2[t * hs..(t + 1) * hs]);
                mlp.forward_tile(isa, x_t, h1_t, h2_t, &mut out[t * 3 * TILE..(t + 1) * 3 * TILE]);
                mlp.backward_tile(
                    isa,
                    &wt,
                    h1_t,
                    h2_t,
                    &out[t * 3 * TILE..(t + 1) * 3 * TILE],
                    &mut d_out[t * 3 * TILE..(t + 1) * 3 * TILE],
                    &mut d_h2[t * hs..(t + 1) * hs],
                    &mut d_h1[t * hs..(t + 1) * hs],
                    Some(&mut d_x[t * 96 * TILE..(t + 1) * 96 * TILE]),
                );
            }
            mlp.param_grads_tiles(isa, n_tiles, &x, &h1, &h2, &d_out, &d_h2, &d_h1, &mut d_p);
            let close = |a: f32, r: f64, tol: f64| (a as f64 - r).abs() <= tol * (1.0 + r.abs());
            assert!(out.iter().zip(&ref_out).all(|(a, r)| close(*a, *r, 1e-5)), "{isa:?} forward");
            assert!(d_x.iter().zip(&ref_dx).all(|(a, r)| close(*a, *r, 1e-5)), "{isa:?} d_x");
            for (i, (a, r)) in d_p.iter().zip(&ref_dp).enumerate() {
                assert!(close(*a, *r, 1e-4), "{isa:?} dθ[{i}] {a} vs {r}");
            }
        }
    }
}
