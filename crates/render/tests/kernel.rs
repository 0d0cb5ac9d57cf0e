//! Whole-batch tests of the fused kernel on the analytic field: finite differences of the pose
//! and field-parameter gradients (same samples at ±h via a fixed Rng), f32 vs f64, thread-count
//! determinism, mode contract, and bad input.

#![allow(clippy::unwrap_used, clippy::needless_range_loop)]

use s3slam_math::{PinholeCamera, Rng, Se3, So3, Tangent6, Vec3};
use s3slam_render::analytic::{ANALYTIC_PARAMS, AnalyticScratch};
use s3slam_render::synthetic::{push_sphere_rays, sphere_room};
use s3slam_render::{
    AnalyticField, BatchKernel, FieldSamples, GradNeeds, LossReport, Mode, RayBatch, Real, RenderConfig, RenderError,
    RenderField,
};

struct Scene {
    /// The field the kernel evaluates: the ground-truth room with perturbed parameters.
    field: AnalyticField,
    batch: RayBatch,
    poses: Vec<Se3>,
}

fn scene() -> Scene {
    let truth = sphere_room(Vec3::new(0.2, -0.1, 0.3), 2.0, 5.0);
    let cam = PinholeCamera::new(64, 48, 40.0, 40.0, 31.5, 23.5).unwrap();
    let true_poses = [
        Se3::new(So3::exp(&Vec3::new(0.1, 0.3, -0.2)), Vec3::new(0.3, 0.2, -0.1)),
        Se3::new(So3::exp(&Vec3::new(-0.4, 1.2, 0.1)), Vec3::new(-0.2, 0.0, 0.5)),
    ];
    let mut batch = RayBatch::default();
    let mut rng = Rng::new(42);
    for (k, p) in true_poses.iter().enumerate() {
        push_sphere_rays(&mut batch, &truth, &cam, p, k as u32, 45, &mut rng);
    }
    // A few rays without valid depth: only their colour loss applies.
    for i in (0..batch.len()).step_by(9) {
        batch.depth_m[i] = if i % 2 == 0 { 0.0 } else { f32::NAN };
    }
    // The kernel sees a field and poses that are slightly off, so every loss term is non-zero.
    let mut field = truth.clone();
    field.params[3] += 0.03;
    field.params[0] -= 0.02;
    field.params[5] += 0.2;
    field.params[14] -= 0.1;
    let delta = [
        Tangent6::new(0.01, -0.02, 0.015, 0.01, -0.005, 0.008),
        Tangent6::new(-0.012, 0.01, 0.02, -0.006, 0.01, 0.004),
    ];
    let poses = true_poses.iter().zip(delta.iter()).map(|(p, d)| *p * Se3::exp(d)).collect();
    Scene { field, batch, poses }
}

fn cfg() -> RenderConfig {
    RenderConfig {
        samples_per_ray: 32,
        near_m: 0.05,
        far_m: 5.0,
        chunk_rays: 7,
        parallel_groups: 3,
        ..RenderConfig::default()
    }
}

fn loss_only<T: Real>(cfg: RenderConfig, field: &AnalyticField, s: &Scene, poses: &[Se3], rng: &Rng) -> LossReport
where
    AnalyticField: RenderField<T>,
{
    let mut k = BatchKernel::<T, AnalyticField>::new(cfg).unwrap();
    k.run(field, &s.batch, poses, rng, Mode::LossOnly).unwrap()
}

#[test]
fn report_has_every_term_and_counts() {
    let s = scene();
    let r = loss_only::<f64>(cfg(), &s.field, &s, &s.poses, &Rng::new(1));
    assert_eq!(r.n_rays, 90);
    let invalid = (0..90).step_by(9).count();
    assert_eq!(r.n_valid_depth, 90 - invalid);
    for v in [r.color, r.depth, r.sdf, r.free_space] {
        assert!(v > 0.0 && v.is_finite(), "{r:?}");
    }
    let w = cfg().loss_weights;
    let total = w.color * r.color + w.depth * r.depth + w.sdf * r.sdf + w.free_space * r.free_space;
    assert!((r.total - total).abs() <= 1e-12 * total);
}

