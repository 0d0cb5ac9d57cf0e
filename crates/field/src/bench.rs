//! Field benchmark (docs/model.md §Performance model): samples per second of forward, mapping and tracking
//! passes at the paper configuration on ray-coherent samples (depth-guided sampling along camera rays
//! as in docs/model.md §Sampling and rendering, not uniform random points), one lazy-Adam step after a
//! 2048×64 batch, and the machine's measured FMA peak, so numbers from noisy runs can be compared as ratios.

use std::time::Instant;

use rayon::prelude::*;
use s3slam_math::{Aabb, Rng, Vec3};
use serde::Serialize;

use crate::simd::{Isa, fma_peak_loop};
use crate::{BackwardNeeds, Field, FieldConfig, FieldGrads, FieldOptimizer, FieldScratch};

/// Rays per chunk of the benchmark's per-thread loop (8 × 64 = 512 samples).
pub const RAYS_PER_CHUNK: usize = 8;
/// Samples per ray (the default of docs/model.md §Sampling and rendering).
pub const SAMPLES_PER_RAY: usize = 64;

/// Numbers printed by `s3slam bench field`.
#[derive(Clone, Debug, Serialize)]
pub struct FieldBenchReport {
    /// Threads of the local pool.
    pub threads: usize,
    /// Instruction set of the kernels.
    pub isa: String,
    /// Scene box side (m) of the benchmark field.
    pub box_side_m: f64,
    /// Samples per chunk.
    pub chunk_samples: usize,
    /// (a) Forward of both encodings and both decoders.
    pub forward_samples_per_s: f64,
    /// (b) Forward + backward to all parameters (mapping with fixed poses).
    pub mapping_samples_per_s: f64,
    /// Forward + backward to parameters and points (mapping with pose refinement, HBA).
    pub mapping_with_points_samples_per_s: f64,
    /// (c) Forward + backward to input points only (tracking).
    pub tracking_samples_per_s: f64,
    /// Milliseconds of one tracking iteration's field work (1024 × 64 samples).
    pub tracking_iteration_ms: f64,
    /// Milliseconds of one lazy-Adam step after a 2048×64-sample mapping batch.
    pub adam_step_ms: f64,
    /// Milliseconds to merge the per-thread gradients of that batch.
    pub grad_merge_ms: f64,
    /// Table entries touched by that batch.
    pub adam_touched_entries: usize,
    /// Parameters (tables + decoders).
    pub param_count: usize,
    /// Bytes of the parameters.
    pub param_bytes: usize,
    /// Measured FMA peak of the pool, GFLOP/s (all threads together).
    pub fma_peak_gflops: f64,
    /// Decoder GFLOP/s of the tracking pass (2 × MACs of both MLPs forward and input backward).
    pub tracking_mlp_gflops: f64,
    /// `tracking_mlp_gflops / fma_peak_gflops`: comparable across noisy runs.
    pub tracking_peak_fraction: f64,
    /// `mapping_samples_per_s / fma_peak_gflops` (samples per peak MFLOP), comparable across runs.
    pub mapping_per_peak_mflop: f64,
    /// Throughputs per CPU-second of the worker threads (`CLOCK_THREAD_CPUTIME_ID`), times the thread
    /// count: what the pool would do with a core per thread. Insensitive to other processes' load.
    pub cpu_time: CpuTimeRates,
}

/// Load-insensitive rates of [`FieldBenchReport`]: samples per CPU-second of the worker threads,
/// multiplied by the thread count, and the FMA peak measured the same way.
#[derive(Clone, Debug, Default, Serialize)]
pub struct CpuTimeRates {
    /// (a) Forward.
    pub forward_samples_per_s: f64,
    /// (b) Mapping.
    pub mapping_samples_per_s: f64,
    /// Mapping with point gradients.
    pub mapping_with_points_samples_per_s: f64,
    /// (c) Tracking.
    pub tracking_samples_per_s: f64,
    /// Lazy Adam step, process CPU milliseconds (includes the pool's spin-waits on 2+ threads).
    pub adam_step_ms: f64,
    /// FMA peak per CPU-second × threads, GFLOP/s.
    pub fma_peak_gflops: f64,
}

/// CPU seconds consumed by the calling thread (Linux `CLOCK_THREAD_CPUTIME_ID`; wall time elsewhere
/// would be misleading, so other systems report 0 and the CPU-time rates read as 0).
pub fn thread_cpu_seconds() -> f64 {
    cpu_clock(3)
}

