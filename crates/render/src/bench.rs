//! Benchmark of the fused ray-batch kernel on the real field (docs/model.md §Performance model): tracking
//! iterations (1024 rays × 64 samples, pose gradients only) and mapping iterations (2048 × 64, field and pose
//! gradients, plus the Adam step) on a synthetic frame with a lightly trained field. Reports the
//! median wall time per iteration and per phase.

use crate::synthetic::{push_sphere_rays, sphere_room};
use crate::{BatchKernel, Mode, PhaseTimes, RayBatch, RenderConfig, RenderError};
use s3slam_field::{Field, FieldConfig, FieldOptimizer};
use s3slam_math::{Aabb, PinholeCamera, Rng, Se3, So3, Vec3};
use serde::Serialize;
use std::time::{Duration, Instant};

/// What to run.
#[derive(Clone, Debug, PartialEq)]
pub struct BenchConfig {
    /// Rays per tracking iteration (paper: 1024).
    pub tracking_rays: usize,
    /// Rays per mapping iteration (paper: 2048).
    pub mapping_rays: usize,
    /// Timed iterations of each kind.
    pub iterations: usize,
    /// Mapping iterations (with Adam) that train the field on the frame before timing.
    pub train_iterations: usize,
    /// Sampling/rendering settings (M = 64 by default).
    pub render: RenderConfig,
    /// Field settings (the paper's by default).
    pub field: FieldConfig,
    /// Seed of everything random.
    pub seed: u64,
}

impl Default for BenchConfig {
    fn default() -> Self {
        Self {
            tracking_rays: 1024,
            mapping_rays: 2048,
            iterations: 20,
            train_iterations: 30,
            render: RenderConfig::default(),
            field: FieldConfig::default(),
            seed: 1,
        }
    }
}

/// Median milliseconds per iteration, per phase. Phase times are CPU time summed over the work
/// groups (so with two busy threads they add up to about twice the wall time).
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct PhaseMs {
    /// Sampling and point generation.
    pub sampling: f64,
    /// Field forward.
    pub field_forward: f64,
    /// Rendering, losses and their backward.
    pub render_loss: f64,
    /// Field backward and pose-gradient accumulation.
    pub field_backward: f64,
    /// Fixed-order reductions, including the merge of the groups' field gradients (wall ms).
    pub reduce: f64,
}

/// Timing of one kind of iteration.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct IterationTiming {
    /// Rays per iteration.
    pub rays: usize,
    /// Samples per ray.
    pub samples_per_ray: usize,
    /// Median wall time of the kernel call (ms).
    pub median_ms: f64,
    /// Fastest kernel call (ms).
    pub min_ms: f64,
    /// Median of each phase (CPU ms).
    pub phases_cpu_ms: PhaseMs,
    /// Median wall time of the optimiser step (ms; mapping only, 0 for tracking).
    pub optimizer_ms: f64,
    /// Field samples per second of wall time in the kernel (median iteration).
    pub samples_per_s: f64,
}

/// Result of [`bench_iteration`].
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct BenchReport {
    /// Threads of the rayon pool it ran on.
    pub threads: usize,
    /// Work groups of the kernel.
    pub parallel_groups: usize,
    /// Rays per chunk.
    pub chunk_rays: usize,
    /// Field parameters.
    pub param_count: usize,
    /// Loss after the training iterations (and before them) on a mapping batch.
    pub loss_before_training: f64,
    /// Loss after training.
    pub loss_after_training: f64,
    /// Wall time of the training phase (s).
    pub training_s: f64,
    /// Tracking iterations: pose gradients only.
    pub tracking: IterationTiming,
    /// Mapping iterations: field + pose gradients, then Adam.
    pub mapping: IterationTiming,
}