fn check_pose_fd(beta_m: f64) {
    let s = scene();
    let cfg = RenderConfig { beta_m, ..cfg() };
    let rng = Rng::new(7);
    let mut kernel = BatchKernel::<f64, AnalyticField>::new(cfg).unwrap();
    let mut grads = vec![[0.0; 6]; 2];
    kernel.run(&s.field, &s.batch, &s.poses, &rng, Mode::Tracking { pose_grads: &mut grads }).unwrap();
    let h = 1e-6;
    let mut max_err: f64 = 0.0;
    let mut max_g: f64 = 0.0;
    for k in 0..2 {
        for a in 0..6 {
            let mut d = Tangent6::zeros();
            d[a] = h;
            let mut plus = s.poses.clone();
            let mut minus = s.poses.clone();
            plus[k] = s.poses[k] * Se3::exp(&d);
            minus[k] = s.poses[k] * Se3::exp(&-d);
            let fd = (loss_only::<f64>(cfg, &s.field, &s, &plus, &rng).total
                - loss_only::<f64>(cfg, &s.field, &s, &minus, &rng).total)
                / (2.0 * h);
            max_err = max_err.max((fd - grads[k][a]).abs());
            max_g = max_g.max(fd.abs());
        }
    }
    assert!(max_g > 1e-2, "gradients too small to test: {max_g}");
    assert!(max_err < 1e-5 * max_g, "beta {beta_m}: max err {max_err} vs max grad {max_g}; {grads:?}");
}

#[test]
fn pose_gradient_matches_finite_differences() {
    check_pose_fd(0.01);
    check_pose_fd(0.1);
}

#[test]
fn field_gradient_matches_finite_differences() {
    let s = scene();
    let rng = Rng::new(11);
    let mut kernel = BatchKernel::<f64, AnalyticField>::new(cfg()).unwrap();
    let mut g = [0.0; ANALYTIC_PARAMS];
    let mut pose_g = vec![[0.0; 6]; 2];
    kernel
        .run(&s.field, &s.batch, &s.poses, &rng, Mode::Mapping { field_grads: &mut g, pose_grads: Some(&mut pose_g) })
        .unwrap();
    let h = 1e-6;
    let mut max_err: f64 = 0.0;
    let mut max_g: f64 = 0.0;
    for i in 0..ANALYTIC_PARAMS {
        let (mut fp, mut fm) = (s.field.clone(), s.field.clone());
        fp.params[i] += h;
        fm.params[i] -= h;
        let fd = (loss_only::<f64>(cfg(), &fp, &s, &s.poses, &rng).total
            - loss_only::<f64>(cfg(), &fm, &s, &s.poses, &rng).total)
            / (2.0 * h);
        max_err = max_err.max((fd - g[i]).abs());
        max_g = max_g.max(fd.abs());
    }
    assert!(max_g > 1e-2);
    assert!(max_err < 1e-5 * max_g, "max err {max_err} vs {max_g}: {g:?}");
    // Mapping with pose gradients gives the same pose gradients as tracking.
    let mut track_g = vec![[0.0; 6]; 2];
    kernel.run(&s.field, &s.batch, &s.poses, &rng, Mode::Tracking { pose_grads: &mut track_g }).unwrap();
    assert_eq!(track_g, pose_g);
}