/// CPU seconds consumed by the whole process (`CLOCK_PROCESS_CPUTIME_ID`).
pub fn process_cpu_seconds() -> f64 {
    cpu_clock(2)
}

#[cfg(target_os = "linux")]
fn cpu_clock(id: i32) -> f64 {
    #[repr(C)]
    struct Timespec {
        tv_sec: i64,
        tv_nsec: i64,
    }
    unsafe extern "C" {
        fn clock_gettime(clk: i32, tp: *mut Timespec) -> i32;
    }
    let mut ts = Timespec { tv_sec: 0, tv_nsec: 0 };
    // SAFETY: `ts` is a valid, writable timespec (x86_64/aarch64 Linux layout: two 64-bit fields).
    let rc = unsafe { clock_gettime(id, &mut ts) };
    if rc != 0 {
        return 0.0;
    }
    ts.tv_sec as f64 + ts.tv_nsec as f64 * 1e-9
}

#[cfg(not(target_os = "linux"))]
fn cpu_clock(_id: i32) -> f64 {
    0.0
}

/// `work / cpu_s`, or 0 when the CPU clock is unavailable.
fn per_cpu_s(work: f64, cpu_s: f64) -> f64 {
    if cpu_s > 0.0 { work / cpu_s } else { 0.0 }
}

/// Depth-guided ray samples in a box (paper §4, eq. (3); docs/model.md §Sampling and rendering): `n_rays`
/// rays from cameras inside the box, each with 2/3 of its samples stratified in ±1.2·tr around a surface
/// depth and 1/3 in [near, far], sorted by t.
pub fn ray_samples(scene_box: &Aabb, n_rays: usize, seed: u64) -> Vec<[f32; 3]> {
    let mut rng = Rng::new(seed);
    let tr = 0.1;
    let m = SAMPLES_PER_RAY;
    let m_surf = (2 * m).div_ceil(3);
    let c = scene_box.center();
    let half = scene_box.size() * 0.5;
    let mut out = Vec::with_capacity(n_rays * m);
    let mut ts = vec![0.0f64; m];
    for r in 0..n_rays {
        // A camera per 256 rays, rays within a 60° cone like one frame's pixels.
        let mut cam_rng = rng.fork((r / 256) as u64);
        let o = Vec3::from_fn(|i, _| c[i] + cam_rng.uniform_f64(-0.3, 0.3) * half[i]);
        let fwd = Vec3::new(cam_rng.normal(), cam_rng.normal(), cam_rng.normal()).normalize();
        let dir = (fwd + 0.5 * Vec3::new(rng.normal(), rng.normal(), rng.normal()) * 0.5).normalize();
        let depth = rng.uniform_f64(0.8, 3.5);
        for (k, t) in ts.iter_mut().enumerate() {
            *t = if k < m_surf {
                depth - 1.2 * tr + 2.4 * tr * (k as f64 + rng.next_f64()) / m_surf as f64
            } else {
                let j = k - m_surf;
                0.1 + (depth + 0.3 - 0.1) * (j as f64 + rng.next_f64()) / (m - m_surf) as f64
            };
        }
        ts.sort_by(f64::total_cmp);
        for &t in &ts {
            let p = o + dir * t;
            out.push([p[0] as f32, p[1] as f32, p[2] as f32]);
        }
    }
    out
}

/// Runs `pass` over the chunks of `points` split into `parts` contiguous parts, one per thread;
/// returns the CPU seconds the parts consumed (sum over threads).
fn run_parts<S: Send>(points: &[[f32; 3]], states: &mut [S], pass: impl Fn(&[[f32; 3]], &mut S) + Sync) -> f64 {
    let per = points.len().div_ceil(states.len());
    states
        .par_iter_mut()
        .enumerate()
        .map(|(i, st)| {
            let lo = (i * per).min(points.len());
            let hi = ((i + 1) * per).min(points.len());
            let c0 = thread_cpu_seconds();
            pass(&points[lo..hi], st);
            thread_cpu_seconds() - c0
        })
        .sum()
}

struct ThreadState {
    scratch: FieldScratch,
    grads: FieldGrads,
    d_points: Vec<[f32; 3]>,
    d_sdf: Vec<f32>,
    d_rgb: Vec<[f32; 3]>,
}

