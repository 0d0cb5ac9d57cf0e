//! The fused forward/backward over a batch of rays (paper §4, eq. (3)–(5);
//! docs/model.md §Sampling and rendering, §Losses, §Performance model): per fixed chunk of rays, depth-guided
//! sampling → field forward → rendering → losses → backward, in cache. Returns the loss terms of paper
//! eq. (5), accumulates field-parameter gradients (mapping) and per-pose se(3) gradients w.r.t. the right
//! increment ξ of `T = T₀·exp(ξ)` at ξ = 0 (tracking and BA).
//!
//! Determinism: rays are split into fixed chunks, each sampling from `rng.fork(chunk)`; chunks are
//! assigned to a fixed number of groups (not threads); loss and pose sums run over chunks in
//! order, field gradients merge group by group in order. The result is the same for any thread count.

use crate::composite::{CompositeParams, LossScale, RaySamples, RayTarget, RayWork, colour_needed, composite_ray};
use crate::sampling::{SamplingParams, sample_ray};
use crate::{FieldSamples, GradNeeds, Real, RenderConfig, RenderError, RenderField};
use rayon::prelude::*;
use s3slam_math::{PinholeCamera, Rng, Se3};
use std::time::{Duration, Instant};

/// The f32 direction through pixel (u, v) in the camera frame, z = 1: the camera's own
/// [`PinholeCamera::ray_dir`] in f64, rounded once to f32. Training rays and rendered images use it,
/// so a rendered pixel sees the field along the ray its training samples came from.
pub fn pixel_dir_cam(camera: &PinholeCamera, u: f64, v: f64) -> [f32; 3] {
    let d = camera.ray_dir(u, v);
    [d.x as f32, d.y as f32, d.z as f32]
}

/// Rays as structure of arrays, one entry per ray: what the samplers of tracking and mapping draw
/// and what [`BatchKernel::run`] consumes. Directions are in the camera frame with z = 1.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct RayBatch {
    /// Pixel ray direction in the camera frame, z = 1.
    pub dir_cam: Vec<[f32; 3]>,
    /// Observed depth along z (m); invalid values (0, NaN, ≥ depth_max) leave only the colour loss.
    pub depth_m: Vec<f32>,
    /// Observed colour in [0, 1].
    pub rgb: Vec<[f32; 3]>,
    /// Index into the pose slice passed to [`BatchKernel::run`] (in mapping: the keyframe index, or
    /// the current frame's index after the keyframes).
    pub pose_index: Vec<u32>,
}

impl RayBatch {
    /// An empty batch with room for `n` rays.
    pub fn with_capacity(n: usize) -> Self {
        Self {
            dir_cam: Vec::with_capacity(n),
            depth_m: Vec::with_capacity(n),
            rgb: Vec::with_capacity(n),
            pose_index: Vec::with_capacity(n),
        }
    }

    /// Removes all rays, keeping the capacity.
    pub fn clear(&mut self) {
        self.dir_cam.clear();
        self.depth_m.clear();
        self.rgb.clear();
        self.pose_index.clear();
    }

    /// Appends one ray.
    pub fn push(&mut self, dir_cam: [f32; 3], depth_m: f32, rgb: [f32; 3], pose_index: u32) {
        self.dir_cam.push(dir_cam);
        self.depth_m.push(depth_m);
        self.rgb.push(rgb);
        self.pose_index.push(pose_index);
    }

    /// Appends the ray through pixel centre (col, row) of `camera`, with an 8-bit colour (scaled to
    /// [0, 1]) and the depth measured there.
    pub fn push_pixel(
        &mut self,
        camera: &PinholeCamera,
        col: u32,
        row: u32,
        rgb: [u8; 3],
        depth_m: f32,
        pose_index: u32,
    ) {
        const INV_255: f32 = 1.0 / 255.0;
        let rgb = rgb.map(|c| c as f32 * INV_255);
        self.push(pixel_dir_cam(camera, col as f64, row as f64), depth_m, rgb, pose_index);
    }