#[test]
fn f32_kernel_matches_f64_reference() {
    let s = scene();
    let rng = Rng::new(3);
    let mut k32 = BatchKernel::<f32, AnalyticField>::new(cfg()).unwrap();
    let mut k64 = BatchKernel::<f64, AnalyticField>::new(cfg()).unwrap();
    let (mut g32, mut g64) = ([0.0; ANALYTIC_PARAMS], [0.0; ANALYTIC_PARAMS]);
    let (mut p32, mut p64) = (vec![[0.0; 6]; 2], vec![[0.0; 6]; 2]);
    let r32 = k32
        .run(&s.field, &s.batch, &s.poses, &rng, Mode::Mapping { field_grads: &mut g32, pose_grads: Some(&mut p32) })
        .unwrap();
    let r64 = k64
        .run(&s.field, &s.batch, &s.poses, &rng, Mode::Mapping { field_grads: &mut g64, pose_grads: Some(&mut p64) })
        .unwrap();
    let rel = |a: f64, b: f64| (a - b).abs() / b.abs().max(1e-12);
    assert!(rel(r32.total, r64.total) < 1e-4, "{r32:?} vs {r64:?}");
    for (a, b) in [(r32.color, r64.color), (r32.depth, r64.depth), (r32.sdf, r64.sdf), (r32.free_space, r64.free_space)]
    {
        assert!(rel(a, b) < 1e-3, "{r32:?} vs {r64:?}");
    }
    let norm = |v: &[f64]| v.iter().map(|x| x * x).sum::<f64>().sqrt();
    let diff_g: Vec<f64> = g32.iter().zip(g64.iter()).map(|(a, b)| a - b).collect();
    assert!(norm(&diff_g) < 1e-3 * norm(&g64), "{g32:?} vs {g64:?}");
    let flat = |p: &[[f64; 6]]| p.iter().flatten().copied().collect::<Vec<f64>>();
    let diff_p: Vec<f64> = flat(&p32).iter().zip(flat(&p64).iter()).map(|(a, b)| a - b).collect();
    assert!(norm(&diff_p) < 1e-3 * norm(&flat(&p64)), "{p32:?} vs {p64:?}");
}

#[test]
fn same_result_for_any_thread_count() {
    let s = scene();
    let rng = Rng::new(5);
    let run = |threads: usize| {
        let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
        pool.install(|| {
            let mut k = BatchKernel::<f32, AnalyticField>::new(cfg()).unwrap();
            let mut g = [0.0; ANALYTIC_PARAMS];
            let mut p = vec![[0.0; 6]; 2];
            let r = k
                .run(
                    &s.field,
                    &s.batch,
                    &s.poses,
                    &rng,
                    Mode::Mapping { field_grads: &mut g, pose_grads: Some(&mut p) },
                )
                .unwrap();
            (r, g, p, k.pose_losses().to_vec())
        })
    };
    let one = run(1);
    assert_eq!(one, run(2));
    assert_eq!(one, run(5));
    assert_eq!(one.3.iter().map(|p| p.rays).collect::<Vec<_>>(), vec![45, 45]);
    // A different seed gives different samples, hence a different loss.
    let mut k = BatchKernel::<f32, AnalyticField>::new(cfg()).unwrap();
    let other = k.run(&s.field, &s.batch, &s.poses, &Rng::new(6), Mode::LossOnly).unwrap();
    assert_ne!(one.0.total, other.total);
}

#[test]
fn gradients_accumulate_across_calls() {
    let s = scene();
    let rng = Rng::new(5);
    let mut k = BatchKernel::<f64, AnalyticField>::new(cfg()).unwrap();
    let mut once = vec![[0.0; 6]; 2];
    k.run(&s.field, &s.batch, &s.poses, &rng, Mode::Tracking { pose_grads: &mut once }).unwrap();
    let mut twice = vec![[0.0; 6]; 2];
    for _ in 0..2 {
        k.run(&s.field, &s.batch, &s.poses, &rng, Mode::Tracking { pose_grads: &mut twice }).unwrap();
    }
    for (a, b) in once.iter().flatten().zip(twice.iter().flatten()) {
        assert!((2.0 * a - b).abs() <= 1e-12 * b.abs().max(1.0));
    }
    let t = k.times();
    assert_eq!(t.calls, 3);
    assert!(t.field_forward > std::time::Duration::ZERO);
}