fn chunk_pass(field: &Field, pts: &[[f32; 3]], st: &mut ThreadState, needs: BackwardNeeds) {
    let chunk = RAYS_PER_CHUNK * SAMPLES_PER_RAY;
    for c in pts.chunks(chunk) {
        field.forward(c, &mut st.scratch, needs);
        if needs == BackwardNeeds::NONE {
            continue;
        }
        let n = c.len();
        // Loss-like gradients: a function of the outputs, so nothing is constant-folded.
        for i in 0..n {
            st.d_sdf[i] = st.scratch.sdf()[i] * 1e-3;
            st.d_rgb[i] = st.scratch.rgb()[i].map(|v| (v - 0.5) * 1e-3);
        }
        let grads = needs.params.then_some(&mut st.grads);
        let dp = needs.points.then(|| &mut st.d_points[..n]);
        // The chunk sizes match the forward just run, so this cannot fail; a failure would be a bug
        // worth seeing in the numbers, not a reason to abort a benchmark.
        let _ = field.backward(&mut st.scratch, &st.d_sdf[..n], &st.d_rgb[..n], grads, dp);
    }
}

fn time_pass(
    field: &Field,
    pts: &[[f32; 3]],
    states: &mut [ThreadState],
    needs: BackwardNeeds,
    reps: usize,
) -> (f64, f64) {
    run_parts(pts, states, |p, st| chunk_pass(field, p, st, needs)); // warm-up
    let t0 = Instant::now();
    let mut cpu_s = 0.0;
    for _ in 0..reps {
        cpu_s += run_parts(pts, states, |p, st| chunk_pass(field, p, st, needs));
    }
    let secs = t0.elapsed().as_secs_f64();
    for st in states.iter_mut() {
        st.grads.clear();
    }
    let work = (pts.len() * reps) as f64;
    (work / secs, per_cpu_s(work, cpu_s) * states.len() as f64)
}

/// Runs the benchmark on a local pool of `threads` threads (clamped to ≥ 1): paper configuration,
/// a 12 m scene box (the `auto` side until the 7 m default; the README's speed tables use it), chunks of 8
/// rays × 64 samples.
pub fn bench_field(threads: usize) -> FieldBenchReport {
    bench_field_box(threads, 12.0)
}

/// [`bench_field`] over a cube of side `side_m` (the table size, hence cache behaviour, follows it).
pub fn bench_field_box(threads: usize, side_m: f64) -> FieldBenchReport {
    let threads = threads.max(1);
    match rayon::ThreadPoolBuilder::new().num_threads(threads).build() {
        Ok(pool) => pool.install(|| bench_in_pool(threads, side_m)),
        // No pool (thread creation refused): measure on the global pool and say how many it has.
        Err(_) => bench_in_pool(rayon::current_num_threads(), side_m),
    }
}