    /// Bytes allocated by the buffers (capacity, not length).
    pub fn allocated_bytes(&self) -> usize {
        (self.dir_cam.capacity() + self.rgb.capacity()) * size_of::<[f32; 3]>()
            + self.depth_m.capacity() * size_of::<f32>()
            + self.pose_index.capacity() * size_of::<u32>()
    }

    /// Number of rays.
    pub fn len(&self) -> usize {
        self.dir_cam.len()
    }

    /// No rays.
    pub fn is_empty(&self) -> bool {
        self.dir_cam.is_empty()
    }

    /// Checks lengths, pose indices, directions (finite, z = 1) and colours (finite, in [0, 1]).
    pub fn validate(&self, num_poses: usize) -> Result<(), RenderError> {
        let n = self.dir_cam.len();
        if n == 0 {
            return Err(RenderError::EmptyBatch);
        }
        for (what, got) in
            [("depth_m", self.depth_m.len()), ("rgb", self.rgb.len()), ("pose_index", self.pose_index.len())]
        {
            if got != n {
                return Err(RenderError::BatchLength { what, got, expected: n });
            }
        }
        for ray in 0..n {
            let index = self.pose_index[ray];
            if index as usize >= num_poses {
                return Err(RenderError::PoseIndex { ray, index, num_poses });
            }
            let dir = self.dir_cam[ray];
            if !(dir.iter().all(|x| x.is_finite()) && (dir[2] - 1.0).abs() <= 1e-6) {
                return Err(RenderError::BadDirection { ray, dir });
            }
            let rgb = self.rgb[ray];
            if !rgb.iter().all(|x| x.is_finite() && (0.0..=1.0).contains(x)) {
                return Err(RenderError::BadColour { ray, rgb });
            }
        }
        Ok(())
    }
}

/// What the batch pass computes beyond the loss.
pub enum Mode<'a, G> {
    /// Forward only: loss terms (for example to keep the best tracking pose).
    LossOnly,
    /// Pose gradients only; no field-parameter gradient work at all (paper §5.1; docs/model.md §Tracking).
    Tracking {
        /// Accumulates ∂L/∂ξ per pose, [ρ; φ], length = number of poses.
        pose_grads: &'a mut [[f64; 6]],
    },
    /// Field-parameter gradients, and pose gradients when asked (bundle adjustment).
    Mapping {
        /// Accumulates the field's parameter gradients.
        field_grads: &'a mut G,
        /// Accumulates ∂L/∂ξ per pose when given.
        pose_grads: Option<&'a mut [[f64; 6]]>,
    },
}

/// The loss of one batch: paper eq. (5) and its four terms (unweighted).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct LossReport {
    /// λ_c L_c + λ_d L_d + λ_sdf L_sdf + λ_fs L_fs.
    pub total: f64,
    /// L_c: mean over all rays of the colour squared error (mean over channels).
    pub color: f64,
    /// L_d: mean over valid-depth rays of the squared depth error (m²).
    pub depth: f64,
    /// L_sdf: mean over valid-depth rays of the per-ray band mean (m²).
    pub sdf: f64,
    /// L_fs: mean over valid-depth rays of the per-ray free-space mean (m²).
    pub free_space: f64,
    /// N.
    pub n_rays: usize,
    /// |R|.
    pub n_valid_depth: usize,
}

/// Per-pose sum of the rays' own losses `λ·terms` (before the batch means), for keyframe weights.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct PoseLoss {
    /// Σ over this pose's rays of λ_c e_c + λ_d e_d + λ_sdf e_sdf + λ_fs e_fs.
    pub loss_sum: f64,
    /// Rays of this pose in the batch.
    pub rays: u32,
}

impl PoseLoss {
    /// Mean per-ray loss (0 without rays).
    pub fn mean(&self) -> f64 {
        if self.rays == 0 { 0.0 } else { self.loss_sum / self.rays as f64 }
    }
}