#[test]
fn released_buffers_keep_the_times_and_the_next_call_is_unchanged() {
    let s = scene();
    let rng = Rng::new(5);
    let mut k = BatchKernel::<f64, AnalyticField>::new(cfg()).unwrap();
    let mut before = vec![[0.0; 6]; 2];
    let a = k.run(&s.field, &s.batch, &s.poses, &rng, Mode::Tracking { pose_grads: &mut before }).unwrap();
    k.release_buffers();
    assert_eq!(k.times().calls, 1, "the phase times survive");
    let mut after = vec![[0.0; 6]; 2];
    let b = k.run(&s.field, &s.batch, &s.poses, &rng, Mode::Tracking { pose_grads: &mut after }).unwrap();
    assert_eq!((a, before), (b, after), "a released kernel renders as before");
    assert_eq!(k.times().calls, 2);
}

/// Wraps the analytic field and records which gradients backward was asked for.
struct Spy {
    inner: AnalyticField,
    param_calls: std::sync::atomic::AtomicUsize,
    point_calls: std::sync::atomic::AtomicUsize,
}

impl RenderField<f32> for Spy {
    type Scratch = AnalyticScratch<f32>;
    type Grads = [f64; ANALYTIC_PARAMS];
    fn new_scratch(&self) -> Self::Scratch {
        RenderField::<f32>::new_scratch(&self.inner)
    }
    fn new_grads(&self) -> Self::Grads {
        [0.0; ANALYTIC_PARAMS]
    }
    fn forward(
        &self,
        p: &[[f32; 3]],
        s: &mut Self::Scratch,
        needs: GradNeeds,
        o: &mut FieldSamples<f32>,
    ) -> Result<(), RenderError> {
        self.inner.forward(p, s, needs, o)
    }
    fn backward(
        &self,
        s: &mut Self::Scratch,
        d_sdf: &[f32],
        d_rgb: &[[f32; 3]],
        grads: Option<&mut Self::Grads>,
        d_points: Option<&mut [[f32; 3]]>,
    ) -> Result<(), RenderError> {
        use std::sync::atomic::Ordering::Relaxed;
        if grads.is_some() {
            self.param_calls.fetch_add(1, Relaxed);
        }
        if d_points.is_some() {
            self.point_calls.fetch_add(1, Relaxed);
        }
        self.inner.backward(s, d_sdf, d_rgb, grads, d_points)
    }
    fn merge_grads(&self, into: &mut Self::Grads, from: &mut Self::Grads) -> Result<(), RenderError> {
        RenderField::<f32>::merge_grads(&self.inner, into, from)
    }
}

#[test]
fn modes_request_only_what_they_need() {
    use std::sync::atomic::Ordering::Relaxed;
    let s = scene();
    let spy = Spy { inner: s.field.clone(), param_calls: 0.into(), point_calls: 0.into() };
    let rng = Rng::new(1);
    let mut k = BatchKernel::<f32, Spy>::new(cfg()).unwrap();
    k.run(&spy, &s.batch, &s.poses, &rng, Mode::LossOnly).unwrap();
    assert_eq!((spy.param_calls.load(Relaxed), spy.point_calls.load(Relaxed)), (0, 0));
    let mut pg = vec![[0.0; 6]; 2];
    k.run(&spy, &s.batch, &s.poses, &rng, Mode::Tracking { pose_grads: &mut pg }).unwrap();
    let chunks = 90usize.div_ceil(7);
    assert_eq!((spy.param_calls.load(Relaxed), spy.point_calls.load(Relaxed)), (0, chunks));
    let mut g = [0.0; ANALYTIC_PARAMS];
    k.run(&spy, &s.batch, &s.poses, &rng, Mode::Mapping { field_grads: &mut g, pose_grads: None }).unwrap();
    assert_eq!((spy.param_calls.load(Relaxed), spy.point_calls.load(Relaxed)), (chunks, chunks));
}