fn median(v: &mut [f64]) -> f64 {
    if v.is_empty() {
        return 0.0;
    }
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn ms(d: Duration) -> f64 {
    d.as_secs_f64() * 1e3
}

fn summarise(rays: usize, m: usize, times: &[PhaseTimes], opt_ms: &mut [f64]) -> IterationTiming {
    let pick = |f: &dyn Fn(&PhaseTimes) -> Duration| median(&mut times.iter().map(|t| ms(f(t))).collect::<Vec<_>>());
    let median_ms = pick(&|t| t.wall);
    IterationTiming {
        rays,
        samples_per_ray: m,
        median_ms,
        min_ms: times.iter().map(|t| ms(t.wall)).fold(f64::INFINITY, f64::min),
        phases_cpu_ms: PhaseMs {
            sampling: pick(&|t| t.sampling),
            field_forward: pick(&|t| t.field_forward),
            render_loss: pick(&|t| t.render_loss),
            field_backward: pick(&|t| t.field_backward),
            reduce: pick(&|t| t.reduce),
        },
        optimizer_ms: median(opt_ms),
        samples_per_s: (rays * m) as f64 / (median_ms * 1e-3),
    }
}

/// Times tracking and mapping iterations on the current rayon pool. The scene is a spherical room
/// (radius 2.5 m) seen by a 640×480 camera (f = 525) from inside, in the paper-sized auto box
/// (12 m cube); the field first takes `train_iterations` mapping steps on it.
pub fn bench_iteration(cfg: &BenchConfig) -> Result<BenchReport, RenderError> {
    let centre = Vec3::new(0.0, 0.0, 0.0);
    let scene = sphere_room(centre, 2.5, 12.0);
    let mut field = Field::new(cfg.field.clone(), Aabb::cube(centre, 12.0), cfg.seed)?;
    let mut opt = FieldOptimizer::new(&field);
    let camera = PinholeCamera::new(640, 480, 525.0, 525.0, 319.5, 239.5)
        .map_err(|e| RenderError::BadConfig(format!("bench camera: {e}")))?;
    let pose = Se3::new(So3::exp(&Vec3::new(0.2, -0.4, 0.1)), Vec3::new(0.4, -0.2, 0.3));
    let poses = [pose];
    let mut kernel = BatchKernel::<f32, Field>::new(cfg.render)?;
    let mut grads = field.new_grads();
    let mut batch = RayBatch::with_capacity(cfg.mapping_rays.max(cfg.tracking_rays));
    let mut rng = Rng::new(cfg.seed);
    let mut pose_grads = vec![[0.0; 6]; 1];

    let new_batch = |batch: &mut RayBatch, rng: &mut Rng, n: usize| {
        batch.clear();
        push_sphere_rays(batch, &scene, &camera, &pose, 0, n, rng);
    };

    // Light training: mapping steps on fresh rays of the frame.
    let train_start = Instant::now();
    let mut loss_before = 0.0;
    let mut loss_after = 0.0;
    for it in 0..cfg.train_iterations.max(1) {
        new_batch(&mut batch, &mut rng, cfg.mapping_rays);
        grads.clear();
        let sample_rng = rng.fork(it as u64);
        let r = kernel.run(
            &field,
            &batch,
            &poses,
            &sample_rng,
            Mode::Mapping { field_grads: &mut grads, pose_grads: None },
        )?;
        if it == 0 {
            loss_before = r.total;
        }
        loss_after = r.total;
        if cfg.train_iterations > 0 {
            opt.step(&mut field, &grads)?;
        }
    }
    let training_s = train_start.elapsed().as_secs_f64();

    let mut run_timed = |kernel: &mut BatchKernel<f32, Field>,
                         field: &mut Field,
                         opt: &mut FieldOptimizer,
                         rng: &mut Rng,
                         mapping: bool|
     -> Result<(Vec<PhaseTimes>, Vec<f64>), RenderError> {
        let (n, mut times, mut opt_ms) =
            (if mapping { cfg.mapping_rays } else { cfg.tracking_rays }, Vec::new(), Vec::new());
        // One warm-up call sizes every buffer.
        for it in 0..cfg.iterations + 1 {
            new_batch(&mut batch, rng, n);
            let sample_rng = rng.fork(it as u64);
            kernel.reset_times();
            if mapping {
                grads.clear();
                let mode = Mode::Mapping { field_grads: &mut grads, pose_grads: Some(&mut pose_grads) };
                kernel.run(field, &batch, &poses, &sample_rng, mode)?;
                let t = Instant::now();
                opt.step(field, &grads)?;
                if it > 0 {
                    opt_ms.push(ms(t.elapsed()));
                }
            } else {
                kernel.run(field, &batch, &poses, &sample_rng, Mode::Tracking { pose_grads: &mut pose_grads })?;
            }
            if it > 0 {
                times.push(kernel.times());
            }
        }
        Ok((times, opt_ms))
    };
    let (track_times, mut no_opt) = run_timed(&mut kernel, &mut field, &mut opt, &mut rng, false)?;
    let (map_times, mut opt_ms) = run_timed(&mut kernel, &mut field, &mut opt, &mut rng, true)?;
    let m = cfg.render.samples_per_ray;
    Ok(BenchReport {
        threads: rayon::current_num_threads(),
        parallel_groups: cfg.render.parallel_groups,
        chunk_rays: cfg.render.chunk_rays,
        param_count: field.param_count(),
        loss_before_training: loss_before,
        loss_after_training: loss_after,
        training_s,
        tracking: summarise(cfg.tracking_rays, m, &track_times, &mut no_opt),
        mapping: summarise(cfg.mapping_rays, m, &map_times, &mut opt_ms),
    })
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn tiny_bench_runs_and_training_lowers_the_loss() {
        let cfg = BenchConfig {
            tracking_rays: 64,
            mapping_rays: 128,
            iterations: 2,
            train_iterations: 40,
            render: RenderConfig { samples_per_ray: 16, ..RenderConfig::default() },
            field: FieldConfig { levels: 4, log2_table_size: 10, finest_cell_m: 0.5, ..FieldConfig::default() },
            seed: 2,
        };
        let r = bench_iteration(&cfg).unwrap();
        assert!(r.loss_after_training < 0.5 * r.loss_before_training, "{r:?}");
        assert!(r.tracking.median_ms > 0.0 && r.mapping.median_ms > 0.0);
        assert_eq!(r.tracking.optimizer_ms, 0.0);
        assert_eq!(r.mapping.rays, 128);
    }
}