/// Time spent per phase, summed over work groups (CPU time), plus the wall time of the calls.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct PhaseTimes {
    /// Sampling and point generation.
    pub sampling: Duration,
    /// Field forward.
    pub field_forward: Duration,
    /// Rendering, losses and their backward to per-sample SDF/colour.
    pub render_loss: Duration,
    /// Field backward and pose-gradient accumulation.
    pub field_backward: Duration,
    /// Fixed-order reductions after the parallel part (loss, pose and field-gradient merges), wall.
    pub reduce: Duration,
    /// Wall time of the `run` calls.
    pub wall: Duration,
    /// Number of `run` calls.
    pub calls: u64,
}

impl PhaseTimes {
    fn add(&mut self, o: &PhaseTimes) {
        self.sampling += o.sampling;
        self.field_forward += o.field_forward;
        self.render_loss += o.render_loss;
        self.field_backward += o.field_backward;
        self.reduce += o.reduce;
        self.wall += o.wall;
        self.calls += o.calls;
    }
}

#[derive(Clone, Copy, Debug, Default)]
struct LossSums {
    color: f64,
    depth: f64,
    sdf: f64,
    fs: f64,
}

#[derive(Clone, Copy, Debug, Default)]
struct PosePartial {
    grad: [f64; 6],
    loss: PoseLoss,
}

/// A pose in the kernel's scalar type, with the f64 rotation kept for the gradient.
#[derive(Clone, Copy, Debug)]
struct KernelPose<T> {
    rot: [[T; 3]; 3],
    origin: [T; 3],
    rot64: [[f64; 3]; 3],
}

impl<T: Real> KernelPose<T> {
    fn new(p: &Se3) -> Self {
        let r = p.rotation.matrix();
        let rot64: [[f64; 3]; 3] = std::array::from_fn(|i| std::array::from_fn(|j| r[(i, j)]));
        Self {
            rot: std::array::from_fn(|i| std::array::from_fn(|j| T::from_f64(rot64[i][j]))),
            origin: std::array::from_fn(|i| T::from_f64(p.translation[i])),
            rot64,
        }
    }
}

/// One work group's buffers; reused across calls, so steady state allocates nothing.
struct Group<T, S, G> {
    scratch: Option<S>,
    grads: Option<G>,
    t: Vec<T>,
    points: Vec<[T; 3]>,
    out: FieldSamples<T>,
    d_sdf: Vec<T>,
    d_rgb: Vec<[T; 3]>,
    d_points: Vec<[T; 3]>,
    /// Samples that get a colour (two-pass forward, `render.colour_min_weight` > 0).
    keep: Vec<bool>,
    tmp: Vec<T>,
    work: RayWork<T>,
    chunk_sums: Vec<LossSums>,
    pose_partials: Vec<PosePartial>,
    times: PhaseTimes,
    error: Option<RenderError>,
}

impl<T: Real, S, G> Group<T, S, G> {
    fn new() -> Self {
        Self {
            scratch: None,
            grads: None,
            t: Vec::new(),
            points: Vec::new(),
            out: FieldSamples::default(),
            d_sdf: Vec::new(),
            d_rgb: Vec::new(),
            d_points: Vec::new(),
            keep: Vec::new(),
            tmp: Vec::new(),
            work: RayWork::new(0),
            chunk_sums: Vec::new(),
            pose_partials: Vec::new(),
            times: PhaseTimes::default(),
            error: None,
        }
    }
}

/// Read-only inputs of one call, shared by the groups.
struct Ctx<'a, T> {
    batch: &'a RayBatch,
    poses: &'a [KernelPose<T>],
    valid: &'a [bool],
    rng: &'a Rng,
    sp: SamplingParams<T>,
    cp: CompositeParams<T>,
    scale: LossScale<T>,
    lambda: [f64; 4],
    chunk_rays: usize,
    colour_min_weight: T,
    backward: bool,
    param_grads: bool,
    point_grads: bool,
}