fn bench_in_pool(threads: usize, side: f64) -> FieldBenchReport {
    let scene_box = Aabb::cube(Vec3::zeros(), side);
    let cfg = FieldConfig::default();
    let field = match Field::new(cfg, scene_box, 1) {
        Ok(f) => f,
        // The default config over a 12 m cube is valid; keep the signature infallible regardless.
        Err(_) => return empty_report(threads),
    };
    let chunk = RAYS_PER_CHUNK * SAMPLES_PER_RAY;
    let mut states: Vec<ThreadState> = (0..threads)
        .map(|_| ThreadState {
            scratch: FieldScratch::new(),
            grads: field.new_grads(),
            d_points: vec![[0.0; 3]; chunk],
            d_sdf: vec![0.0; chunk],
            d_rgb: vec![[0.0; 3]; chunk],
        })
        .collect();
    let track_pts = ray_samples(&scene_box, 1024, 7);
    let map_pts = ray_samples(&scene_box, 2048, 8);

    let (forward, forward_cpu) = time_pass(&field, &track_pts, &mut states, BackwardNeeds::NONE, 6);
    let (tracking, tracking_cpu) = time_pass(&field, &track_pts, &mut states, BackwardNeeds::POINTS, 6);
    let (mapping, mapping_cpu) = time_pass(&field, &map_pts, &mut states, BackwardNeeds::PARAMS, 3);
    let (mapping_pts, mapping_pts_cpu) = time_pass(&field, &map_pts, &mut states, BackwardNeeds::ALL, 3);

    // One mapping batch, merge, lazy Adam step (median of 3 on fresh copies of the field).
    let mut adam_ms = Vec::new();
    let mut adam_cpu_ms = Vec::new();
    let mut merge_ms = Vec::new();
    let mut touched = 0;
    for _ in 0..3 {
        let mut f = field.clone();
        let mut opt = FieldOptimizer::new(&f);
        run_parts(&map_pts, &mut states, |p, st| chunk_pass(&f, p, st, BackwardNeeds::PARAMS));
        let t0 = Instant::now();
        let (first, rest) = states.split_at_mut(1);
        for st in rest.iter() {
            let _ = first[0].grads.merge(&st.grads);
        }
        merge_ms.push(t0.elapsed().as_secs_f64() * 1e3);
        let t1 = Instant::now();
        let c1 = process_cpu_seconds();
        let _ = opt.step(&mut f, &first[0].grads);
        adam_cpu_ms.push((process_cpu_seconds() - c1) * 1e3);
        adam_ms.push(t1.elapsed().as_secs_f64() * 1e3);
        touched = first[0].grads.touched_entries();
        for st in states.iter_mut() {
            st.grads.clear();
        }
    }
    let median = |v: &mut Vec<f64>| {
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };

    let (peak, peak_cpu) = fma_peak_gflops();
    let mlp_macs_fwd = (96 * 32 + 32 * 32 + 32) + (96 * 32 + 32 * 32 + 32 * 3);
    let tracking_gflops = tracking * (4 * mlp_macs_fwd) as f64 * 1e-9;
    FieldBenchReport {
        threads,
        isa: format!("{:?}", field.isa()),
        box_side_m: side,
        chunk_samples: chunk,
        forward_samples_per_s: forward,
        mapping_samples_per_s: mapping,
        mapping_with_points_samples_per_s: mapping_pts,
        tracking_samples_per_s: tracking,
        tracking_iteration_ms: 1024.0 * 64.0 / tracking * 1e3,
        adam_step_ms: median(&mut adam_ms),
        grad_merge_ms: median(&mut merge_ms),
        adam_touched_entries: touched,
        param_count: field.param_count(),
        param_bytes: field.param_bytes(),
        fma_peak_gflops: peak,
        tracking_mlp_gflops: tracking_gflops,
        tracking_peak_fraction: tracking_gflops / peak,
        mapping_per_peak_mflop: mapping / (peak * 1e3),
        cpu_time: CpuTimeRates {
            forward_samples_per_s: forward_cpu,
            mapping_samples_per_s: mapping_cpu,
            mapping_with_points_samples_per_s: mapping_pts_cpu,
            tracking_samples_per_s: tracking_cpu,
            adam_step_ms: median(&mut adam_cpu_ms),
            fma_peak_gflops: peak_cpu,
        },
    }
}

/// FMA throughput of the current pool: every thread runs the peak loop at once. Returns (wall-clock
/// GFLOP/s, GFLOP/s per CPU-second × threads). Public so other benchmarks print the same peak.
pub fn fma_peak_gflops() -> (f64, f64) {
    let isa = Isa::detect();
    let n = rayon::current_num_threads();
    let iters = 20_000_000;
    let _ = fma_peak_loop(isa, iters / 10); // warm-up (clock ramp)
    let t0 = Instant::now();
    let (flops, _, cpu_s) = (0..n)
        .into_par_iter()
        .map(|_| {
            let c0 = thread_cpu_seconds();
            let (f, chk) = fma_peak_loop(isa, iters);
            (f, chk, thread_cpu_seconds() - c0)
        })
        .reduce(|| (0.0, 0.0, 0.0), |a, b| (a.0 + b.0, a.1 + b.1, a.2 + b.2));
    let wall = flops / t0.elapsed().as_secs_f64() * 1e-9;
    (wall, per_cpu_s(flops, cpu_s) * n as f64 * 1e-9)
}

fn empty_report(threads: usize) -> FieldBenchReport {
    FieldBenchReport {
        threads,
        isa: String::new(),
        box_side_m: 0.0,
        chunk_samples: 0,
        forward_samples_per_s: 0.0,
        mapping_samples_per_s: 0.0,
        mapping_with_points_samples_per_s: 0.0,
        tracking_samples_per_s: 0.0,
        tracking_iteration_ms: 0.0,
        adam_step_ms: 0.0,
        grad_merge_ms: 0.0,
        adam_touched_entries: 0,
        param_count: 0,
        param_bytes: 0,
        fma_peak_gflops: 0.0,
        tracking_mlp_gflops: 0.0,
        tracking_peak_fraction: 0.0,
        mapping_per_peak_mflop: 0.0,
        cpu_time: CpuTimeRates::default(),
    }
}