#[test]
fn bad_input_is_an_error() {
    let s = scene();
    let rng = Rng::new(1);
    let mut k = BatchKernel::<f32, AnalyticField>::new(cfg()).unwrap();
    let run = |k: &mut BatchKernel<f32, AnalyticField>, b: &RayBatch, poses: &[Se3]| {
        k.run(&s.field, b, poses, &rng, Mode::LossOnly)
    };
    assert!(matches!(run(&mut k, &RayBatch::default(), &s.poses), Err(RenderError::EmptyBatch)));
    assert!(matches!(run(&mut k, &s.batch, &s.poses[..1]), Err(RenderError::PoseIndex { .. })));
    let mut b = s.batch.clone();
    b.rgb.pop();
    assert!(matches!(run(&mut k, &b, &s.poses), Err(RenderError::BatchLength { what: "rgb", .. })));
    let mut b = s.batch.clone();
    b.dir_cam[3][2] = 2.0;
    assert!(matches!(run(&mut k, &b, &s.poses), Err(RenderError::BadDirection { ray: 3, .. })));
    let mut b = s.batch.clone();
    b.rgb[4][1] = 1.5;
    assert!(matches!(run(&mut k, &b, &s.poses), Err(RenderError::BadColour { ray: 4, .. })));
    let mut poses = s.poses.clone();
    poses[1].translation.x = f64::NAN;
    assert!(matches!(run(&mut k, &s.batch, &poses), Err(RenderError::NonFinitePose { index: 1 })));
    let mut pg = vec![[0.0; 6]; 1];
    let r = k.run(&s.field, &s.batch, &s.poses, &rng, Mode::Tracking { pose_grads: &mut pg });
    assert!(matches!(r, Err(RenderError::PoseGradLength { got: 1, expected: 2 })));
    // A field that returns NaN is reported, and leaves the gradient buffers untouched.
    let mut nan_field = s.field.clone();
    nan_field.params[13] = f64::NAN;
    let mut g = [0.0; ANALYTIC_PARAMS];
    let r = k.run(&nan_field, &s.batch, &s.poses, &rng, Mode::Mapping { field_grads: &mut g, pose_grads: None });
    assert!(matches!(r, Err(RenderError::NonFiniteLoss { .. })), "{r:?}");
    assert_eq!(g, [0.0; ANALYTIC_PARAMS]);
    assert!(BatchKernel::<f32, AnalyticField>::new(RenderConfig { chunk_rays: 0, ..cfg() }).is_err());
}

#[test]
fn a_pixel_ray_is_the_cameras_direction_rounded_once() {
    let cam = PinholeCamera::new(64, 48, 40.3, 41.7, 31.2, 23.9).unwrap();
    let mut batch = RayBatch::default();
    batch.push_pixel(&cam, 5, 40, [255, 0, 51], 1.25, 1);
    batch.push_pixel(&cam, 63, 0, [1, 2, 3], 0.0, 0);
    let d = cam.ray_dir(5.0, 40.0);
    assert_eq!(batch.dir_cam[0], [d.x as f32, d.y as f32, 1.0]);
    assert_eq!(batch.dir_cam[0], s3slam_render::pixel_dir_cam(&cam, 5.0, 40.0));
    let inv_255 = 1.0f32 / 255.0;
    assert_eq!(batch.rgb[0], [255.0 * inv_255, 0.0, 51.0 * inv_255]);
    assert!((batch.rgb[0][0] - 1.0).abs() < 1e-6 && (batch.rgb[0][2] - 0.2).abs() < 1e-6);
    assert_eq!((batch.depth_m[0], batch.pose_index[0]), (1.25, 1));
    assert!(batch.validate(2).is_ok());
    assert!(matches!(batch.validate(1), Err(RenderError::PoseIndex { ray: 0, index: 1, num_poses: 1 })));
    assert!(batch.allocated_bytes() >= 2 * (12 + 12 + 4 + 4));
}