/// The reusable ray-batch kernel: owns per-group scratch and accumulators and the phase counters.
pub struct BatchKernel<T: Real, F: RenderField<T>> {
    cfg: RenderConfig,
    groups: Vec<Group<T, F::Scratch, F::Grads>>,
    kposes: Vec<KernelPose<T>>,
    valid: Vec<bool>,
    pose_losses: Vec<PoseLoss>,
    pose_total: Vec<[f64; 6]>,
    times: PhaseTimes,
}

impl<T: Real, F: RenderField<T>> BatchKernel<T, F> {
    /// A kernel for `cfg` (validated here).
    pub fn new(cfg: RenderConfig) -> Result<Self, RenderError> {
        cfg.validate()?;
        let groups = (0..cfg.parallel_groups).map(|_| Group::new()).collect();
        Ok(Self {
            cfg,
            groups,
            kposes: Vec::new(),
            valid: Vec::new(),
            pose_losses: Vec::new(),
            pose_total: Vec::new(),
            times: PhaseTimes::default(),
        })
    }

    /// The configuration.
    pub fn config(&self) -> &RenderConfig {
        &self.cfg
    }

    /// Phase times accumulated since construction or the last [`BatchKernel::reset_times`].
    pub fn times(&self) -> PhaseTimes {
        self.times
    }

    /// Zeroes the phase counters.
    pub fn reset_times(&mut self) {
        self.times = PhaseTimes::default();
    }

    /// Frees the per-group scratch and gradient accumulators (each as large as the field's
    /// tables) and the per-pose buffers, keeping the configuration and the phase counters; the next
    /// [`BatchKernel::run`] allocates them again, as a new kernel's first call does.
    pub fn release_buffers(&mut self) {
        self.groups = (0..self.cfg.parallel_groups).map(|_| Group::new()).collect();
        self.kposes = Vec::new();
        self.valid = Vec::new();
        self.pose_losses = Vec::new();
        self.pose_total = Vec::new();
    }

    /// Per-pose loss sums of the last call (one entry per pose passed).
    pub fn pose_losses(&self) -> &[PoseLoss] {
        &self.pose_losses
    }

