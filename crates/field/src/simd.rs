//! Tile GEMM kernels of the decoders (paper §3.3, docs/model.md §Decoders, §Performance model): one layer
//! `y = W·x (+ b, ReLU)`, its input backward (the same kernel on Wᵀ) and its weight gradient, on [`TILE`]-sample
//! structure-of-arrays blocks (row k of a block holds feature k of every sample).
//!
//! Runtime dispatch ([`Isa`]): AVX-512F, AVX2+FMA, or a portable loop (the scalar reference for the
//! SIMD code and the fallback on other CPUs). The SIMD kernels are one generic body over the
//! [`Vf`] vector trait, blocked 4 output rows × `SB` sample vectors so each loaded input vector feeds
//! 4 FMAs and each broadcast weight feeds `SB` FMAs.

#[cfg(target_arch = "x86_64")]
use std::arch::x86_64::*;

/// Samples per tile: 4 AVX-512 vectors, 8 AVX2 vectors.
pub const TILE: usize = 64;

/// Instruction set of the fast kernels.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize)]
pub enum Isa {
    /// Portable Rust loops (auto-vectorised for the build target only).
    Scalar,
    /// AVX2 with FMA, 8 lanes.
    Avx2,
    /// AVX-512F, 16 lanes.
    Avx512,
}

impl Isa {
    /// The instruction set the kernels use: the best this CPU supports, unless the environment variable
    /// `S3SLAM_ISA` (`avx512`, `avx2` or `scalar`) names another one it supports, to benchmark or isolate a
    /// kernel. Any other value is reported once on stderr and ignored. Read once per process.
    pub fn detect() -> Isa {
        static CHOSEN: std::sync::OnceLock<Isa> = std::sync::OnceLock::new();
        *CHOSEN.get_or_init(|| {
            let best = Isa::best_supported();
            let Ok(wanted) = std::env::var("S3SLAM_ISA") else { return best };
            let isa = match wanted.to_ascii_lowercase().as_str() {
                "avx512" => Some(Isa::Avx512),
                "avx2" => Some(Isa::Avx2),
                "scalar" => Some(Isa::Scalar),
                _ => None,
            };
            match isa {
                Some(isa) if Isa::available().contains(&isa) => isa,
                _ => {
                    let ok = Isa::available();
                    eprintln!("warning: S3SLAM_ISA={wanted:?} is not one of {ok:?} (this CPU's); using {best:?}");
                    best
                }
            }
        })
    }

    /// The best instruction set this CPU supports.
    fn best_supported() -> Isa {
        #[cfg(target_arch = "x86_64")]
        {
            // The AVX-512 kernels are compiled with AVX2 and FMA enabled too.
            if is_x86_feature_detected!("avx512f")
                && is_x86_feature_detected!("avx2")
                && is_x86_feature_detected!("fma")
            {
                return Isa::Avx512;
            }
            if is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma") {
                return Isa::Avx2;
            }
        }
        Isa::Scalar
    }

    /// Every instruction set usable here, for tests that hold each equal to the scalar path.
    pub fn available() -> Vec<Isa> {
        let best = Isa::best_supported();
        [Isa::Scalar, Isa::Avx2, Isa::Avx512]
            .into_iter()
            .filter(|&i| match best {
                Isa::Avx512 => true,
                Isa::Avx2 => i != Isa::Avx512,
                Isa::Scalar => i == Isa::Scalar,
            })
            .collect()
    }
}

/// A vector of f32 lanes.
trait Vf: Copy {
    const LANES: usize;
    unsafe fn zero() -> Self;
    unsafe fn splat(x: f32) -> Self;
    unsafe fn load(p: *const f32) -> Self;
    unsafe fn store(self, p: *mut f32);
    /// self·b + c.
    unsafe fn fmadd(self, b: Self, c: Self) -> Self;
    unsafe fn max(self, b: Self) -> Self;
    unsafe fn hsum(self) -> f32;
}

#[cfg(target_arch = "x86_64")]
#[derive(Clone, Copy)]
struct V512(__m512);

#[cfg(target_arch = "x86_64")]
impl Vf for V512 {
    const LANES: usize = 16;
    #[inline(always)]
    unsafe fn zero() -> Self {
        unsafe { V512(_mm512_setzero_ps()) }
    }
    #[inline(always)]
    unsafe fn splat(x: f32) -> Self {
        unsafe { V512(_mm512_set1_ps(x)) }
    }
    #[inline(always)]
    unsafe fn load(p: *const f32) -> Self {
        V512(unsafe { _mm512_loadu_ps(p) })
    }
    #[inline(always)]
    unsafe fn store(self, p: *mut f32) {
        unsafe { _mm512_storeu_ps(p, self.0) }
    }
    #[inline(always)]
    unsafe fn fmadd(self, b: Self, c: Self) -> Self {
        unsafe { V512(_mm512_fmadd_ps(self.0, b.0, c.0)) }
    }
    #[inline(always)]
    unsafe fn max(self, b: Self) -> Self {
        unsafe { V512(_mm512_max_ps(self.0, b.0)) }
    }
    #[inline(always)]
    unsafe fn hsum(self) -> f32 {
        unsafe { _mm512_reduce_add_ps(self.0) }
    }
}

#[cfg(target_arch = "x86_64")]
#[derive(Clone, Copy)]
struct V256(__m256);

#[cfg(target_arch = "x86_64")]
impl Vf for V256 {
    const LANES: usize = 8;
    #[inline(always)]
    unsafe fn zero() -> Self {
        unsafe { V256(_mm256_setzero_ps()) }
    }
    #[inline(always)]
    unsafe fn splat(x: f32) -> Self {
        unsafe { V256(_mm256_set1_ps(x)) }
    }
    #[inline(always)]
    unsafe fn load(p: *const f32) -> Self {
        V256(unsafe { _mm256_loadu_ps(p) })
    }
    #[inline(always)]
    unsafe fn store(self, p: *mut f32) {
        unsafe { _mm256_storeu_ps(p, self.0) }
    }
    #[inline(always)]
    unsafe fn fmadd(self, b: Self, c: Self) -> Self {
        unsafe { V256(_mm256_fmadd_ps(self.0, b.0, c.0)) }
    }
    #[inline(always)]
    unsafe fn max(self, b: Self) -> Self {
        unsafe { V256(_mm256_max_ps(self.0, b.0)) }
    }
    #[inline(always)]
    unsafe fn hsum(self) -> f32 {
        unsafe {
            let lo = _mm256_castps256_ps128(self.0);
            let hi = _mm256_extractf128_ps(self.0, 1);
            let s = _mm_add_ps(lo, hi);
            let s = _mm_add_ps(s, _mm_movehl_ps(s, s));
            let s = _mm_add_ss(s, _mm_shuffle_ps(s, s, 1));
            _mm_cvtss_f32(s)
        }
    }
}

/// `MB` rows × `SB` vectors block of `y = W·x (+b, ReLU)`, rows `m0..m0+MB`, vectors `v0..v0+SB`.
#[inline(always)]
unsafe fn gemm_block<V: Vf, const MB: usize, const SB: usize>(
    w: &[f32],
    k_dim: usize,
    x: &[f32],
    y: &mut [f32],
    bias: Option<&[f32]>,
    relu: bool,
    m0: usize,
    v0: usize,
) {
    unsafe {
        let mut acc = [[V::zero(); SB]; MB];
        if let Some(b) = bias {
            for i in 0..MB {
                acc[i] = [V::splat(b[m0 + i]); SB];
            }
        }
        let xp = x.as_ptr().add(v0 * V::LANES);
        let wp = w.as_ptr().add(m0 * k_dim);
        for k in 0..k_dim {
            let mut xv = [V::zero(); SB];
            for j in 0..SB {
                xv[j] = V::load(xp.add(k * TILE + j * V::LANES));
            }
            for i in 0..MB {
                let wv = V::splat(*wp.add(i * k_dim + k));
                for j in 0..SB {
                    acc[i][j] = wv.fmadd(xv[j], acc[i][j]);
                }
            }
        }
        let yp = y.as_mut_ptr().add(v0 * V::LANES);
        for i in 0..MB {
            for j in 0..SB {
                let a = if relu { acc[i][j].max(V::zero()) } else { acc[i][j] };
                a.store(yp.add((m0 + i) * TILE + j * V::LANES));
            }
        }
    }
}