    /// Runs the fused pass over `batch`, rays of pose `k` seen from `world_from_cam[k]`.
    /// Sampling draws from `rng.fork(chunk)`, so the same `rng` reproduces the same samples
    /// (finite-difference tests rely on it). Gradients are added into the buffers of `mode`.
    pub fn run(
        &mut self,
        field: &F,
        batch: &RayBatch,
        world_from_cam: &[Se3],
        rng: &Rng,
        mode: Mode<'_, F::Grads>,
    ) -> Result<LossReport, RenderError> {
        let wall_start = Instant::now();
        batch.validate(world_from_cam.len())?;
        let num_poses = world_from_cam.len();
        if let Some(index) = world_from_cam.iter().position(|p| !p.is_finite()) {
            return Err(RenderError::NonFinitePose { index });
        }
        let (field_grads, pose_grads) = match mode {
            Mode::LossOnly => (None, None),
            Mode::Tracking { pose_grads } => (None, Some(pose_grads)),
            Mode::Mapping { field_grads, pose_grads } => (Some(field_grads), pose_grads),
        };
        if let Some(pg) = pose_grads.as_deref()
            && pg.len() != num_poses
        {
            return Err(RenderError::PoseGradLength { got: pg.len(), expected: num_poses });
        }

        let cfg = self.cfg;
        let n = batch.len();
        self.valid.clear();
        self.valid.extend(batch.depth_m.iter().map(|&d| cfg.is_valid_depth(d)));
        let n_valid = self.valid.iter().filter(|&&v| v).count();
        self.kposes.clear();
        self.kposes.extend(world_from_cam.iter().map(KernelPose::new));

        let lw = cfg.loss_weights;
        let per_valid = if n_valid > 0 { 1.0 / n_valid as f64 } else { 0.0 };
        let scale = LossScale {
            color: T::from_f64(lw.color / n as f64),
            depth: T::from_f64(lw.depth * per_valid),
            sdf: T::from_f64(lw.sdf * per_valid),
            free_space: T::from_f64(lw.free_space * per_valid),
        };
        let ctx = Ctx {
            batch,
            poses: &self.kposes,
            valid: &self.valid,
            rng,
            sp: SamplingParams::new(&cfg),
            cp: CompositeParams::new(&cfg),
            scale,
            lambda: [lw.color, lw.depth, lw.sdf, lw.free_space],
            chunk_rays: cfg.chunk_rays,
            colour_min_weight: T::from_f64(cfg.colour_min_weight),
            backward: field_grads.is_some() || pose_grads.is_some(),
            param_grads: field_grads.is_some(),
            point_grads: pose_grads.is_some(),
        };

        let n_chunks = n.div_ceil(cfg.chunk_rays);
        let n_groups = self.groups.len();
        self.groups.par_iter_mut().enumerate().for_each(|(g, grp)| {
            let chunks = (g * n_chunks / n_groups)..((g + 1) * n_chunks / n_groups);
            grp.error = run_group(field, &ctx, grp, chunks, num_poses).err();
        });

        for grp in self.groups.iter_mut() {
            if let Some(e) = grp.error.take() {
                return Err(e);
            }
        }
        let reduce_start = Instant::now();
        // Fixed-order reductions: groups hold contiguous chunk ranges, so this is chunk order.
        let mut sums = LossSums::default();
        self.pose_losses.clear();
        self.pose_losses.resize(num_poses, PoseLoss::default());
        self.pose_total.clear();
        self.pose_total.resize(num_poses, [0.0; 6]);
        for grp in &self.groups {
            for (c, cs) in grp.chunk_sums.iter().enumerate() {
                sums.color += cs.color;
                sums.depth += cs.depth;
                sums.sdf += cs.sdf;
                sums.fs += cs.fs;
                for (k, pp) in grp.pose_partials[c * num_poses..(c + 1) * num_poses].iter().enumerate() {
                    self.pose_losses[k].loss_sum += pp.loss.loss_sum;
                    self.pose_losses[k].rays += pp.loss.rays;
                    for (a, b) in self.pose_total[k].iter_mut().zip(pp.grad.iter()) {
                        *a += *b;
                    }
                }
            }
        }
        let (color, depth, sdf, free_space) =
            (sums.color / n as f64, sums.depth * per_valid, sums.sdf * per_valid, sums.fs * per_valid);
        let report = LossReport {
            total: lw.color * color + lw.depth * depth + lw.sdf * sdf + lw.free_space * free_space,
            color,
            depth,
            sdf,
            free_space,
            n_rays: n,
            n_valid_depth: n_valid,
        };
        for (term, value) in [
            ("L_c", report.color),
            ("L_d", report.depth),
            ("L_sdf", report.sdf),
            ("L_fs", report.free_space),
            ("L", report.total),
        ] {
            if !value.is_finite() {
                for grp in self.groups.iter_mut() {
                    if let Some(g) = grp.grads.as_mut() {
                        let mut discard = field.new_grads();
                        field.merge_grads(&mut discard, g)?;
                    }
                }
                return Err(RenderError::NonFiniteLoss { term, value });
            }
        }
        if let Some(out) = pose_grads {
            for (o, t) in out.iter_mut().zip(self.pose_total.iter()) {
                for (a, b) in o.iter_mut().zip(t.iter()) {
                    *a += *b;
                }
            }
        }
        if let Some(fg) = field_grads {
            for grp in self.groups.iter_mut() {
                if let Some(g) = grp.grads.as_mut() {
                    field.merge_grads(fg, g)?;
                }
            }
        }
        let mut times = PhaseTimes {
            wall: wall_start.elapsed(),
            reduce: reduce_start.elapsed(),
            calls: 1,
            ..PhaseTimes::default()
        };
        for grp in self.groups.iter_mut() {
            times.add(&grp.times);
            grp.times = PhaseTimes::default();
        }
        self.times.add(&times);
        Ok(report)
    }
}

#[inline(always)]
fn mat_vec<T: Real>(m: &[[T; 3]; 3], v: &[T; 3]) -> [T; 3] {
    std::array::from_fn(|i| m[i][0] * v[0] + m[i][1] * v[1] + m[i][2] * v[2])
}

#[inline(always)]
fn mat_t_vec(m: &[[f64; 3]; 3], v: &[f64; 3]) -> [f64; 3] {
    std::array::from_fn(|j| m[0][j] * v[0] + m[1][j] * v[1] + m[2][j] * v[2])
}

fn run_group<T: Real, F: RenderField<T>>(
    field: &F,
    ctx: &Ctx<'_, T>,
    grp: &mut Group<T, F::Scratch, F::Grads>,
    chunks: std::ops::Range<usize>,
    num_poses: usize,
) -> Result<(), RenderError> {
    let m = ctx.sp.samples;
    let cap = ctx.chunk_rays * m;
    grp.t.resize(cap, T::ZERO);
    grp.points.resize(cap, [T::ZERO; 3]);
    grp.d_sdf.resize(cap, T::ZERO);
    grp.d_rgb.resize(cap, [T::ZERO; 3]);
    grp.d_points.resize(cap, [T::ZERO; 3]);
    grp.tmp.resize(m, T::ZERO);
    grp.chunk_sums.clear();
    grp.chunk_sums.resize(chunks.len(), LossSums::default());
    grp.pose_partials.clear();
    grp.pose_partials.resize(chunks.len() * num_poses, PosePartial::default());
    if chunks.is_empty() {
        return Ok(());
    }
    let scratch = grp.scratch.get_or_insert_with(|| field.new_scratch());
    if ctx.param_grads && grp.grads.is_none() {
        grp.grads = Some(field.new_grads());
    }
    let n = ctx.batch.len();
    let b = ctx.batch;

    for (local, chunk) in chunks.enumerate() {
        let r0 = chunk * ctx.chunk_rays;
        let r1 = (r0 + ctx.chunk_rays).min(n);
        let ns = (r1 - r0) * m;

        // Sampling: t along camera z, p_world = o + t·(R d_cam).
        let t0 = Instant::now();
        let mut rng = ctx.rng.fork(chunk as u64);
        for (k, ray) in (r0..r1).enumerate() {
            let depth = ctx.valid[ray].then(|| T::from_f64(b.depth_m[ray] as f64));
            let ts = &mut grp.t[k * m..(k + 1) * m];
            sample_ray(&ctx.sp, depth, &mut rng, &mut grp.tmp, ts);
            let pose = &ctx.poses[b.pose_index[ray] as usize];
            let d_world = mat_vec(&pose.rot, &crate::real::vec3_from_f32(b.dir_cam[ray]));
            for (p, &t) in grp.points[k * m..(k + 1) * m].iter_mut().zip(ts.iter()) {
                *p = std::array::from_fn(|i| pose.origin[i] + t * d_world[i]);
            }
        }
        let t1 = Instant::now();
        grp.out.resize(ns);
        let needs = GradNeeds { params: ctx.param_grads, points: ctx.point_grads };
        let colour_subset = ctx.colour_min_weight > T::ZERO;
        if colour_subset {
            // Two passes: the geometry gives every sample's weight, then colour only where it counts.
            field.forward_geometry(&grp.points[..ns], scratch, needs, &mut grp.out)?;
            grp.keep.resize(ns, false);
            for k in 0..(r1 - r0) {
                let range = k * m..(k + 1) * m;
                let samples = ray_samples(&grp.t, &grp.out, range.clone(), None);
                colour_needed(&ctx.cp, &samples, ctx.colour_min_weight, &mut grp.work, &mut grp.keep[range]);
            }
            field.forward_colour(scratch, &grp.keep[..ns], &mut grp.out)?;
        } else {
            field.forward(&grp.points[..ns], scratch, needs, &mut grp.out)?;
        }
        let t2 = Instant::now();

        // Rendering and losses per ray (and their backward to per-sample s and c).
        let sums = &mut grp.chunk_sums[local];
        let partials = &mut grp.pose_partials[local * num_poses..(local + 1) * num_poses];
        for (k, ray) in (r0..r1).enumerate() {
            let range = k * m..(k + 1) * m;
            let samples = ray_samples(&grp.t, &grp.out, range.clone(), colour_subset.then(|| &grp.keep[range.clone()]));
            let target = RayTarget {
                rgb: crate::real::vec3_from_f32(b.rgb[ray]),
                depth_m: ctx.valid[ray].then(|| T::from_f64(b.depth_m[ray] as f64)),
            };
            let grads = ctx.backward.then(|| (&mut grp.d_sdf[range.clone()], &mut grp.d_rgb[range.clone()]));
            let out = composite_ray(&ctx.cp, &samples, &target, &ctx.scale, &mut grp.work, grads);
            sums.color += out.color_se;
            sums.depth += out.depth_se;
            sums.sdf += out.sdf_mean;
            sums.fs += out.fs_mean;
            let pl = &mut partials[b.pose_index[ray] as usize].loss;
            pl.loss_sum += ctx.lambda[0] * out.color_se
                + ctx.lambda[1] * out.depth_se
                + ctx.lambda[2] * out.sdf_mean
                + ctx.lambda[3] * out.fs_mean;
            pl.rays += 1;
        }
        let t3 = Instant::now();

        if ctx.backward {
            let d_points = ctx.point_grads.then(|| &mut grp.d_points[..ns]);
            let param = if ctx.param_grads { grp.grads.as_mut() } else { None };
            field.backward(scratch, &grp.d_sdf[..ns], &grp.d_rgb[..ns], param, d_points)?;
            if ctx.point_grads {
                // ∂p_world/∂ρ = R, ∂p_world/∂φ = −R [p_cam]×, p_cam = t·d_cam: per ray
                // ∂L/∂ρ = Rᵀ Σ g, ∂L/∂φ = d_cam × (Rᵀ Σ t·g).
                for (k, ray) in (r0..r1).enumerate() {
                    let (mut g_sum, mut tg_sum) = ([0.0f64; 3], [0.0f64; 3]);
                    for i in k * m..(k + 1) * m {
                        let t = grp.t[i].to_f64();
                        for a in 0..3 {
                            let g = grp.d_points[i][a].to_f64();
                            g_sum[a] += g;
                            tg_sum[a] += t * g;
                        }
                    }
                    let pose_idx = b.pose_index[ray] as usize;
                    let rot = &ctx.poses[pose_idx].rot64;
                    let g_cam = mat_t_vec(rot, &g_sum);
                    let h_cam = mat_t_vec(rot, &tg_sum);
                    let d = b.dir_cam[ray].map(|x| x as f64);
                    let phi = [
                        d[1] * h_cam[2] - d[2] * h_cam[1],
                        d[2] * h_cam[0] - d[0] * h_cam[2],
                        d[0] * h_cam[1] - d[1] * h_cam[0],
                    ];
                    let acc = &mut partials_grad(&mut grp.pose_partials, local, num_poses, pose_idx).grad;
                    for a in 0..3 {
                        acc[a] += g_cam[a];
                        acc[3 + a] += phi[a];
                    }
                }
            }
        }
        let t4 = Instant::now();
        grp.times.sampling += t1 - t0;
        grp.times.field_forward += t2 - t1;
        grp.times.render_loss += t3 - t2;
        grp.times.field_backward += t4 - t3;
    }
    Ok(())
}

/// One ray's slice of a chunk's samples and field outputs.
#[inline(always)]
fn ray_samples<'a, T>(
    t: &'a [T],
    out: &'a FieldSamples<T>,
    range: std::ops::Range<usize>,
    colour_kept: Option<&'a [bool]>,
) -> RaySamples<'a, T> {
    RaySamples {
        t: &t[range.clone()],
        sdf: &out.sdf[range.clone()],
        rgb: &out.rgb[range.clone()],
        inside: &out.inside[range],
        colour_kept,
    }
}

#[inline(always)]
fn partials_grad(p: &mut [PosePartial], local: usize, num_poses: usize, pose: usize) -> &mut PosePartial {
    &mut p[local * num_poses + pose]
}