#[inline(always)]
unsafe fn gemm_simd<V: Vf, const SB: usize>(
    w: &[f32],
    m_dim: usize,
    k_dim: usize,
    x: &[f32],
    y: &mut [f32],
    bias: Option<&[f32]>,
    relu: bool,
) {
    let nv = TILE / V::LANES;
    let mut m0 = 0;
    while m0 + 4 <= m_dim {
        for v0 in (0..nv).step_by(SB) {
            unsafe { gemm_block::<V, 4, SB>(w, k_dim, x, y, bias, relu, m0, v0) };
        }
        m0 += 4;
    }
    while m0 < m_dim {
        for v0 in (0..nv).step_by(SB) {
            unsafe { gemm_block::<V, 1, SB>(w, k_dim, x, y, bias, relu, m0, v0) };
        }
        m0 += 1;
    }
}

/// Weight gradient block: `dw[m][k] += Σ_s dy[m][s]·x[k][s]` over `n_tiles` consecutive tiles
/// (tile t of `dy` at `t·m_dim·TILE`, of `x` at `t·k_dim·TILE`), rows `m0..m0+MB`, cols `k0..k0+KB`.
#[inline(always)]
unsafe fn wgrad_block<V: Vf, const MB: usize, const KB: usize>(
    dy: &[f32],
    m_dim: usize,
    x: &[f32],
    k_dim: usize,
    n_tiles: usize,
    dw: &mut [f32],
    m0: usize,
    k0: usize,
) {
    unsafe {
        let mut acc = [[V::zero(); KB]; MB];
        for t in 0..n_tiles {
            let dyp = dy.as_ptr().add(t * m_dim * TILE + m0 * TILE);
            let xp = x.as_ptr().add(t * k_dim * TILE + k0 * TILE);
            for v in 0..TILE / V::LANES {
                let mut xv = [V::zero(); KB];
                for j in 0..KB {
                    xv[j] = V::load(xp.add(j * TILE + v * V::LANES));
                }
                for i in 0..MB {
                    let d = V::load(dyp.add(i * TILE + v * V::LANES));
                    for j in 0..KB {
                        acc[i][j] = d.fmadd(xv[j], acc[i][j]);
                    }
                }
            }
        }
        for i in 0..MB {
            for j in 0..KB {
                dw[(m0 + i) * k_dim + k0 + j] += acc[i][j].hsum();
            }
        }
    }
}

#[inline(always)]
unsafe fn wgrad_simd<V: Vf, const MB: usize, const KB: usize>(
    dy: &[f32],
    m_dim: usize,
    x: &[f32],
    k_dim: usize,
    n_tiles: usize,
    dw: &mut [f32],
) {
    let mut m0 = 0;
    while m0 < m_dim {
        let full_m = m0 + MB <= m_dim;
        let mut k0 = 0;
        while k0 + KB <= k_dim {
            unsafe {
                if full_m {
                    wgrad_block::<V, MB, KB>(dy, m_dim, x, k_dim, n_tiles, dw, m0, k0);
                } else {
                    for m in m0..m_dim {
                        wgrad_block::<V, 1, KB>(dy, m_dim, x, k_dim, n_tiles, dw, m, k0);
                    }
                }
            }
            k0 += KB;
        }
        for k in k0..k_dim {
            for m in m0..(m0 + MB).min(m_dim) {
                unsafe { wgrad_block::<V, 1, 1>(dy, m_dim, x, k_dim, n_tiles, dw, m, k) };
            }
        }
        m0 += MB;
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn gemm_avx512(w: &[f32], m: usize, k: usize, x: &[f32], y: &mut [f32], b: Option<&[f32]>, relu: bool) {
    unsafe { gemm_simd::<V512, 4>(w, m, k, x, y, b, relu) }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn gemm_avx2(w: &[f32], m: usize, k: usize, x: &[f32], y: &mut [f32], b: Option<&[f32]>, relu: bool) {
    unsafe { gemm_simd::<V256, 2>(w, m, k, x, y, b, relu) }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn wgrad_avx512(dy: &[f32], m: usize, x: &[f32], k: usize, t: usize, dw: &mut [f32]) {
    unsafe { wgrad_simd::<V512, 4, 4>(dy, m, x, k, t, dw) }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn wgrad_avx2(dy: &[f32], m: usize, x: &[f32], k: usize, t: usize, dw: &mut [f32]) {
    unsafe { wgrad_simd::<V256, 4, 2>(dy, m, x, k, t, dw) }
}

/// Portable `y = W·x (+b, ReLU)` on one tile; the reference of the SIMD kernels.
fn gemm_portable(w: &[f32], m_dim: usize, k_dim: usize, x: &[f32], y: &mut [f32], bias: Option<&[f32]>, relu: bool) {
    for m in 0..m_dim {
        let row = &mut y[m * TILE..(m + 1) * TILE];
        row.fill(bias.map_or(0.0, |b| b[m]));
        for k in 0..k_dim {
            let wk = w[m * k_dim + k];
            let xr = &x[k * TILE..(k + 1) * TILE];
            for s in 0..TILE {
                row[s] += wk * xr[s];
            }
        }
        if relu {
            for v in row.iter_mut() {
                *v = v.max(0.0);
            }
        }
    }
}

/// Portable weight gradient over `n_tiles` tiles; the reference of the SIMD kernels.
fn wgrad_portable(dy: &[f32], m_dim: usize, x: &[f32], k_dim: usize, n_tiles: usize, dw: &mut [f32]) {
    for m in 0..m_dim {
        for k in 0..k_dim {
            let mut acc = 0.0f32;
            for t in 0..n_tiles {
                let d = &dy[t * m_dim * TILE + m * TILE..][..TILE];
                let xr = &x[t * k_dim * TILE + k * TILE..][..TILE];
                acc += d.iter().zip(xr).map(|(a, b)| a * b).sum::<f32>();
            }
            dw[m * k_dim + k] += acc;
        }
    }
}

/// `y = W·x (+ bias) (ReLU)` on one tile: `w` is `m_dim × k_dim` row-major, `x` has `k_dim` rows and
/// `y` `m_dim` rows of [`TILE`] samples.
pub(crate) fn gemm_tile(
    isa: Isa,
    w: &[f32],
    m_dim: usize,
    k_dim: usize,
    x: &[f32],
    y: &mut [f32],
    bias: Option<&[f32]>,
    relu: bool,
) {
    // Soundness guards of the unchecked SIMD loads and stores (internal invariants, not user input).
    assert!(w.len() >= m_dim * k_dim && x.len() >= k_dim * TILE && y.len() >= m_dim * TILE);
    assert!(bias.is_none_or(|b| b.len() >= m_dim));
    match isa {
        // SAFETY: the slices were bounds-checked above; the ISA was detected at runtime.
        #[cfg(target_arch = "x86_64")]
        Isa::Avx512 => unsafe { gemm_avx512(w, m_dim, k_dim, x, y, bias, relu) },
        #[cfg(target_arch = "x86_64")]
        Isa::Avx2 => unsafe { gemm_avx2(w, m_dim, k_dim, x, y, bias, relu) },
        _ => gemm_portable(w, m_dim, k_dim, x, y, bias, relu),
    }
}

/// `dw[m][k] += Σ_s dy[m][s]·x[k][s]` over `n_tiles` consecutive tiles of `dy` (`m_dim` rows each) and
/// `x` (`k_dim` rows each).
pub(crate) fn wgrad_tiles(isa: Isa, dy: &[f32], m_dim: usize, x: &[f32], k_dim: usize, n_tiles: usize, dw: &mut [f32]) {
    // Soundness guard of the unchecked SIMD loads (internal invariant, not user input).
    assert!(dy.len() >= n_tiles * m_dim * TILE && x.len() >= n_tiles * k_dim * TILE && dw.len() >= m_dim * k_dim);
    match isa {
        // SAFETY: the slices were bounds-checked above; the ISA was detected at runtime.
        #[cfg(target_arch = "x86_64")]
        Isa::Avx512 => unsafe { wgrad_avx512(dy, m_dim, x, k_dim, n_tiles, dw) },
        #[cfg(target_arch = "x86_64")]
        Isa::Avx2 => unsafe { wgrad_avx2(dy, m_dim, x, k_dim, n_tiles, dw) },
        _ => wgrad_portable(dy, m_dim, x, k_dim, n_tiles, dw),
    }
}

/// FMA throughput loop: `chains` independent accumulators per lane, `iters` rounds. Returns the FLOPs
/// done (2 per lane per FMA) and a value to keep the optimiser honest. The FMA-peak functions serve
/// only the `bench` feature's measurement.
#[cfg(feature = "bench")]
#[inline(always)]
unsafe fn fma_loop<V: Vf>(iters: usize) -> (f64, f32) {
    unsafe {
        const CHAINS: usize = 12;
        let mut acc = [V::splat(1.0); CHAINS];
        let a = V::splat(0.999_999);
        let b = V::splat(1e-7);
        for _ in 0..iters {
            for c in acc.iter_mut() {
                *c = c.fmadd(a, b);
            }
        }
        let mut s = V::zero();
        for c in acc {
            s = c.fmadd(V::splat(1.0), s);
        }
        ((iters * CHAINS * V::LANES * 2) as f64, s.hsum())
    }
}

#[cfg(all(target_arch = "x86_64", feature = "bench"))]
#[target_feature(enable = "avx512f")]
unsafe fn fma_loop_avx512(iters: usize) -> (f64, f32) {
    unsafe { fma_loop::<V512>(iters) }
}

#[cfg(all(target_arch = "x86_64", feature = "bench"))]
#[target_feature(enable = "avx2,fma")]
unsafe fn fma_loop_avx2(iters: usize) -> (f64, f32) {
    unsafe { fma_loop::<V256>(iters) }
}

/// Runs the FMA peak loop on `isa`; returns (flops, checksum).
#[cfg(feature = "bench")]
pub(crate) fn fma_peak_loop(isa: Isa, iters: usize) -> (f64, f32) {
    match isa {
        // SAFETY: the ISA was detected at runtime.
        #[cfg(target_arch = "x86_64")]
        Isa::Avx512 => unsafe { fma_loop_avx512(iters) },
        #[cfg(target_arch = "x86_64")]
        Isa::Avx2 => unsafe { fma_loop_avx2(iters) },
        _ => {
            let mut acc = [1.0f32; 8];
            for _ in 0..iters {
                for c in acc.iter_mut() {
                    *c = c.mul_add(0.999_999, 1e-7);
                }
            }
            ((iters * 8 * 2) as f64, acc.iter().sum())
        }
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use s3slam_math::Rng;

    fn rand_vec(rng: &mut Rng, n: usize) -> Vec<f32> {
        (0..n).map(|_| rng.uniform_f32(-1.0, 1.0)).collect()
    }

    #[test]
    fn simd_gemm_and_wgrad_match_portable() {
        let mut rng = Rng::new(3);
        for &(m, k) in &[(32usize, 96usize), (32, 32), (1, 32), (3, 32), (96, 32), (5, 7)] {
            let w = rand_vec(&mut rng, m * k);
            let b = rand_vec(&mut rng, m);
            let n_tiles = 3;
            let x = rand_vec(&mut rng, k * TILE * n_tiles);
            let dy = rand_vec(&mut rng, m * TILE * n_tiles);
            let mut y_ref = vec![0.0; m * TILE];
            gemm_portable(&w, m, k, &x, &mut y_ref, Some(&b), true);
            let mut dw_ref = vec![0.5; m * k];
            wgrad_portable(&dy, m, &x, k, n_tiles, &mut dw_ref);
            for isa in Isa::available() {
                let mut y = vec![f32::NAN; m * TILE];
                gemm_tile(isa, &w, m, k, &x, &mut y, Some(&b), true);
                for (a, r) in y.iter().zip(&y_ref) {
                    assert!((a - r).abs() <= 1e-5 * (1.0 + r.abs()), "{isa:?} gemm {m}x{k}: {a} vs {r}");
                }
                let mut dw = vec![0.5; m * k];
                wgrad_tiles(isa, &dy, m, &x, k, n_tiles, &mut dw);
                for (a, r) in dw.iter().zip(&dw_ref) {
                    assert!((a - r).abs() <= 1e-4 * (1.0 + r.abs()), "{isa:?} wgrad {m}x{k}: {a} vs {r}");
                }
            }
        }
    }
}
